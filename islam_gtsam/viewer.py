"""Live 3-D view of a run with rerun (optional extra `viewer`: pip install 'islam-gtsam[viewer]').

`RerunViewer` logs, per frame of `run --online` (an `online.OnlineFrame`):
- `camera/left`: the current left image; `camera/flow`: the pair's flow on the 1/4 grid (colour-coded);
- `world/pvgo`: the online trajectory so far (each frame's pose right after its update) and the
  current body pose; `world/vo`: the chained VO; `world/groundtruth`: the ground truth, when given;
- `world/points`: a sparse point cloud from the stereo depth of keyframes (every `keyframe_every`
  frames, a subsample of the valid depth pixels, in world coordinates);
- `world/loops`: loop edges (line segments between the two frames) as they are accepted (`log_loop`).

`--save-rrd FILE` writes a recording that `rerun FILE` opens later; `--viewer` also spawns the
viewer when a display is there, else it only writes the file (a default one in the run folder).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from islam_gtsam.errors import IslamError

log = logging.getLogger(__name__)


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise IslamError("the viewer needs rerun-sdk: pip install 'islam-gtsam[viewer]' (or rerun-sdk)") from None
    return rr


def flow_to_rgb(flow: np.ndarray) -> np.ndarray:
    """[2, h, w] flow -> [h, w, 3] uint8 (hue = direction, value = magnitude / its 99th percentile)."""
    u, v = flow[0], flow[1]
    mag = np.hypot(u, v)
    scale = max(float(np.nanpercentile(mag, 99)), 1e-6) if np.isfinite(mag).any() else 1.0
    hue = (np.arctan2(v, u) / (2 * np.pi)) % 1.0
    val = np.clip(np.nan_to_num(mag / scale), 0.0, 1.0)
    h6 = hue * 6.0
    i = np.floor(h6).astype(int) % 6
    f = h6 - np.floor(h6)
    p, q, t = np.zeros_like(val), val * (1 - f), val * f
    rgb = np.choose(
        i[None], [np.stack(c) for c in ((val, t, p), (q, val, p), (p, val, t), (p, q, val), (t, p, val), (val, p, q))]
    )
    return (np.moveaxis(rgb, 0, -1) * 255).astype(np.uint8)


class RerunViewer:
    """A rerun recording of an online run (module doc). Call `on_frame` per frame, `close` at the end."""

    def __init__(
        self,
        rrd_path: str | Path | None,
        spawn: bool = False,
        groundtruth: np.ndarray | None = None,
        keyframe_every: int = 10,
        points_per_keyframe: int = 300,
        T_body_cam0: np.ndarray | None = None,
        K_q: np.ndarray | None = None,
    ):
        rr = _rerun()
        self.rr = rr
        self.rec = rr.RecordingStream("islam-gtsam")
        if spawn and (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            self.rec.spawn()
        elif spawn:
            log.info("viewer: no display; writing the recording only")
        if rrd_path is not None:
            Path(rrd_path).parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(rrd_path))
        self.rrd_path = rrd_path
        self.keyframe_every = max(1, int(keyframe_every))
        self.points_per_keyframe = int(points_per_keyframe)
        self.T_body_cam0 = np.eye(4) if T_body_cam0 is None else np.asarray(T_body_cam0, float)
        self.K_q = K_q
        self._pvgo: list[np.ndarray] = []
        self._vo: list[np.ndarray] = []
        self._rng = np.random.default_rng(0)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if groundtruth is not None:
            self.rec.log(
                "world/groundtruth",
                rr.LineStrips3D([np.asarray(groundtruth)[:, :3, 3]], colors=[[120, 120, 120]]),
                static=True,
            )

    def on_frame(self, frame) -> None:
        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=frame.k)
        rec.set_time("time", timestamp=frame.t_ns * 1e-9)
        T = np.asarray(frame.T_world_body, float)
        self._pvgo.append(T[:3, 3].copy())
        self._vo.append((self._vo_pose(frame.T_vo))[:3, 3].copy())
        rec.log("world/pvgo", rr.LineStrips3D([np.asarray(self._pvgo)], colors=[[40, 160, 255]]))
        rec.log("world/vo", rr.LineStrips3D([np.asarray(self._vo)], colors=[[255, 140, 0]]))
        rec.log("world/body", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        left = np.asarray(frame.left)
        rec.log("camera/left", rr.Image(left))
        inputs = frame.inputs
        if inputs is not None:
            flow = inputs.flow[0].detach().cpu().numpy()
            rec.log("camera/flow", rr.Image(flow_to_rgb(flow)))
            if frame.k % self.keyframe_every == 0:
                pts = self._points(inputs, T)
                if pts is not None:
                    rec.log(f"world/points/kf{frame.k}", rr.Points3D(pts, colors=[[200, 200, 200]], radii=0.01))

    def _vo_pose(self, T_vo: np.ndarray) -> np.ndarray:
        if not hasattr(self, "_T_vo_chain"):
            self._T_vo_chain = np.eye(4)
        self._T_vo_chain = self._T_vo_chain @ np.asarray(T_vo, float)
        return self._T_vo_chain

    def set_vo_origin(self, T_world_body0: np.ndarray) -> None:
        """The chained VO starts at this pose (the run's first state)."""
        self._T_vo_chain = np.asarray(T_world_body0, float).copy()

    def _points(self, inputs, T_world_body: np.ndarray) -> np.ndarray | None:
        """Back-projected depth pixels of the pair's first frame (1/4 grid), subsampled, in world."""
        depth = inputs.depth[0].detach().cpu().numpy()
        depth = depth[0] if depth.ndim == 3 else depth
        K = inputs.K[0].detach().cpu().numpy() if self.K_q is None else self.K_q
        ok = np.isfinite(depth) & (depth > 0.1) & (depth < 50.0)
        idx = np.flatnonzero(ok.ravel())
        if idx.size == 0:
            return None
        idx = self._rng.choice(idx, size=min(self.points_per_keyframe, idx.size), replace=False)
        y, x = np.divmod(idx, depth.shape[1])
        z = depth.ravel()[idx]
        p_cam = np.stack([(x - K[0, 2]) / K[0, 0] * z, (y - K[1, 2]) / K[1, 1] * z, z], 1)
        T = T_world_body @ self.T_body_cam0
        return p_cam @ T[:3, :3].T + T[:3, 3]

    def log_loop(self, T_i: np.ndarray, T_j: np.ndarray) -> None:
        """A loop edge accepted between two frames (poses [4, 4])."""
        self.rec.log("world/loops", self.rr.LineStrips3D([np.stack([T_i[:3, 3], T_j[:3, 3]])], colors=[[255, 40, 40]]))

    def close(self) -> None:
        self.rec.flush()
        if hasattr(self.rec, "disconnect"):
            self.rec.disconnect()
