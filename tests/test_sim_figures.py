"""benchmarks/sim_figures.py draws any sequence: with ground truth the path, without it a note (it used to
raise AttributeError on a sequence without ground truth)."""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib.image as mpimg
import pytest

from islam_gtsam.config import DataConfig
from islam_gtsam.data.detect import open_sequence

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import sim_figures


@pytest.mark.parametrize("with_groundtruth", [True, False], ids=["groundtruth", "no-groundtruth"])
def test_preview_figure_with_and_without_groundtruth(real_data, tmp_path, with_groundtruth):
    gt = str(real_data("euroc/groundtruth/V1_01_easy.csv")) if with_groundtruth else ""
    seq = open_sequence(real_data("euroc/V1_01_easy_micro"), DataConfig(groundtruth=gt))
    assert (seq.groundtruth is not None) == with_groundtruth
    out = sim_figures.sequence_figure(seq, tmp_path / "preview.png", frame=1)
    image = mpimg.imread(out)
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 300
