import pytest
import torch

from islam_gtsam.errors import IslamError
from islam_gtsam.learning.checkpoint import load_checkpoint, load_into, save_checkpoint


def test_roundtrip_and_strict_load(tmp_path):
    model = torch.nn.Linear(3, 2)
    path = save_checkpoint(tmp_path / "m.pt", "posenet", model.state_dict(), {"width": 3}, {"epoch": 1})
    other = torch.nn.Linear(3, 2)
    payload = load_into(other, path, "posenet")
    assert payload["model_config"] == {"width": 3} and payload["meta"]["epoch"] == 1
    assert torch.equal(other.weight, model.weight)
    assert not list(tmp_path.glob(".*.tmp")), "no temporary file left behind"


def test_wrong_kind_version_and_shape(tmp_path):
    path = save_checkpoint(tmp_path / "m.pt", "posenet", torch.nn.Linear(3, 2).state_dict())
    with pytest.raises(IslamError, match="expected 'imu_denoiser'"):
        load_checkpoint(path, "imu_denoiser")
    with pytest.raises(IslamError, match="does not fit"):
        load_into(torch.nn.Linear(4, 2), path, "posenet")
    payload = torch.load(path, weights_only=True)
    payload["version"] = 99
    torch.save(payload, path)
    with pytest.raises(IslamError, match="format version 99"):
        load_checkpoint(path)


def test_corrupt_truncated_and_missing(tmp_path):
    path = save_checkpoint(tmp_path / "m.pt", "posenet", torch.nn.Linear(30, 20).state_dict())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(IslamError, match="corrupt"):
        load_checkpoint(path)
    with pytest.raises(IslamError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    (tmp_path / "plain.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(IslamError, match="corrupt"):
        load_checkpoint(tmp_path / "plain.pt")


def test_refuses_pickled_code(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("executed",))

    path = tmp_path / "evil.pt"
    torch.save(
        {"format": "islam-gtsam-checkpoint", "version": 1, "kind": "posenet", "state_dict": {}, "payload": Evil()}, path
    )
    with pytest.raises(IslamError, match="corrupt"):
        load_checkpoint(path)
