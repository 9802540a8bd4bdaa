"""Loop edges measured by the VO network (`loop.measurement: network`), with PnP as their verifier.

The paper (section III-C) folds the loop edges into C_VO "to be back-propagated to the VO model". Here,
for every loop pair that place recognition, geometric verification and the consistency checks
accepted (loop/detector.py), the relative pose is measured again along the path of C_VO: flow of
left i -> left j, the pose network, the stereo scale corrector on frame i's disparity, the body
conjugation (`StereoVO.pair_inputs` + `StereoVO.forward`). That motion is T_bi_bj, exactly the
LoopEdge convention. The edge enters the graph with C_VO's noise (covariance None: the VO weights,
backend.w_vo or w_vo_rot / w_vo_trans) and `learned=True`, so during imperative learning its
measurement is live (`NetworkLoopFrontend` re-runs the pose network on the cached pair inputs) and
the one-step gradient reaches the pose network through it (learning/measurements.py, one_step.py).

PnP stays the verifier, per edge (`decide`):
- *pnp-fallback*: the pair is beyond what the network can measure, so the PnP edge is kept (a constant):
  - the PnP translation (rotation) exceeds loop.network_motion_factor x the largest translation
    (rotation) of the run's own valid VO pairs (the range of motions the VO measures, and was
    trained on, at this frame rate);
  - the scale fit is invalid (too few pixels with stereo depth on edges, implausible motion);
  - its reprojection RMS exceeds loop.network_max_rms_px (the flow does not agree with any rigid motion).
- *dropped*: the network's pose disagrees with the PnP pose beyond their covariances: the squared
  Mahalanobis distance of Log(T_pnp^-1 T_net) (gtsam order) under cov_pnp + C_VO's covariance exceeds
  the chi-square quantile loop.network_probability (6 dof). A dropped edge is rejected (check
  'network'), not replaced by PnP: two measurements of the pair that disagree are a reason to trust
  neither (DESIGN.md section 8: a wrong edge costs more than a missed one).
- *network*: otherwise.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from islam_gtsam.backend.problem import LoopEdge
from islam_gtsam.backend.robust import chi2_quantile
from islam_gtsam.frontend.measurements import loop_tangent_pairs
from islam_gtsam.frontend.vo import PairInputs
from islam_gtsam.geometry.lie import invert_se3, se3_log, so3_log

log = logging.getLogger(__name__)

HOW = ("network", "pnp-fallback", "dropped")


@dataclass
class EdgeMeasurement:
    """How one accepted loop edge (i < j) was measured: how in HOW, why, and the numbers that decided it."""

    i: int
    j: int
    how: str
    reason: str
    chi2: float | None = None
    rms_px: float | None = None
    pnp_trans_m: float | None = None
    pnp_rot_deg: float | None = None
    diff_trans_m: float | None = None
    diff_rot_deg: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def vo_motion_range(T_vo: np.ndarray, vo_valid: np.ndarray | None) -> tuple[float, float]:
    """(largest translation m, largest rotation rad) over the valid VO pairs T_vo [K, 4, 4]."""
    T = np.asarray(T_vo, dtype=np.float64)
    valid = np.ones(len(T), bool) if vo_valid is None else np.asarray(vo_valid, bool)
    if not valid.any():
        return 0.0, 0.0
    T = T[valid]
    return float(np.linalg.norm(T[:, :3, 3], axis=1).max()), float(np.linalg.norm(so3_log(T[:, :3, :3]), axis=-1).max())


def vo_noise_covariance(backend_cfg: Any) -> np.ndarray:
    """[6, 6] C_VO's covariance (gtsam order [omega, v]) from its weights: sigma = 1 / w (rotation rows
    backend.w_vo_rot, translation rows w_vo_trans where the config has them, else w_vo)."""
    w = float(backend_cfg.w_vo)
    w_rot = getattr(backend_cfg, "w_vo_rot", None) or w
    w_trans = getattr(backend_cfg, "w_vo_trans", None) or w
    return np.diag([1.0 / w_rot**2] * 3 + [1.0 / w_trans**2] * 3)


def decide(
    edge: LoopEdge,
    T_net: np.ndarray | None,
    net_valid: bool,
    rms_px: float | None,
    motion_range: tuple[float, float],
    cov_net: np.ndarray,
    loop_cfg: Any,
) -> EdgeMeasurement:
    """How the accepted PnP `edge` is measured, given the network's T_net [4, 4] (T_bi_bj) on its pair."""
    T_pnp = np.asarray(edge.T_bi_bj, dtype=np.float64)
    t_pnp = float(np.linalg.norm(T_pnp[:3, 3]))
    r_pnp = float(np.linalg.norm(so3_log(T_pnp[:3, :3])))
    out = EdgeMeasurement(
        edge.i,
        edge.j,
        "network",
        "",
        rms_px=None if rms_px is None else float(rms_px),
        pnp_trans_m=t_pnp,
        pnp_rot_deg=float(np.degrees(r_pnp)),
    )
    factor = float(loop_cfg.network_motion_factor)
    max_t, max_r = motion_range
    if t_pnp > factor * max_t:
        out.how, out.reason = (
            "pnp-fallback",
            (f"PnP translation {t_pnp:.3g} m beyond {factor:g} x the VO's largest pair translation {max_t:.3g} m"),
        )
        return out
    if r_pnp > factor * max_r:
        out.how, out.reason = (
            "pnp-fallback",
            (
                f"PnP rotation {np.degrees(r_pnp):.3g} deg beyond {factor:g} x the VO's "
                f"largest pair rotation {np.degrees(max_r):.3g} deg"
            ),
        )
        return out
    if T_net is None or not net_valid or not np.isfinite(T_net).all():
        out.how, out.reason = "pnp-fallback", "the network's scale fit on the pair is invalid"
        return out
    if rms_px is None or not np.isfinite(rms_px) or rms_px > float(loop_cfg.network_max_rms_px):
        out.how, out.reason = (
            "pnp-fallback",
            (f"low flow confidence: scale-fit RMS {rms_px:.3g} px > {float(loop_cfg.network_max_rms_px):g} px"),
        )
        return out
    D = invert_se3(T_pnp) @ np.asarray(T_net, dtype=np.float64)
    d = se3_log(D)
    cov_pnp = np.zeros((6, 6)) if edge.covariance is None else np.asarray(edge.covariance, dtype=np.float64)
    chi2 = float(d @ np.linalg.solve(cov_pnp + cov_net, d))
    out.chi2, out.diff_trans_m, out.diff_rot_deg = (
        chi2,
        float(np.linalg.norm(D[:3, 3])),
        float(np.degrees(np.linalg.norm(d[:3]))),
    )
    gate = chi2_quantile(float(loop_cfg.network_probability), 6)
    if chi2 > gate:
        out.how, out.reason = (
            "dropped",
            (
                f"network and PnP disagree: chi2 {chi2:.3g} > {gate:.3g} "
                f"(p {loop_cfg.network_probability:g}, 6 dof; {out.diff_trans_m:.3g} m, "
                f"{out.diff_rot_deg:.3g} deg)"
            ),
        )
    return out


@dataclass
class NetworkLoops:
    """The loop stage's edges after the network measurement: `edges` enter the graph (network ones
    learned=True with C_VO's noise, fallback ones the PnP edge); `measurements` per accepted input edge;
    `inputs` the network's PairInputs (batch of 1) of every network edge, by (i, j)."""

    edges: list[LoopEdge]
    measurements: list[EdgeMeasurement]
    inputs: dict[tuple[int, int], PairInputs] = field(default_factory=dict)

    def counts(self) -> dict[str, int]:
        return {h: sum(m.how == h for m in self.measurements) for h in HOW}

    def as_dict(self) -> dict[str, Any]:
        return {"counts": self.counts(), "edges": [m.as_dict() for m in self.measurements]}


def network_motion(vo, sequence, i: int, j: int) -> tuple[PairInputs, np.ndarray, bool, float]:
    """(PairInputs, T_bi_bj [4, 4] float64, valid, scale-fit RMS px) of the VO network on frames i -> j."""
    left_i, right_i = sequence.stereo(i)
    inputs = vo.pair_inputs(left_i, sequence.left(j), right_i)
    with torch.no_grad():
        out = vo.forward(inputs, None)
    return inputs, out.T_body[0].detach().cpu().double().numpy(), bool(out.valid[0]), float(out.rms_px[0])


def measure_loop_edges(
    vo, sequence, edges: list[LoopEdge], T_vo: np.ndarray, vo_valid: np.ndarray | None, loop_cfg: Any, backend_cfg: Any
) -> NetworkLoops:
    """Measure every accepted PnP loop edge with the VO network and decide per edge (`decide`)."""
    motion_range = vo_motion_range(T_vo, vo_valid)
    cov_net = vo_noise_covariance(backend_cfg)
    kept: list[LoopEdge] = []
    records: list[EdgeMeasurement] = []
    inputs: dict[tuple[int, int], PairInputs] = {}
    for e in edges:
        pair, T_net, valid, rms = network_motion(vo, sequence, e.i, e.j)
        m = decide(e, T_net, valid, rms, motion_range, cov_net, loop_cfg)
        records.append(m)
        if m.how == "network":
            kept.append(LoopEdge(e.i, e.j, T_net, None, learned=True))
            inputs[(e.i, e.j)] = pair
        elif m.how == "pnp-fallback":
            kept.append(e)
        log.info("loop edge %d-%d: %s%s", e.i, e.j, m.how, f" ({m.reason})" if m.reason else "")
    out = NetworkLoops(kept, records, inputs)
    log.info("loop edges measured by the network: %s", out.counts())
    return out


def apply_to_detection(detection, result: NetworkLoops) -> None:
    """Reject the dropped edges' candidates (check 'network') and put the measured edges into the
    detection, in the order of its accepted candidates (LoopRecord.after_solve relies on that order)."""
    dropped = {(m.i, m.j): m.reason for m in result.measurements if m.how == "dropped"}
    for c in detection.candidates:
        if c.accepted and (c.match, c.query) in dropped:
            c.reject("network", dropped[(c.match, c.query)])
    detection.edges = list(result.edges)
    detection.stats.accepted = sum(c.accepted for c in detection.candidates)
    if dropped:
        detection.stats.rejected_by["network"] = len(dropped)


class NetworkLoopFrontend:
    """A trainer front-end (e.g. PipelineFrontend) whose measurements also carry the VO network's
    motions of the learned loop edges (Measurements.T_loop), and whose batchwise backward pulls
    their dU/dz (MeasurementGradient.xi_loop) back into the pose network.

    Args:
        base: the front-end of the frame pairs (forward / backward / modules).
        vo: the StereoVO whose pose network is trained (base's too).
        inputs: [L] PairInputs (batch of 1 each) of the learned loop edges, in the problem's order.
    """

    def __init__(self, base, vo, inputs: list[PairInputs]):
        self.base, self.vo = base, vo
        self.loop_inputs = PairInputs.stack(inputs) if inputs else None

    def __getattr__(self, name: str):  # inputs, t_cam_ns, ... of the base front-end
        return getattr(self.base, name)

    def modules(self):
        return self.base.modules()

    def _loop_motions(self, train: frozenset[str]) -> torch.Tensor | None:
        if self.loop_inputs is None:
            return None
        with torch.set_grad_enabled("vo" in train):
            return self.vo.forward(self.loop_inputs, None).T_body

    def forward(self, train: frozenset[str] = frozenset()):
        meas = self.base.forward(train)
        T_loop = self._loop_motions(train)
        return meas if T_loop is None else dataclasses.replace(meas, T_loop=T_loop)

    def backward(self, problem: Any, grad, train: frozenset[str]) -> None:
        base_backward = getattr(self.base, "backward", None)
        if base_backward is not None:
            base_backward(problem, grad, train)
        else:  # the all-at-once route of the base (stand-in front-ends of the tests)
            from islam_gtsam.frontend.measurements import backward_measurements

            backward_measurements(self.base.forward(train), problem, grad)
        if "vo" in train and grad.xi_loop is not None and self.loop_inputs is not None:
            with torch.enable_grad():
                T_loop = self._loop_motions(train)
                pairs = loop_tangent_pairs(T_loop, problem.loops, grad.xi_loop)
                if pairs:
                    torch.autograd.backward([p[0] for p in pairs], [p[1] for p in pairs])


def learning_frontend(base, vo, problem, loop_inputs: dict[tuple[int, int], PairInputs] | None):
    """`base` wrapped in a NetworkLoopFrontend when the problem has learned loop edges, else `base`."""
    learned = [e for e in problem.loops if getattr(e, "learned", False)]
    if not learned or not loop_inputs:
        return base
    missing = [(e.i, e.j) for e in learned if (e.i, e.j) not in loop_inputs]
    if missing:
        raise ValueError(f"no cached network inputs for the learned loop edges {missing}")
    return NetworkLoopFrontend(base, vo, [loop_inputs[(e.i, e.j)] for e in learned])


__all__ = [
    "HOW",
    "EdgeMeasurement",
    "NetworkLoopFrontend",
    "NetworkLoops",
    "apply_to_detection",
    "decide",
    "learning_frontend",
    "measure_loop_edges",
    "network_motion",
    "vo_motion_range",
    "vo_noise_covariance",
]
