"""The demo tells the truth (issue 11 item 5): it renders and runs at the front-end's default
working size, and its before / after are the same sequence, size and settings."""

from __future__ import annotations

import dataclasses

from islam_gtsam.config import DataConfig, load_config
from islam_gtsam.demo import DEMO_OVERRIDES, demo_config


def test_demo_renders_and_runs_at_the_default_working_size():
    cfg = demo_config()
    default = DataConfig()
    assert (cfg.sim.width_px, cfg.sim.height_px) == (default.image_width_px, default.image_height_px)
    assert (cfg.data.image_width_px, cfg.data.image_height_px) == (default.image_width_px, default.image_height_px)
    # nothing in the demo's overrides changes the front-end or the back-end away from the preset
    assert not [k for k in DEMO_OVERRIDES if k.split(".")[0] in ("data", "frontend", "backend")]


def test_demo_differs_from_its_preset_only_in_the_sequence_and_the_learning():
    cfg, preset = demo_config(), load_config("synthetic")
    for section in ("data", "frontend", "backend", "loop", "eval"):
        assert getattr(cfg, section) == getattr(preset, section), section
    assert (
        dataclasses.replace(
            cfg.learning,
            iterations=preset.learning.iterations,
            lr_vo=preset.learning.lr_vo,
            lr_imu=preset.learning.lr_imu,
            safe_step=preset.learning.safe_step,
        )
        == preset.learning
    )


def test_demo_overrides_still_win():
    cfg = demo_config(overrides={"sim.duration_s": 1.0, "learning.iterations": 2})
    assert cfg.sim.duration_s == 1.0 and cfg.learning.iterations == 2
