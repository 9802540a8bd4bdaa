import os
import stat

import pytest

from islam_gtsam.io_utils import atomic_open, provenance, write_json_atomic


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    target = tmp_path / "metrics.json"
    write_json_atomic(target, {"a": 1})
    with pytest.raises(RuntimeError):
        with atomic_open(target) as handle:
            handle.write('{"half":')
            raise RuntimeError("interrupted")
    assert target.read_text().strip().startswith('{\n  "a": 1')
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_atomic_file_mode_follows_umask(tmp_path):
    old = os.umask(0o022)
    try:
        write_json_atomic(tmp_path / "m.json", {})
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "m.json").stat().st_mode) == 0o644


def test_provenance_names_version_and_revision():
    info = provenance()
    assert info["package_version"] and info["git_revision"]
