"""Trajectory files: TUM, KITTI odometry poses and EuRoC ground-truth CSV.

Formats (one pose per line; lines that are empty or start with '#' are skipped):
- TUM: ``t_s x y z qx qy qz qw`` (quaternion xyzw, time in seconds), whitespace or comma separated.
  Timestamps are parsed from their decimal text, not through a float, so a file written with
  nanosecond digits reads back to the exact int64 nanosecond value.
- KITTI: 12 numbers, the row-major 3x4 matrix ``[R | t]`` of ``T_world_cam0`` (or whichever frame
  the file describes); no timestamps (KITTI keeps them in a separate ``times.txt``).
- EuRoC CSV (``state_groundtruth_estimate0/data.csv`` and vicon2gt exports):
  ``t_ns, p(3), q_wxyz(4)[, v(3)[, b_gyro(3), b_acc(3)]]``.

Every reader raises `IslamError` naming the file and line for bad input; every writer is atomic.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from islam_gtsam.data.sequence import GroundTruth
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import make_se3, quat_wxyz_to_rotmat, rotmat_to_quat_xyzw
from islam_gtsam.io_utils import atomic_open

log = logging.getLogger(__name__)

TRAJECTORY_FORMATS = ("auto", "tum", "kitti", "euroc")
_SPLIT = re.compile(r"[,\s]+")
_NS_PER_S = 10**9
# A rotation whose columns are further than this from orthonormal is not a rotation (KITTI files
# print 6-7 digits, so their honest error is ~1e-6).
_ORTHONORMAL_TOL = 1e-2


@dataclass(frozen=True)
class Trajectory:
    """Poses read from a file.

    Attributes:
        T_world_body: [N, 4, 4] float64 poses.
        t_ns: [N] int64 timestamps, or None where the format has none (KITTI).
        fmt: 'tum' | 'kitti' | 'euroc', the format it was read from (or 'memory').
        name: a label for tables and plots (the file stem by default).
    """

    T_world_body: np.ndarray
    t_ns: np.ndarray | None = None
    fmt: str = "memory"
    name: str = "trajectory"

    def __len__(self) -> int:
        return int(self.T_world_body.shape[0])


# ---------------------------------------------------------------------------------------------
# parsing helpers


def _data_lines(path: Path) -> list[tuple[int, list[str]]]:
    """(1-based line number, tokens) of every non-empty, non-comment line of `path`."""
    if not path.exists():
        raise IslamError(f"trajectory file {path} does not exist; check the path")
    if path.is_dir():
        raise IslamError(f"{path} is a folder, not a trajectory file; give the file itself")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise IslamError(f"{path} is not a text file; give a TUM, KITTI or EuRoC csv trajectory") from None
    out = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        out.append((lineno, [tok for tok in _SPLIT.split(stripped) if tok]))
    if not out:
        raise IslamError(f"{path} holds no poses (only comments or blank lines)")
    return out


def _floats(path: Path, lineno: int, tokens: list[str], expected: str) -> np.ndarray:
    try:
        values = np.array([float(tok) for tok in tokens], dtype=np.float64)
    except ValueError:
        raise IslamError(f"{path}:{lineno}: expected numbers '{expected}', got '{' '.join(tokens)}'") from None
    if not np.all(np.isfinite(values)):
        raise IslamError(f"{path}:{lineno}: non-finite value (nan/inf) in '{' '.join(tokens)}'")
    return values


def seconds_text_to_ns(text: str) -> int:
    """Decimal seconds as written ('1403715273.262142976', '1.5e-3') -> int nanoseconds, exact.

    Digits beyond the nanosecond are rounded half-to-even. Raises ValueError on non-numbers.
    """
    try:
        value = Decimal(text)
    except InvalidOperation:
        raise ValueError(f"not a number: {text!r}") from None
    if not value.is_finite():
        raise ValueError(f"not a finite number: {text!r}")
    return int((value * _NS_PER_S).to_integral_value(rounding=ROUND_HALF_EVEN))


def ns_to_seconds_text(t_ns: int) -> str:
    """int nanoseconds -> seconds with exactly 9 decimals ('-0.000000001' for -1)."""
    t_ns = int(t_ns)
    sign = "-" if t_ns < 0 else ""
    whole, frac = divmod(abs(t_ns), _NS_PER_S)
    return f"{sign}{whole}.{frac:09d}"


def _parse_ns(path: Path, lineno: int, token: str, unit: str) -> int:
    try:
        if unit == "ns":
            return int(token) if token.lstrip("+-").isdigit() else int(Decimal(token).to_integral_value())
        return seconds_text_to_ns(token)
    except (ValueError, InvalidOperation):
        raise IslamError(f"{path}:{lineno}: timestamp '{token}' is not a number") from None


def _check_increasing(path: Path, t_ns: np.ndarray, linenos: list[int]) -> None:
    steps = np.diff(t_ns)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise IslamError(
            f"{path}:{linenos[i]}: timestamp {ns_to_seconds_text(t_ns[i])} s is not after "
            f"the previous one ({ns_to_seconds_text(t_ns[i - 1])} s); sort the file by time "
            "and drop duplicates"
        )


def _rotations_from_quats(path: Path, linenos: list[int], quat_wxyz: np.ndarray) -> np.ndarray:
    """Quaternions [N, 4] (w, x, y, z) -> normalized rotations [N, 3, 3]; zero length is an error."""
    norm = np.linalg.norm(quat_wxyz, axis=1)
    bad = np.flatnonzero(norm < 1e-6)
    if bad.size:
        raise IslamError(f"{path}:{linenos[int(bad[0])]}: quaternion has zero length; expected a unit quaternion")
    far = np.flatnonzero(np.abs(norm - 1.0) > 1e-2)
    if far.size:
        # Files print few digits, so small deviations are normal; large ones mean wrong columns.
        log.warning(
            "%s:%d: quaternion norm %.4f is far from 1 (normalized; %d such lines); check the column order",
            path,
            linenos[int(far[0])],
            norm[far[0]],
            far.size,
        )
    return quat_wxyz_to_rotmat(quat_wxyz / norm[:, None])


def _format_float(x: float) -> str:
    # repr gives the shortest text that reads back to the same float64 (>= 9 significant digits
    # where they matter, and no trailing noise where they do not).
    return repr(float(x))


def _check_poses(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"poses must be [N, 4, 4], got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError("poses contain non-finite values; refusing to write them")
    return T


# ---------------------------------------------------------------------------------------------
# TUM


def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory file.

    Returns:
        t_ns: [N] int64 nanosecond timestamps (exact from the file's decimal text), strictly increasing.
        T_world_body: [N, 4, 4] float64 poses (quaternions normalized).
    """
    path = Path(path)
    rows = _data_lines(path)
    t_ns = np.empty(len(rows), dtype=np.int64)
    values = np.empty((len(rows), 7))
    for i, (lineno, tokens) in enumerate(rows):
        if len(tokens) != 8:
            raise IslamError(f"{path}:{lineno}: a TUM line has 8 values 't_s x y z qx qy qz qw', found {len(tokens)}")
        t_ns[i] = _parse_ns(path, lineno, tokens[0], "s")
        values[i] = _floats(path, lineno, tokens[1:], "x y z qx qy qz qw")
    linenos = [lineno for lineno, _ in rows]
    _check_increasing(path, t_ns, linenos)
    quat_wxyz = values[:, [6, 3, 4, 5]]
    T = make_se3(_rotations_from_quats(path, linenos, quat_wxyz), values[:, :3])
    return t_ns, T


def write_tum(path: str | os.PathLike, t_ns: np.ndarray, T_world_body: np.ndarray, header: bool = True) -> Path:
    """Write poses T_world_body [N, 4, 4] at t_ns [N] (int64 ns) as a TUM file, atomically.

    Timestamps are written as seconds with 9 decimals (nanosecond-exact); positions and
    quaternions (xyzw, w >= 0) with the shortest digits that round-trip float64.
    """
    T = _check_poses(T_world_body)
    t_ns = np.asarray(t_ns)
    if t_ns.shape != (T.shape[0],) or not np.issubdtype(t_ns.dtype, np.integer):
        raise ValueError(f"t_ns must be integer nanoseconds [{T.shape[0]}], got {t_ns.dtype} {t_ns.shape}")
    quat_xyzw = rotmat_to_quat_xyzw(T[:, :3, :3])
    lines = ["# t_s x y z qx qy qz qw\n"] if header else []
    for t, pose, q in zip(t_ns, T, quat_xyzw):
        values = " ".join(_format_float(v) for v in (*pose[:3, 3], *q))
        lines.append(f"{ns_to_seconds_text(t)} {values}\n")
    path = Path(path)
    with atomic_open(path, "w") as handle:
        handle.writelines(lines)
    return path


# ---------------------------------------------------------------------------------------------
# KITTI


def read_kitti_poses(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI odometry pose file (12 numbers per line, row-major 3x4). Returns [N, 4, 4].

    The matrices are kept as written (no re-orthonormalization), as the KITTI devkit uses them;
    a rotation block that is far from orthonormal is an error.
    """
    path = Path(path)
    rows = _data_lines(path)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    for i, (lineno, tokens) in enumerate(rows):
        if len(tokens) != 12:
            raise IslamError(
                f"{path}:{lineno}: a KITTI pose line has 12 values (row-major 3x4 [R|t]), found {len(tokens)}"
            )
        T[i, :3, :] = _floats(path, lineno, tokens, "r11 r12 r13 tx r21 ... tz").reshape(3, 4)
    R = T[:, :3, :3]
    deviation = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero(deviation > _ORTHONORMAL_TOL)
    if bad.size:
        raise IslamError(
            f"{path}:{rows[int(bad[0])][0]}: the 3x3 block is not a rotation "
            f"(|R^T R - I| = {deviation[bad[0]]:.3g}); is this a KITTI pose file?"
        )
    return T


def write_kitti_poses(path: str | os.PathLike, T: np.ndarray) -> Path:
    """Write poses T [N, 4, 4] as a KITTI pose file (row-major 3x4 per line), atomically."""
    T = _check_poses(T)
    lines = [" ".join(_format_float(v) for v in pose[:3, :].reshape(-1)) + "\n" for pose in T]
    path = Path(path)
    with atomic_open(path, "w") as handle:
        handle.writelines(lines)
    return path


def read_kitti_times(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI ``times.txt`` (one time in seconds per line) -> [N] int64 nanoseconds."""
    path = Path(path)
    rows = _data_lines(path)
    t_ns = np.empty(len(rows), dtype=np.int64)
    for i, (lineno, tokens) in enumerate(rows):
        if len(tokens) != 1:
            raise IslamError(f"{path}:{lineno}: a times.txt line has one value (seconds), found {len(tokens)}")
        t_ns[i] = _parse_ns(path, lineno, tokens[0], "s")
    _check_increasing(path, t_ns, [lineno for lineno, _ in rows])
    return t_ns


# ---------------------------------------------------------------------------------------------
# EuRoC CSV


_EUROC_COLUMNS = {8: "t_ns p q_wxyz", 11: "t_ns p q_wxyz v", 17: "t_ns p q_wxyz v b_gyro b_acc"}


def read_euroc_csv(path: str | os.PathLike) -> GroundTruth:
    """Read EuRoC ground truth ``t_ns, p(3), q_wxyz(4)[, v(3)[, b_gyro(3), b_acc(3)]]``.

    Returns a `GroundTruth` with T_world_body [N, 4, 4] and, where the file has the columns,
    v_world [N, 3], bias_gyro [N, 3] and bias_acc [N, 3].
    """
    path = Path(path)
    rows = _data_lines(path)
    ncol = len(rows[0][1])
    if ncol not in _EUROC_COLUMNS:
        raise IslamError(
            f"{path}:{rows[0][0]}: an EuRoC csv line has 8, 11 or 17 values ({_EUROC_COLUMNS[17]}), found {ncol}"
        )
    t_ns = np.empty(len(rows), dtype=np.int64)
    values = np.empty((len(rows), ncol - 1))
    for i, (lineno, tokens) in enumerate(rows):
        if len(tokens) != ncol:
            raise IslamError(
                f"{path}:{lineno}: expected {ncol} values like the first line "
                f"({_EUROC_COLUMNS[ncol]}), found {len(tokens)}"
            )
        t_ns[i] = _parse_ns(path, lineno, tokens[0], "ns")
        values[i] = _floats(path, lineno, tokens[1:], _EUROC_COLUMNS[ncol])
    linenos = [lineno for lineno, _ in rows]
    _check_increasing(path, t_ns, linenos)
    T = make_se3(_rotations_from_quats(path, linenos, values[:, 3:7]), values[:, :3])
    v = values[:, 7:10] if ncol >= 11 else None
    bias_gyro = values[:, 10:13] if ncol == 17 else None
    bias_acc = values[:, 13:16] if ncol == 17 else None
    return GroundTruth(t_ns, T, v, bias_gyro, bias_acc)


# ---------------------------------------------------------------------------------------------
# detection


def detect_format(path: str | os.PathLike) -> str:
    """'tum' | 'kitti' | 'euroc' from the first data line's column count (and integer ns stamps)."""
    path = Path(path)
    lineno, tokens = _data_lines(path)[0]
    n = len(tokens)
    if n == 12:
        return "kitti"
    if n in (11, 17):
        return "euroc"
    if n == 8:
        # An EuRoC csv with only pose columns also has 8 values: its stamp is an integer count of
        # nanoseconds (>= 1e10 for any real clock), a TUM stamp is seconds.
        first = tokens[0]
        if first.isdigit() and len(first) >= 11:
            return "euroc"
        return "tum"
    raise IslamError(
        f"{path}:{lineno}: cannot tell the format from {n} values per line; expected 8 "
        "(TUM: t x y z qx qy qz qw), 12 (KITTI 3x4) or 17 (EuRoC csv); or pass the format"
    )


def read_trajectory(
    path: str | os.PathLike, fmt: str = "auto", name: str | None = None, times_path: str | os.PathLike | None = None
) -> Trajectory:
    """Read a TUM, KITTI or EuRoC csv trajectory file; fmt='auto' detects it.

    For KITTI, `times_path` (a times.txt) adds timestamps.
    """
    if fmt not in TRAJECTORY_FORMATS:
        raise IslamError(f"unknown trajectory format '{fmt}'; use one of {', '.join(TRAJECTORY_FORMATS)}")
    path = Path(path)
    if fmt == "auto":
        fmt = detect_format(path)
    label = name or path.stem
    if fmt == "tum":
        t_ns, T = read_tum(path)
        return Trajectory(T, t_ns, "tum", label)
    if fmt == "euroc":
        gt = read_euroc_csv(path)
        return Trajectory(gt.T_world_body, gt.t_ns, "euroc", label)
    T = read_kitti_poses(path)
    if times_path is None:
        return Trajectory(T, None, "kitti", label)
    times = read_kitti_times(times_path)
    if times.shape[0] != T.shape[0]:
        raise IslamError(
            f"{times_path} has {times.shape[0]} times but {path} has {T.shape[0]} poses; "
            "give the times.txt of the same sequence"
        )
    return Trajectory(T, times, "kitti", label)
