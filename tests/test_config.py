from pathlib import Path

import pytest

from islam_gtsam.config import PRESETS, Config, load_config, to_yaml, write_config
from islam_gtsam.errors import IslamError


def test_defaults_are_frozen():
    cfg = Config()
    with pytest.raises(Exception):
        cfg.seed = 3  # type: ignore[misc]


@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_loads(preset):
    cfg = load_config(preset)
    assert cfg.preset == preset


def test_preset_overrides_defaults_and_cli_overrides_preset():
    import yaml

    from islam_gtsam.config import presets_dir

    cfg = load_config("kitti", {"backend.w_vo": "2.5"})
    preset = yaml.safe_load((presets_dir() / "kitti.yaml").read_text())["backend"]
    assert cfg.backend.w_imu_rot == preset["w_imu_rot"] != Config().backend.w_imu_rot  # from the preset
    assert cfg.backend.w_vo == 2.5  # from the command line
    assert Config().backend.w_imu_rot == 2.0  # default untouched


def test_exponent_without_dot_is_a_number(tmp_path: Path):
    assert load_config(None, {"learning.lr_vo": "3e-4"}).learning.lr_vo == 3e-4
    preset = tmp_path / "lr.yaml"
    preset.write_text("learning:\n  lr_imu: 1e-5\n")
    assert load_config(preset).learning.lr_imu == 1e-5
    with pytest.raises(IslamError, match="must be a number"):
        load_config(None, {"learning.lr_vo": "fast"})


def test_unknown_key_names_key_and_file(tmp_path: Path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("backend:\n  solvr: lm\n")
    with pytest.raises(IslamError) as exc:
        load_config(bad)
    assert "backend.solvr" in str(exc.value) and str(bad) in str(exc.value)


@pytest.mark.parametrize(
    "key,value,fragment",
    [
        ("backend.solver", "gn", "must be one of"),
        ("backend.max_iterations", "1.5", "integer"),
        ("backend.use_covariances", "3", "true or false"),
        ("data", "3", "mapping"),
        ("seed", "x", "integer"),
    ],
)
def test_mistyped_values_are_errors(key, value, fragment):
    with pytest.raises(IslamError, match=fragment):
        load_config(None, {key: value})


def test_roundtrip_through_written_yaml(tmp_path: Path):
    cfg = load_config("euroc", {"backend.solver": "isam2", "learning.iterations": "7"})
    path = write_config(cfg, tmp_path)
    again = load_config(path)
    assert to_yaml(again).replace(f"preset: {again.preset}", "") == to_yaml(cfg).replace(f"preset: {cfg.preset}", "")
    assert again.backend.solver == "isam2" and again.learning.iterations == 7


def test_invalid_yaml_is_one_line_error(tmp_path: Path):
    bad = tmp_path / "broken.yaml"
    bad.write_text("backend: [unclosed\n")
    with pytest.raises(IslamError, match="not valid YAML"):
        load_config(bad)


def test_unknown_preset():
    with pytest.raises(IslamError, match="unknown config preset"):
        load_config("nosuch")
