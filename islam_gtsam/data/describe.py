"""Human-readable summary of a `Sequence` (the text of `islam-gtsam info`)."""

from __future__ import annotations

import numpy as np

from islam_gtsam.data.sequence import Sequence


def _span(t_ns: np.ndarray, with_duration: bool = True) -> str:
    """'t0 .. t1 s (d s)' of int64 ns stamps [N]."""
    t0, t1 = int(t_ns[0]), int(t_ns[-1])
    text = f"{t0 * 1e-9:.3f} .. {t1 * 1e-9:.3f} s"
    return text + f" ({(t1 - t0) * 1e-9:.3f} s)" if with_duration else text


def _matrix_lines(T: np.ndarray, indent: str) -> list[str]:
    return [indent + "[" + " ".join(f"{v:+.6f}" for v in row) + "]" for row in np.asarray(T)]


def describe_sequence(seq: Sequence) -> str:
    """Multi-line summary: frames, duration, rates, resolution, intrinsics, baseline, T_body_cam0, IMU, ground truth."""
    cam = seq.camera
    lines = [
        f"sequence      {seq.name}",
        f"format        {seq.format}  ({seq.metadata.get('source', seq.format)})",
        f"root          {seq.root}",
        _frames_line(seq),
        f"duration      {seq.duration_s:.3f} s (stamps {_span(seq.t_ns, False)})" if len(seq) else "duration      0 s",
        f"frame rate    {seq.frame_rate_hz:.3f} Hz (median)",
        f"resolution    {cam.width_px} x {cam.height_px} px (rectified)",
        f"intrinsics    fx={cam.fx:.4f} fy={cam.fy:.4f} cx={cam.cx:.4f} cy={cam.cy:.4f} px",
        f"baseline      {seq.baseline_m:.6f} m",
        "T_body_cam0",
        *_matrix_lines(seq.T_body_cam0, "              "),
    ]
    lines += _imu_lines(seq)
    g = seq.gravity_world
    lines.append(f"gravity       [{g[0]:+.3f}, {g[1]:+.3f}, {g[2]:+.3f}] m/s^2 in the world frame")
    lines += _groundtruth_lines(seq)
    lines += _notes(seq)
    return "\n".join(lines) + "\n"


def _frames_line(seq: Sequence) -> str:
    if "has_right" in seq.metadata:  # sparse excerpts where some frames lack their right image
        return f"frames        {len(seq)} frames ({int(np.sum(seq.metadata['has_right']))} with a right image)"
    return f"frames        {len(seq)} stereo frames"


def _imu_lines(seq: Sequence) -> list[str]:
    imu = seq.imu
    if imu is None or len(imu) == 0:
        return ["imu           absent"]
    covers = bool(len(seq)) and imu.t_ns[0] <= seq.t_ns[0] and imu.t_ns[-1] >= seq.t_ns[-1]
    gaps_s = np.diff(imu.t_ns) * 1e-9 if len(imu) > 1 else np.zeros(1)
    return [
        f"imu           {len(imu)} samples at {imu.rate_hz:.3f} Hz (median), span {_span(imu.t_ns)}",
        f"              largest gap {gaps_s.max():.4f} s; covers all frames: {'yes' if covers else 'NO'}",
    ]


def _groundtruth_lines(seq: Sequence) -> list[str]:
    gt = seq.groundtruth
    if gt is None or len(gt) == 0:
        return ["groundtruth   absent"]
    at_frames = seq.groundtruth_at_frames()
    n_frames = 0 if at_frames is None else len(at_frames)
    source = seq.metadata.get("groundtruth_file", "from the sequence")
    return [
        f"groundtruth   present: {len(gt)} poses, span {_span(gt.t_ns)}, {source}",
        f"              covers {n_frames} of {len(seq)} frames; velocities: "
        f"{'yes' if gt.v_world is not None else 'no'}; IMU biases: "
        f"{'yes' if gt.bias_gyro is not None else 'no'}",
    ]


def _notes(seq: Sequence) -> list[str]:
    out = []
    if "frame_index" in seq.metadata:
        out.append(f"frame index   {', '.join(str(int(i)) for i in seq.metadata['frame_index'])}")
    if "world" in seq.metadata:
        out.append(f"world frame   {seq.metadata['world']}")
    if "subset" in seq.metadata:
        sub = seq.metadata["subset"]
        out.append(f"subset        start={sub['start']} count={sub['count']} stride={sub['stride']}")
    return out
