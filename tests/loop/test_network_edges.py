"""Loop edges measured by the VO network (loop/network_edges.py): the one-step gradient through
learned loop edges against finite differences of the re-solved U*, the batchwise route against the
all-at-once one, and the PnP verifier's decisions (fallback, drop, keep)."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from islam_gtsam.backend import solve
from islam_gtsam.backend.problem import LoopEdge
from islam_gtsam.backend.robust import chi2_quantile
from islam_gtsam.config import BackendConfig, LoopConfig
from islam_gtsam.frontend.vo import PairInputs
from islam_gtsam.geometry.lie import se3_exp, se3_log
from islam_gtsam.learning.measurements import ProblemExtras, to_problem
from islam_gtsam.learning.one_step import measurement_gradient, one_step_backward
from islam_gtsam.loop.network_edges import (
    NetworkLoopFrontend,
    decide,
    vo_motion_range,
    vo_noise_covariance,
)
from islam_gtsam.testing.problems import make_synthetic_problem
from tests.learning._standin import StandInFrontend


@pytest.fixture(scope="module")
def synth_loops():
    from islam_gtsam.paths import data_root

    if not (data_root() / "euroc/groundtruth/V1_01_easy.csv").is_file():
        pytest.skip("real EuRoC ground truth absent (set ISLAM_DATA)")
    s = make_synthetic_problem("euroc", 200, num_loops=4, seed=5)
    assert len(s.problem.loops) >= 2, "the V1_01 excerpt should revisit places"
    return s


class _LoopVO:
    """A VO stand-in for NetworkLoopFrontend: forward(inputs) -> T_body of the loop pairs, through the
    same StandInVO module (the 'pose net') that measures the frame pairs."""

    def __init__(self, module, T_raw_loops):
        self.module, self.T_raw = module, T_raw_loops

    def forward(self, inputs, dt_s=None):
        assert inputs.flow.shape[0] == self.T_raw.shape[0]
        return SimpleNamespace(T_body=self.module(self.T_raw))


def _frontend(synth, learned: bool):
    """(front-end, extras): the stand-in VO measures the frame pairs and, when `learned`, the loop pairs."""
    problem = synth.problem
    loops = [dataclasses.replace(e, covariance=None, learned=learned) for e in problem.loops]
    extras = dataclasses.replace(ProblemExtras.from_problem(problem), loops=tuple(loops))
    torch.manual_seed(0)
    base = StandInFrontend(problem)
    with torch.no_grad():  # a theta away from zero: measurements visibly mis-calibrated
        for p in base.vo.parameters():
            p.copy_(0.03 * torch.randn_like(p))
    if not learned:
        return base, extras
    T_raw = torch.as_tensor(np.stack([e.T_bi_bj for e in loops]), dtype=torch.float64)
    dummy = [
        PairInputs(
            torch.zeros(1, 2, 2, 2),
            torch.zeros(1, 2, 2),
            torch.zeros(1, 2, 2),
            torch.zeros(1, 2, 2, dtype=torch.bool),
            torch.eye(3)[None],
        )
        for _ in loops
    ]
    return NetworkLoopFrontend(base, _LoopVO(base.vo, T_raw), dummy), extras


def _U_star(fe, extras, cfg) -> float:
    with torch.no_grad():
        live = fe.forward(frozenset())
    res = solve(to_problem(live, extras), cfg)
    assert res.converged
    return res.cost


def _vo_params(fe):
    return list(fe.modules()["vo"].parameters())


@pytest.mark.slow
def test_one_step_with_network_loops_equals_finite_differences_of_U_star(synth_loops):
    """d U*(theta) / d theta, re-solving P* per theta, equals the one-step gradient when the loop edges are
    measured by the network being trained; and the loop edges carry a visible part of it."""
    cfg = BackendConfig(relative_tolerance=1e-14, max_iterations=100)
    grads = {}
    for learned in (False, True):
        fe, extras = _frontend(synth_loops, learned)
        live = fe.forward(frozenset({"vo", "imu"}))
        problem = to_problem(live, extras)
        assert [e.learned for e in problem.loops] == [learned] * len(problem.loops)
        res = solve(problem, cfg)
        assert res.converged
        out = one_step_backward(problem, res, cfg, live)
        assert out["loop"] > 0
        grads[learned] = torch.cat([p.grad.reshape(-1) for p in _vo_params(fe)]).numpy().copy()
    fe, extras = _frontend(synth_loops, True)
    h, g_fd = 1e-5, []
    for p in _vo_params(fe):
        for i in range(p.numel()):
            vals = []
            for sign in (1.0, -1.0):
                with torch.no_grad():
                    p.view(-1)[i] += sign * h
                vals.append(_U_star(fe, extras, cfg))
                with torch.no_grad():
                    p.view(-1)[i] -= sign * h
            g_fd.append((vals[0] - vals[1]) / (2 * h))
    g_fd = np.array(g_fd)
    assert np.abs(g_fd).max() > 1e-3
    np.testing.assert_allclose(grads[True], g_fd, rtol=1e-4, atol=1e-6 * np.abs(g_fd).max())
    # not vacuous: the loop edges' own gradient path changes the result beyond the check's tolerance
    assert np.abs(grads[True] - grads[False]).max() > 1e-3 * np.abs(g_fd).max()


def test_batchwise_route_matches_all_at_once_with_network_loops(synth_loops):
    """The trainer's route (dU/dz at P* by torch or GTSAM, then NetworkLoopFrontend.backward) gives the
    all-at-once one-step gradient, loop edges included."""
    cfg = BackendConfig()
    fe, extras = _frontend(synth_loops, True)
    live = fe.forward(frozenset({"vo"}))
    problem = to_problem(live, extras)
    res = solve(problem, cfg)
    one_step_backward(problem, res, cfg, live)
    ref = torch.cat([p.grad.reshape(-1) for p in _vo_params(fe)]).clone()
    for method in ("torch", "gtsam"):
        for p in _vo_params(fe):
            p.grad = None
        grad, _ = measurement_gradient(problem, res, cfg, method=method)
        assert grad.xi_loop is not None and grad.xi_loop.shape == (len(problem.loops), 6)
        assert np.abs(grad.xi_loop).max() > 0
        fe.backward(problem, grad, frozenset({"vo"}))
        got = torch.cat([p.grad.reshape(-1) for p in _vo_params(fe)])
        torch.testing.assert_close(got, ref, rtol=1e-8, atol=1e-12 * float(ref.abs().max()))


def test_to_problem_takes_learned_loops_from_live_motions(synth_loops):
    fe, extras = _frontend(synth_loops, True)
    with torch.no_grad():
        live = fe.forward(frozenset())
    problem = to_problem(live, extras)
    np.testing.assert_allclose(np.stack([e.T_bi_bj for e in problem.loops]), live.T_loop.numpy())
    with pytest.raises(ValueError, match="T_loop"):
        to_problem(dataclasses.replace(live, T_loop=live.T_loop[:1]), extras)


# ---------------------------------------------------------------------------------------------- decide
def _edge(xi, cov_diag=(1e-4,) * 3 + (1e-3,) * 3):
    return LoopEdge(0, 100, se3_exp(np.asarray(xi, float)), np.diag(cov_diag))


RANGE = (0.2, 0.05)  # largest VO pair: 0.2 m, 0.05 rad


def test_network_edge_kept_when_it_agrees_with_pnp():
    cfg, cov_net = LoopConfig(), vo_noise_covariance(BackendConfig(w_vo=10.0))
    e = _edge([0.01, 0.0, 0.02, 0.1, -0.05, 0.2])
    d = np.array([0.002, 0.0, 0.0, 0.01, 0.0, 0.0])
    T_net = e.T_bi_bj @ se3_exp(d)
    m = decide(e, T_net, True, 0.3, RANGE, cov_net, cfg)
    assert m.how == "network", m.reason
    assert m.chi2 == pytest.approx(d @ np.linalg.solve(e.covariance + cov_net, d), rel=1e-6)


def test_network_edge_dropped_beyond_the_chi2_gate():
    cfg, cov_net = LoopConfig(network_probability=0.99), vo_noise_covariance(BackendConfig(w_vo=100.0))
    e = _edge([0.01, 0.0, 0.02, 0.1, -0.05, 0.2])
    S = e.covariance + cov_net
    gate = chi2_quantile(0.99, 6)
    # a disagreement along the translation x axis of exactly 1.1 x (0.9 x) the gate's distance
    for factor, how in ((1.1, "dropped"), (0.9, "network")):
        d = np.zeros(6)
        d[3] = factor * np.sqrt(gate * S[3, 3])
        m = decide(e, e.T_bi_bj @ se3_exp(d), True, 0.3, RANGE, cov_net, cfg)
        assert m.how == how, (factor, m.reason)
        assert m.chi2 == pytest.approx(factor**2 * gate, rel=1e-3)


@pytest.mark.parametrize(
    "xi, valid, rms, reason",
    [
        ([0.0, 0.0, 0.0, 0.5, 0.0, 0.0], True, 0.3, "translation"),  # 0.5 m > 2 x 0.2 m
        ([0.0, 0.2, 0.0, 0.1, 0.0, 0.0], True, 0.3, "rotation"),  # 0.2 rad > 2 x 0.05 rad
        ([0.0, 0.0, 0.0, 0.1, 0.0, 0.0], False, 0.3, "invalid"),
        ([0.0, 0.0, 0.0, 0.1, 0.0, 0.0], True, 5.0, "flow confidence"),
    ],
)
def test_pnp_fallback_where_the_network_cannot_measure(xi, valid, rms, reason):
    e = _edge(xi)
    m = decide(e, e.T_bi_bj.copy(), valid, rms, RANGE, vo_noise_covariance(BackendConfig()), LoopConfig())
    assert m.how == "pnp-fallback" and reason in m.reason


def test_vo_motion_range_ignores_flagged_pairs():
    T = np.stack(
        [
            se3_exp(np.array([0, 0, 0.01, 0.1, 0, 0])),
            se3_exp(np.array([0, 0.5, 0, 9.0, 0, 0])),
            se3_exp(np.array([0.02, 0, 0, 0, 0.3, 0])),
        ]
    )
    t, r = vo_motion_range(T, np.array([True, False, True]))
    # the flagged pair's 9 m, 0.5 rad do not count
    assert t == pytest.approx(np.linalg.norm(T[2][:3, 3])) and t == pytest.approx(0.3, rel=1e-4)
    assert r == pytest.approx(0.02) and np.linalg.norm(se3_log(T[2])[:3]) == pytest.approx(0.02)


# ---------------------------------------------------------------------------------------------- loops.json
class _FakeSequence:
    """Frames whose pixels are their index, so the fake VO knows which pair it measures."""

    def stereo(self, k):
        return np.full((2, 2), k, np.uint8), np.full((2, 2), k, np.uint8)

    def left(self, k):
        return self.stereo(k)[0]


class _FakeVO:
    def __init__(self, motions):
        self.motions = motions  # (i, j) -> T_bi_bj the 'network' measures

    def pair_inputs(self, left_i, left_j, right_i):
        return SimpleNamespace(ij=(int(left_i[0, 0]), int(left_j[0, 0])))

    def forward(self, inputs, dt_s=None):
        T = torch.as_tensor(self.motions[inputs.ij], dtype=torch.float32)[None]
        return SimpleNamespace(T_body=T, valid=torch.tensor([True]), rms_px=torch.tensor([0.3]))


def test_loops_json_records_the_mode_and_how_each_edge_was_measured(tmp_path):
    import json

    from islam_gtsam.config import Config
    from islam_gtsam.loop.detector import Candidate, LoopDetection, LoopStats
    from islam_gtsam.loop.network_edges import apply_to_detection, measure_loop_edges
    from islam_gtsam.loop.record import LoopRecord
    from islam_gtsam.loop.verify import Verification
    from islam_gtsam.run_state import LOOPS_FILE, RunState
    from islam_gtsam.stages.context import RunContext
    from islam_gtsam.stages.loops import loops_after_solve, write_loops

    cfg = Config()
    cov = np.diag([1e-4] * 3 + [1e-3] * 3)
    pnp = {
        (0, 60): se3_exp(np.array([0, 0, 0.01, 0.1, 0, 0])),  # the network agrees: network
        (1, 61): se3_exp(np.array([0, 0, 0.01, 0.1, 0, 0])),  # the network is 0.5 m off: dropped
        (2, 62): se3_exp(np.array([0, 0, 0.01, 3.0, 0, 0])),
    }  # 3 m: beyond the VO's range, PnP kept
    net = {
        (0, 60): pnp[(0, 60)] @ se3_exp(np.array([0, 0, 0, 0.005, 0, 0])),
        (1, 61): pnp[(1, 61)] @ se3_exp(np.array([0, 0, 0, 0.5, 0, 0])),
        (2, 62): pnp[(2, 62)],
    }
    cands = [
        Candidate(i, j, i, j, 0.3, Verification(i, j, True, "", 50, 40, 0.8, "", pnp[(i, j)], cov)) for i, j in pnp
    ]
    det = LoopDetection(
        [LoopEdge(c.match, c.query, pnp[(c.match, c.query)], cov) for c in cands],
        [],
        LoopStats(),
        cands,
        keyframes=np.arange(70),
    )
    T_vo = np.tile(se3_exp(np.array([0, 0, 0.02, 0.3, 0, 0])), (69, 1, 1))
    result = measure_loop_edges(
        _FakeVO(net), _FakeSequence(), det.edges, T_vo, None, cfg.loop, BackendConfig(w_vo=20.0)
    )
    assert result.counts() == {"network": 1, "pnp-fallback": 1, "dropped": 1}
    apply_to_detection(det, result)
    assert [(e.i, e.j, e.learned) for e in det.edges] == [(0, 60, True), (2, 62, False)]
    np.testing.assert_allclose(det.edges[0].T_bi_bj, net[(0, 60)], atol=1e-6)
    assert det.edges[0].covariance is None  # C_VO's noise
    assert set(result.inputs) == {(0, 60)}

    ctx = RunContext(cfg, tmp_path, RunState(tmp_path, tmp_path / "seq", cfg), lambda *a: None)
    ctx.loops = LoopRecord(det, None, np.eye(4), 0.11, offset=0, measurement="network", measurements=result.as_dict())
    write_loops(ctx)
    payload = json.loads((tmp_path / LOOPS_FILE).read_text())
    assert payload["measurement"] == "network"
    assert [(e["i"], e["measured_by"]) for e in payload["edges"]] == [(0, "network"), (2, "pnp-fallback")]
    assert payload["edge_measurements"]["counts"]["dropped"] == 1
    by = {(c["i"], c["j"]): c for c in payload["candidates"]}
    assert by[(1, 61)]["rejected_by"] == "network" and not by[(1, 61)]["accepted"]
    assert payload["stats"]["accepted"] == 2 and payload["stats"]["rejected_by"]["network"] == 1
    # the back-end's switch-off still maps onto the right candidates after the drop
    solved = SimpleNamespace(
        info={"robust_loops": {"method": "dcs", "weights": [1.0, 0.0], "switched_off": [1], "edges": []}}
    )
    out = loops_after_solve(ctx, _problem_with(det.edges), solved)
    assert [(e.i, e.j) for e in out.loops] == [(0, 60)]
    assert json.loads((tmp_path / LOOPS_FILE).read_text())["stats"]["rejected_by"]["dcs"] == 1


def _problem_with(loops):
    from islam_gtsam.backend.problem import PVGOProblem

    T = np.eye(4)
    return PVGOProblem(
        np.ones(69),
        np.tile(T, (69, 1, 1)),
        np.tile(np.eye(3), (69, 1, 1)),
        np.zeros((69, 3)),
        np.zeros((69, 3)),
        loops=list(loops),
    )
