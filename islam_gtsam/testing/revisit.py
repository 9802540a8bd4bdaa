"""A rendered stereo sequence that revisits places, with its true revisits, for tests and benchmarks.

The body flies `laps` circles around the middle of a simulated room (islam_gtsam.sim), the
camera looking along the motion; from lap to lap the radius shrinks, the height and the yaw
wobble, so a revisit sees the same walls from a pose 0.1-0.4 m and a few degrees away (not the
identical image). Frames are rendered lazily (each on first use, then cached), so the
Sequence reads like any other.

True revisits: frame pairs (m, q), q - m >= min_frame_gap, whose cameras are within
`radius_m` of each other and look within `angle_deg` of the same direction.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from islam_gtsam.config import SimConfig
from islam_gtsam.data.sequence import GroundTruth, Sequence
from islam_gtsam.data.trajectory_io import write_tum
from islam_gtsam.geometry.lie import invert_se3, make_se3, so3_log
from islam_gtsam.sim.profiles import body_rotations, camera_preset
from islam_gtsam.sim.synth import make_plan, render_frame


@dataclass
class RevisitSequence:
    """sequence: the lazily rendered frames; T_world_body [N, 4, 4], v_world [N, 3]: truth at the
    frames; plan: the simulator's plan (sim.synth.render_frame(plan, k) also gives true depth)."""

    sequence: Sequence
    T_world_body: np.ndarray
    v_world: np.ndarray
    plan: Any = None

    def true_revisits(self, min_frame_gap: int, radius_m: float = 0.5, angle_deg: float = 25.0) -> np.ndarray:
        """[P, 2] (m, q) pairs that revisit a place (see the module docstring)."""
        T_wc = self.T_world_body @ self.sequence.T_body_cam0
        p = T_wc[:, :3, 3]
        z = T_wc[:, :3, 2]
        dist = np.linalg.norm(p[:, None] - p[None], axis=-1)
        cos = np.clip(z @ z.T, -1.0, 1.0)
        n = p.shape[0]
        m, q = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        ok = (q - m >= min_frame_gap) & (dist < radius_m) & (cos > np.cos(np.radians(angle_deg)))
        return np.stack([m[ok], q[ok]], 1)

    def relative_pose(self, i: int, j: int) -> np.ndarray:
        """True T_bi_bj [4, 4]."""
        return invert_se3(self.T_world_body[i]) @ self.T_world_body[j]


def circle_trajectory(
    laps: float, period_s: float, T_body_cam0: np.ndarray, rate_hz: float = 100.0
) -> tuple[np.ndarray, np.ndarray]:
    """(t_s [K], T_world_body [K, 4, 4]) of the shrinking, wobbling circle (module docstring)."""
    t = np.arange(0.0, (laps + 0.3) * period_s + 2.0, 1.0 / rate_hz)
    angle = 2 * np.pi * t / period_s
    radius = 1.6 - 0.15 * t / period_s
    p = np.stack(
        [radius * np.cos(angle), radius * np.sin(angle), 1.4 + 0.1 * np.sin(2 * np.pi * t / (1.7 * period_s))], 1
    )
    yaw = angle + np.pi / 2 + 0.08 * np.sin(2 * np.pi * t / (1.3 * period_s))
    pitch = 0.05 + 0.04 * np.sin(2 * np.pi * t / (0.9 * period_s))
    roll = 0.03 * np.sin(2 * np.pi * t / (0.7 * period_s))
    return t, make_se3(body_rotations(yaw, pitch, roll, T_body_cam0), p)


def revisit_sequence(
    laps: float = 1.6,
    period_s: float = 8.0,
    rate_hz: float = 4.0,
    width_px: int = 376,
    height_px: int = 240,
    seed: int = 0,
) -> RevisitSequence:
    """Plan (not yet render) a revisiting room flight; frames render on first read."""
    preset = camera_preset("euroc")
    t_s, T = circle_trajectory(laps, period_s, preset.T_body_cam0)
    t0_ns = 1_000_000_000_000
    with tempfile.TemporaryDirectory(prefix="islam-loop-") as tmp:
        path = Path(tmp) / "circle.txt"
        write_tum(path, t0_ns + np.round(t_s * 1e9).astype(np.int64), T)
        sim = SimConfig(
            trajectory=str(path),
            world="room",
            width_px=width_px,
            height_px=height_px,
            camera_rate_hz=rate_hz,
            duration_s=laps * period_s,
            clutter=25,
        )
        plan = make_plan(sim, seed)

    @cache
    def load(k: int) -> tuple[np.ndarray, np.ndarray]:
        frame = render_frame(plan, k)
        return frame.left, frame.right

    samples = plan.spline.sample(plan.seconds(plan.frame_t_ns))
    sequence = Sequence(
        name=f"loop-circle-{laps:g}laps",
        format="euroc",
        root="",
        t_ns=plan.frame_t_ns.copy(),
        camera=plan.camera,
        baseline_m=plan.baseline_m,
        T_body_cam0=plan.T_body_cam0,
        load_stereo=load,
        imu=plan.imu,
        groundtruth=GroundTruth(plan.frame_t_ns.copy(), samples.T_world_body, samples.v_world),
        metadata={"source": "islam_gtsam.testing.revisit", "laps": laps, "period_s": period_s},
    )
    return RevisitSequence(sequence, samples.T_world_body, samples.v_world, plan)


def rotation_error_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Angle (deg) of R_a^T R_b."""
    return float(np.degrees(np.linalg.norm(so3_log(T_a[:3, :3].T @ T_b[:3, :3]))))
