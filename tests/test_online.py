"""`islam-gtsam run --online` (islam_gtsam/online.py): the streaming run on the real EuRoC excerpt."""

from __future__ import annotations

import json

import numpy as np

from islam_gtsam.data.trajectory_io import read_tum
from tests.conftest import run_cli


def test_online_run_writes_the_batch_outputs_and_latency(real_data, tmp_path, capsys):
    out = tmp_path / "online"
    frames = []
    code, stdout, _ = run_cli(
        [
            "run",
            str(real_data("euroc/V1_01_easy_micro")),
            "--out",
            str(out),
            "--online",
            "--config",
            "smoke",
            "--max-frames",
            "8",
            "--iterations",
            "2",
        ],
        capsys,
    )
    assert code == 0, stdout
    assert "online: 8 frames" in stdout and "frame latency median" in stdout
    run = json.loads((out / "run.json").read_text())
    assert run["status"] == "complete" and run["mode"] == "online"
    for name in ("vo.tum", "imu.tum", "pvgo.tum", "pvgo_causal.tum", "metrics.json", "report.md", "config.yaml"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["backend"]["solver"] == "isam2" and metrics["sequence"]["num_frames"] == 8
    online = metrics["backend"]["online"]
    assert online["frames"] == 8 and online["recoveries"] == 0
    lat = json.loads((out / "online_latency.json").read_text())
    assert len(lat["per_frame_s"]["frame"]) == 8
    assert (
        lat["latency"]["frame"]["median_ms"] > 0 and lat["isam2_update"]["max_ms"] >= lat["isam2_update"]["median_ms"]
    )
    assert any("imperative learning is not run" in n for n in metrics["notes"])
    # the causal trajectory is each frame's pose right after its own update: the last one is the
    # final estimate before settling, so both trajectories start at the same pose
    t_c, T_c = read_tum(out / "pvgo_causal.tum")
    t_f, T_f = read_tum(out / "pvgo.tum")
    np.testing.assert_array_equal(t_c, t_f)
    np.testing.assert_allclose(T_c[0], T_f[0], atol=1e-6)
    del frames


def test_online_frames_reach_the_callback(real_data, tmp_path):
    from islam_gtsam.config import load_config
    from islam_gtsam.online import run_online

    seen = []
    cfg = load_config("smoke", {"data.max_frames": 5})
    result = run_online(real_data("euroc/V1_01_easy_micro"), cfg, tmp_path / "cb", on_frame=seen.append)
    assert [f.k for f in seen] == list(range(5))
    assert seen[0].inputs is None and seen[1].inputs is not None
    np.testing.assert_allclose(seen[-1].T_world_body[:3, 3], result.trajectories["PVGO"][-1][:3, 3], atol=0.05)


def _v102_imu(real_data, seconds: float = 6.0):
    from islam_gtsam.data.sequence import ImuSamples

    root = real_data("euroc/V1_02_medium_40s/mav0")
    raw = np.loadtxt(root / "imu0" / "data.csv", delimiter=",", comments="#")[: int(200 * seconds)]
    return ImuSamples(raw[:, 0].astype(np.int64), raw[:, 1:4], raw[:, 4:7])


def _streaming(real_data, need_psd=False):
    from islam_gtsam.config import load_config
    from islam_gtsam.frontend.imu import StreamingDenoiser, build_imu_frontend
    from islam_gtsam.learning.checkpoint import load_models

    cfg = load_config("euroc", {})
    fe = build_imu_frontend(cfg, load_models(cfg, True, []).denoiser)
    imu = _v102_imu(real_data)
    return fe, imu, StreamingDenoiser(fe, imu, need_psd=need_psd)


def test_streaming_denoiser_equals_the_causal_batch_denoiser_on_complete_windows(real_data):
    """Samples of complete windows: the corrections and PSDs of denoise_sequence(smooth=False) over the whole
    log (real EuRoC V1_02 IMU, the shipped denoiser), asked for pair by pair as the online run does; each
    window is evaluated once."""
    import torch

    from islam_gtsam.frontend.imu_denoiser import denoise_sequence

    fe, imu, stream = _streaming(real_data)
    gyro, acc = fe.raw_tensors(imu)
    with torch.no_grad():
        g_ref, a_ref, psd_ref = denoise_sequence(fe.denoiser, gyro.float(), acc.float(), fe.window, fe.context)
        g_ref, a_ref, psd_ref = (x.double() for x in (g_ref, a_ref, psd_ref))
        W, checked = fe.window, 0
        for i1 in range(13, len(imu), 10):  # ~10 samples per camera interval
            g, a, psd = stream.corrected(max(i1 - 13, 0), i1)
            lo = max(i1 - 13, 0)
            complete = (np.arange(lo, i1) // W) < (i1 // W)
            torch.testing.assert_close(g[complete], g_ref[lo:i1][complete], rtol=0, atol=1e-7)
            torch.testing.assert_close(a[complete], a_ref[lo:i1][complete], rtol=0, atol=1e-6)
            torch.testing.assert_close(psd[complete], psd_ref[lo:i1][complete], rtol=1e-5, atol=0)
            checked += int(complete.sum())
        # every window once, at the request that completed it; afterwards the whole log's complete part
        assert checked > 0 and stream.network_calls == i1 // W
        n = (len(imu) // W) * W
        g, a, psd = stream.corrected(0, n)
        torch.testing.assert_close(g, g_ref[:n], rtol=0, atol=1e-7)
        torch.testing.assert_close(a, a_ref[:n], rtol=0, atol=1e-6)
        torch.testing.assert_close(psd, psd_ref[:n], rtol=1e-5, atol=0)
        assert stream.network_calls == len(imu) // W
    # the shipped denoiser corrects this log (a standstill at its start): the test can tell corrections apart
    assert float((g_ref - gyro).abs().max()) > 1e-4


def test_streaming_denoiser_predicts_the_window_being_recorded(real_data):
    """The window still being recorded gets the last complete window's bias (the filter's prediction) and,
    with need_psd, the PSDs of the network over its samples so far; the prior PSDs otherwise."""
    import torch

    fe, imu, stream = _streaming(real_data)
    W = fe.window
    with torch.no_grad():
        i1 = 3 * W + 57
        g, a, psd = stream.corrected(i1 - 20, i1)
        raw_g, _ = fe.raw_tensors(imu)
        bias_g = -(g - raw_g[i1 - 20 : i1])  # the gyro correction removed
        expected = fe.denoiser.clamp_bias(stream.bias[2] + fe.denoiser.offset())[0]
        torch.testing.assert_close(bias_g, expected.expand(20, 3), rtol=0, atol=1e-7)
        prior = torch.exp(fe.denoiser.log_prior_psd.double())
        torch.testing.assert_close(psd, prior.expand(20, 6), rtol=1e-6, atol=0)
        _, _, with_psd = _streaming(real_data, need_psd=True)[2].corrected(i1 - 20, i1)
        assert not torch.allclose(with_psd, psd, rtol=1e-3)  # the trained variance head differs from its prior


def test_streaming_denoiser_takes_the_vo_rest_veto(real_data):
    """The VO's veto, fed pair by pair before the windows complete, gives the batch run's masked evidence."""
    import torch

    from islam_gtsam.frontend.imu_denoiser import denoise_sequence

    fe, imu, stream = _streaming(real_data)
    t_cam = np.arange(imu.t_ns[5], imu.t_ns[-5], 50_000_000, dtype=np.int64)
    T_vo = np.tile(np.eye(4), (len(t_cam) - 1, 1, 1))
    T_vo[20:60, 0, 3] = 0.05  # 1 m/s for 2 s: these rests do not count
    fe.set_vo_motion(t_cam, T_vo)
    for k in range(len(t_cam) - 1):
        stream.add_vo(int(t_cam[k]), int(t_cam[k + 1]), T_vo[k], True)
    gyro, acc = fe.raw_tensors(imu)
    with torch.no_grad():
        g_ref, _, _ = denoise_sequence(
            fe.denoiser, gyro.float(), acc.float(), fe.window, fe.context, sample_mask=fe.rest_sample_mask(imu)
        )
        n = (len(imu) // fe.window) * fe.window
        g, _, _ = stream.corrected(0, n)
    torch.testing.assert_close(g, g_ref[:n].double(), rtol=0, atol=1e-7)


def test_imu_pair_preintegrates_the_streamed_samples(real_data):
    """online.imu_pair: the interval of ImuFrontend.measure over the same corrected samples."""
    import torch

    from islam_gtsam.online import imu_pair

    fe, imu, stream = _streaming(real_data)
    t_cam = np.arange(imu.t_ns[3] + 1_000_000, imu.t_ns[-3], 50_000_000, dtype=np.int64)
    with torch.no_grad():
        for k in (3, 60):
            a = imu_pair(fe, imu, int(t_cam[k]), int(t_cam[k + 1]), stream)
            i0 = max(int(np.searchsorted(imu.t_ns, t_cam[k], side="right")) - 3, 0)
            i1 = int(np.searchsorted(imu.t_ns, t_cam[k + 1], side="left")) + 2
            g, acc, psd = stream.corrected(i0, i1)
            from islam_gtsam.frontend.preintegration import preintegrate

            b = preintegrate(imu.t_ns[i0:i1], g, acc, t_cam[k : k + 2], None, None, psd[:, :3], psd[:, 3:])
            for name in ("dR", "dp", "dv", "cov", "bias_jac"):
                np.testing.assert_allclose(getattr(a, name).numpy(), getattr(b, name).numpy(), rtol=1e-12, atol=1e-15)
            assert bool(a.valid.all())


def test_online_run_records_a_rerun_file(real_data, tmp_path, capsys):
    import pytest

    pytest.importorskip("rerun")
    out, rrd = tmp_path / "v", tmp_path / "rec" / "run.rrd"
    code, stdout, _ = run_cli(
        [
            "run",
            str(real_data("euroc/V1_01_easy_micro")),
            "--out",
            str(out),
            "--online",
            "--save-rrd",
            str(rrd),
            "--config",
            "smoke",
            "--max-frames",
            "5",
        ],
        capsys,
    )
    assert code == 0, stdout
    assert rrd.is_file() and rrd.stat().st_size > 10_000
    assert json.loads((out / "run.json").read_text())["files"]["viewer_recording"] == str(rrd)
    lat = json.loads((out / "online_latency.json").read_text())
    assert lat["latency"]["callback"]["max_ms"] > 0  # the viewer's cost per frame is measured


def test_viewer_without_online_is_a_one_line_error(real_data, tmp_path, capsys):
    code, _, err = run_cli(
        [
            "run",
            str(real_data("euroc/V1_01_easy_micro")),
            "--out",
            str(tmp_path / "x"),
            "--save-rrd",
            str(tmp_path / "r.rrd"),
            "--config",
            "smoke",
        ],
        capsys,
    )
    assert code == 1 and "add --online" in err


def test_split_network_equals_the_vo_network(real_data):
    """The online run regresses a pair in its worker thread and refines + scales it in the main one:
    the same outputs as StereoVO's network on the same inputs (real EuRoC frames, shipped pose net)."""
    import torch

    from islam_gtsam.config import load_config
    from islam_gtsam.data.detect import open_sequence
    from islam_gtsam.frontend.vo import build_vo
    from islam_gtsam.learning.checkpoint import load_models
    from islam_gtsam.online import _refine_and_scale, _regress

    cfg = load_config("euroc", {"data.max_frames": 3})
    seq = open_sequence(real_data("euroc/V1_01_easy_micro"), cfg.data)
    vo = build_vo(cfg, seq, load_models(cfg, True, []).posenet)
    vo.posenet.eval()
    assert vo.posenet.refine_iterations > 0
    frames = [(left, right) for _, left, right in seq.frames(prefetch=0)]
    dt = np.diff(seq.t_ns).astype(np.float64) * 1e-9
    with torch.inference_mode():
        for k in (1, 2):
            inputs = vo.pair_inputs(frames[k - 1][0], frames[k][0], frames[k - 1][1])
            a = _refine_and_scale(vo, inputs, _regress(vo, inputs), dt[k - 1 : k])
            b = vo._network(inputs, dt[k - 1 : k])
            for f in ("T_body", "omega", "t_unit", "scale", "valid", "rms_px"):
                assert torch.equal(getattr(a, f), getattr(b, f)), f
