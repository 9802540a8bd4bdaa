"""--device auto|cpu|cuda (islam_gtsam/devices.py), on the CPU: what each choice resolves to, the one-line
error for CUDA where torch sees none, and that 'auto' on a CPU machine is today's CPU path exactly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from islam_gtsam.devices import resolve_device
from islam_gtsam.errors import IslamError


def test_choices_resolve_to_what_torch_sees(monkeypatch):
    assert resolve_device("cpu") == torch.device("cpu") and resolve_device(None) == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(IslamError, match="sees no CUDA device") as err:
        resolve_device("cuda")
    assert "\n" not in str(err.value) and "--device cpu" in str(err.value)
    with pytest.raises(IslamError, match="sees no CUDA device"):
        resolve_device("cuda:1")
    with pytest.raises(IslamError, match="unknown device 'tpu'"):
        resolve_device("tpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    assert resolve_device("auto") == torch.device("cuda") and resolve_device("CUDA:0") == torch.device("cuda:0")
    with pytest.raises(IslamError, match="cuda:0 .. cuda:0"):
        resolve_device("cuda:3")


def test_cli_device_cuda_without_cuda_is_one_line_and_exit_1(monkeypatch, capsys, tmp_path):
    from islam_gtsam.cli import main

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit) as exc:
        main(["run", str(tmp_path), "--device", "cuda"])
    assert exc.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: device 'cuda'") and "Traceback" not in err[0]


def test_adapters_run_their_module_on_the_device_and_answer_on_the_cpu():
    from islam_gtsam.frontend.disparity import TorchDisparityEstimator
    from islam_gtsam.frontend.flow import TorchFlowEstimator

    class Shift(torch.nn.Module):  # [B, 2, H, W] images -> a constant flow / disparity
        def __init__(self, c):
            super().__init__()
            self.c, self.w = c, torch.nn.Parameter(torch.ones(()))

        def forward(self, x):
            return self.w * torch.full((x.shape[0], self.c, *x.shape[-2:]), 3.0, device=x.device)

    img = np.zeros((8, 10), np.uint8)
    flow = TorchFlowEstimator(Shift(2), device="auto").estimate(img, img)
    disp = TorchDisparityEstimator(Shift(1), device="auto").estimate(img, img)
    assert flow.device.type == "cpu" and flow.shape == (2, 8, 10) and torch.all(flow == 3.0)
    assert disp.device.type == "cpu" and torch.all(disp == 3.0)
    with pytest.raises(IslamError, match="unknown device"):
        TorchFlowEstimator(Shift(2), device="gpu")


def test_pypose_backend_on_auto_is_the_cpu_solve(monkeypatch):
    from islam_gtsam.backend import pypose_backend as PB
    from islam_gtsam.config import BackendConfig
    from islam_gtsam.paths import data_root
    from islam_gtsam.testing.problems import make_synthetic_problem

    if not (data_root() / "euroc/groundtruth/V1_01_easy.csv").is_file():
        pytest.skip("real EuRoC ground truth absent (set ISLAM_DATA)")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    s = make_synthetic_problem("euroc", 8, seed=5)
    a = PB.solve_pypose(s.problem, BackendConfig(backend="pypose", pypose_device="cpu", max_iterations=4))
    b = PB.solve_pypose(s.problem, BackendConfig(backend="pypose", pypose_device="auto", max_iterations=4))
    assert b.info["device"] == "cpu" and a.cost == b.cost
    np.testing.assert_array_equal(a.T_world_body, b.T_world_body)
    with pytest.raises(IslamError, match="sees no CUDA device"):
        PB.solve_pypose(s.problem, BackendConfig(backend="pypose", pypose_device="cuda"))
