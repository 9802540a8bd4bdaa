"""The nested front-end sections (frontend.vo / stereo / scale / imu): every key of the old flat
FrontendConfig is an error naming its new key, in a YAML file and on the command line; the new keys
load, list and round-trip. Generated from config.MOVED_KEYS, so a key moved later is covered too."""

from __future__ import annotations

import dataclasses
from functools import reduce
from pathlib import Path

import pytest

from islam_gtsam.config import (
    MOVED_KEYS,
    Config,
    FrontendConfig,
    ImuConfig,
    ScaleConfig,
    StereoConfig,
    VOConfig,
    field_help,
    load_config,
    to_yaml,
)
from islam_gtsam.errors import IslamError

LEAVES = {key: default for key, default, _ in field_help()}


def _default(dotted: str):
    return reduce(getattr, dotted.split("."), Config())


def test_moved_keys_point_at_existing_leaves_and_old_keys_are_gone():
    assert len(MOVED_KEYS) >= 26 and len(set(MOVED_KEYS.values())) == len(MOVED_KEYS)
    for old, new in MOVED_KEYS.items():
        assert new in LEAVES, new
        assert old not in LEAVES, old  # the old key is really gone, not kept beside the new one
        assert old.split(".", 1)[1] not in {f.name for f in dataclasses.fields(FrontendConfig)}


@pytest.mark.parametrize("old,new", sorted(MOVED_KEYS.items()))
def test_old_flat_key_on_the_command_line_names_the_new_key(old, new):
    with pytest.raises(IslamError) as exc:
        load_config(None, {old: _default(new)})
    message = str(exc.value)
    assert "\n" not in message and f"'{old}'" in message and f"'{new}'" in message
    assert message.startswith("command line:")


@pytest.mark.parametrize("old,new", sorted(MOVED_KEYS.items()))
def test_old_flat_key_in_a_yaml_file_names_the_new_key_and_the_file(old, new, tmp_path: Path):
    import yaml

    section, key = old.split(".")
    path = tmp_path / "old.yaml"
    path.write_text(yaml.safe_dump({section: {key: _default(new)}}))
    with pytest.raises(IslamError) as exc:
        load_config(path)
    message = str(exc.value)
    assert "\n" not in message and str(path) in message and f"'{new}'" in message


@pytest.mark.parametrize("new", sorted(MOVED_KEYS.values()))
def test_new_nested_key_is_set_from_the_command_line(new):
    default = _default(new)
    # a value other than the default where the type allows one, so the override is seen
    if isinstance(default, bool):
        value = not default
    elif isinstance(default, float):
        value = default * 2 + 1
    elif isinstance(default, int):
        value = {"flow_compute_scale": 1, "edge_compute_scale": 1, "compute_scale": 4}.get(new.rsplit(".", 1)[1])
        value = default + 1 if value is None else value
    else:
        value = default
    cfg = load_config(None, {new: value})
    assert _default(new) == default  # the defaults are untouched
    assert reduce(getattr, new.split("."), cfg) == value


def test_nested_yaml_and_the_sections_types(tmp_path: Path):
    path = tmp_path / "nested.yaml"
    path.write_text(
        "frontend:\n  vo:\n    flow: dis\n    threads: 1\n  stereo:\n    compute_scale: 4\n"
        "  scale:\n    min_pixels: 20\n  imu:\n    window: 100\n"
    )
    fe = load_config(path).frontend
    assert isinstance(fe.vo, VOConfig) and isinstance(fe.stereo, StereoConfig)
    assert isinstance(fe.scale, ScaleConfig) and isinstance(fe.imu, ImuConfig)
    assert (fe.vo.threads, fe.stereo.compute_scale, fe.scale.min_pixels, fe.imu.window) == (1, 4, 20, 100)
    assert "  vo:\n    flow: dis\n" in to_yaml(load_config(path))  # written back nested
    with pytest.raises(IslamError, match="'frontend.vo.thread'; valid keys here: .*threads"):
        load_config(None, {"frontend.vo.thread": 1})
    with pytest.raises(IslamError, match="'frontend.scale.canny_low' .* must not exceed"):
        load_config(None, {"frontend.scale.canny_low": 200})


def test_components_take_their_typed_config():
    """Defaults live in config.py only: the components built without a config use its defaults."""
    import numpy as np

    from islam_gtsam.data.sequence import PinholeCamera
    from islam_gtsam.frontend.disparity import SGBMDisparity
    from islam_gtsam.frontend.flow import DISFlow
    from islam_gtsam.frontend.imu import ImuFrontend, build_imu_frontend
    from islam_gtsam.frontend.imu_denoiser import ImuDenoiser
    from islam_gtsam.frontend.posenet import PoseNet
    from islam_gtsam.frontend.vo import StereoVO

    cam = PinholeCamera(400.0, 400.0, 320.0, 224.0, 640, 448)
    vo = StereoVO(cam, 0.1, np.eye(4), DISFlow(), SGBMDisparity(), PoseNet())
    d = Config().frontend
    assert vo.min_pixels == d.scale.min_pixels and vo.canny == (d.scale.canny_low, d.scale.canny_high)
    assert (vo.flow_scale, vo.disparity_scale, vo.edge_scale, vo.threads) == (2, d.stereo.compute_scale, 2, 2)
    tuned = StereoVO(cam, 0.1, np.eye(4), DISFlow(), SGBMDisparity(), PoseNet(), scale=ScaleConfig(min_pixels=7))
    assert tuned.min_pixels == 7 and tuned.threads == d.vo.threads
    imu = ImuFrontend()
    assert (imu.window, imu.context, imu.scheme) == (d.imu.window, d.imu.context, d.imu.preintegration_scheme)
    assert imu.gyro_psd == d.imu.gyro_noise_density**2 == ImuDenoiser().config["gyro_psd"]
    kitti = load_config("kitti")
    assert build_imu_frontend(kitti).acc_psd == kitti.frontend.imu.accel_noise_density**2 != imu.acc_psd


def test_fields_listing_shows_every_nested_key(capsys):
    from tests.conftest import run_cli

    code, out, _ = run_cli(["config", "--fields"], capsys)
    lines = out.splitlines()
    assert code == 0 and len(lines) == len(LEAVES)
    starts = {line.split(" ", 1)[0] for line in lines}
    assert set(MOVED_KEYS.values()) <= starts and "frontend.device" in starts
    # the defaults start in one column (the longest key decides it)
    columns = {len(line) - len(line.split(" ", 1)[1].lstrip()) for line in lines}
    assert len(columns) == 1
