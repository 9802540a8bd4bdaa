"""KITTI readers: odometry sequences, the sparse-frame excerpt layout, raw drives, gtsam's KITTI IMU.

KITTI odometry (`sequences/XX/`): `image_0/`, `image_1/` (rectified gray, %06d.png), `calib.txt`
(P0..P3, 3x4 row-major), `times.txt` (seconds), ground truth `poses/XX.txt` (3x4 T_world_cam0 per
line) found at `../../poses/XX.txt` or in the sequence folder. body = cam0 (T_body_cam0 = I), no IMU.
The world is the first cam0 frame of the poses file (x right, y down, z forward), so gravity in it
is about [0, +9.81, 0]; it enters nothing since there is no IMU, and keeping the poses file's own
frame keeps results comparable with every KITTI tool.

Sparse-frame excerpt (the layout of `shared/data/kitti/06_frames`): `calib.yaml` (fx, fy, cx, cy,
baseline_m, width, height), left frames `<prefix>-<N>.png`, right frames `<prefix>-<N>-R.png`,
`<seq>_poses.txt` and `<seq>_times.txt` for the whole sequence. Only the frames present are read;
ground truth and stamps are matched by frame index N. Frames without a right image can be read
with `Sequence.left(k)`; `stereo(k)` on them is an IslamError.

KITTI raw (`<date>/<date>_drive_XXXX_sync/`): `image_00/`, `image_01/` (`data/*.png`,
`timestamps.txt`), `oxts/` (`data/*.txt`, `timestamps.txt`; without it the drive has no IMU and
no ground truth), calibration `calib_cam_to_cam.txt`,
`calib_imu_to_velo.txt`, `calib_velo_to_cam.txt` in the date folder (or the drive folder). A
sibling `..._extract/oxts/` (100 Hz) is preferred over the synced 10 Hz one when present.
body = IMU; T_body_cam0 = (R_rect_00 T_cam0_velo T_velo_imu)^-1; gyro (wf, wl, wu) and specific
force (af, al, au) in the IMU frame; ground truth from lat/lon/alt/roll/pitch/yaw with the devkit's
Mercator projection (scale = cos(lat0)), R = Rz(yaw) Ry(pitch) Rx(roll), translated so the first
pose sits at the origin but NOT rotated (pykitti's choice), so the world stays gravity-aligned
(x east, y north, z up) and v_world = (ve, vn, vu).
"""

from __future__ import annotations

import logging
import re
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import yaml

from islam_gtsam.data.sequence import (
    GroundTruth,
    ImuSamples,
    PinholeCamera,
    Sequence,
    check_imu,
    check_increasing,
    list_images,
    read_gray,
)
from islam_gtsam.data.trajectory_io import read_kitti_poses, read_kitti_times, seconds_text_to_ns
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import invert_se3, make_se3

log = logging.getLogger(__name__)

EARTH_RADIUS_M = 6378137.0  # the devkit's Mercator radius
KITTI_ODOMETRY_GRAVITY = np.array([0.0, 9.81, 0.0])  # world = first cam0 frame, y down


# ------------------------------------------------------------------ small parsers
def read_key_values(path: Path) -> dict[str, np.ndarray]:
    """A KITTI calibration file of 'KEY: numbers' lines -> {key: float64 [n]}; non-numeric lines skipped."""
    path = Path(path)
    if not path.is_file():
        raise IslamError(f"{path}: file not found")
    out: dict[str, np.ndarray] = {}
    for line in path.read_text(errors="replace").splitlines():
        key, sep, rest = line.partition(":")
        if not sep:
            continue
        try:
            out[key.strip()] = np.asarray([float(x) for x in rest.split()], dtype=np.float64)
        except ValueError:
            continue  # e.g. calib_time: 09-Jan-2012 13:57:47
    return out


def _need(calib: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    value = calib.get(key)
    if value is None or value.size != size:
        raise IslamError(f"{path}: needs '{key}:' with {size} numbers")
    return value


def _datetime_to_ns(text: str) -> int:
    """'2011-09-26 13:02:25.964389445' (UTC) -> int ns, keeping all nine fraction digits."""
    stamp = text.strip()
    whole, _, fraction = stamp.partition(".")
    seconds = datetime.strptime(whole, "%Y-%m-%d %H:%M:%S").replace(tzinfo=UTC).timestamp()
    digits = (fraction + "000000000")[:9] if fraction else "0"
    return int(round(seconds)) * 1_000_000_000 + int(digits)


def read_datetime_file(path: Path) -> np.ndarray:
    """KITTI raw timestamps.txt -> int64 ns [N], strictly increasing."""
    path = Path(path)
    if not path.is_file():
        raise IslamError(f"{path}: file not found")
    out = []
    for line_no, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if line.strip():
            try:
                out.append(_datetime_to_ns(line))
            except ValueError:
                raise IslamError(
                    f"{path}:{line_no}: expected 'YYYY-MM-DD HH:MM:SS.fffffffff', got '{line[:40]}'"
                ) from None
    t_ns = np.asarray(out, dtype=np.int64)
    check_increasing(t_ns, str(path))
    return t_ns


def _pair_loader(left: list[Path], right: list[Path]):
    return lambda k: (read_gray(left[k]), read_gray(right[k]))


def _image_size(path: Path) -> tuple[int, int]:
    image = read_gray(path)
    return int(image.shape[1]), int(image.shape[0])


# ------------------------------------------------------------------ KITTI odometry
def is_kitti_frames_excerpt(path: Path) -> bool:
    """True for the sparse-frame layout (calib.yaml with <prefix>-<N>.png frames)."""
    return (path / "calib.yaml").is_file() and any(_FRAME_RE.match(p.name) for p in path.glob("*.png"))


def read_kitti_odometry(path: str | Path) -> Sequence:
    """A KITTI odometry sequence folder (or the sparse-frame excerpt layout) -> Sequence."""
    seq = Path(path)
    if not seq.is_dir():
        raise IslamError(f"{seq}: folder not found")
    if is_kitti_frames_excerpt(seq):
        return read_kitti_frames_excerpt(seq)
    left, right = list_images(seq / "image_0"), list_images(seq / "image_1")
    if len(left) != len(right):
        raise IslamError(f"{seq}: stereo count mismatch: image_0 has {len(left)} images, image_1 {len(right)}")
    calib_path = seq / "calib.txt"
    calib = read_key_values(calib_path)
    P0, P1 = _need(calib, "P0", 12, calib_path).reshape(3, 4), _need(calib, "P1", 12, calib_path).reshape(3, 4)
    t_ns = read_kitti_times(seq / "times.txt")
    if len(t_ns) != len(left):
        raise IslamError(f"{seq / 'times.txt'}: {len(t_ns)} stamps for {len(left)} frames")
    width, height = _image_size(left[0])
    groundtruth, poses_path = None, _find_poses(seq)
    if poses_path is not None:
        T = read_kitti_poses(poses_path)
        if len(T) != len(t_ns):
            raise IslamError(f"{poses_path}: {len(T)} poses for {len(t_ns)} frames")
        groundtruth = GroundTruth(t_ns.copy(), T)
    return Sequence(
        name=seq.name,
        format="kitti",
        root=str(seq),
        t_ns=t_ns,
        camera=PinholeCamera(P0[0, 0], P0[1, 1], P0[0, 2], P0[1, 2], width, height),
        baseline_m=_baseline_from_projections(P0, P1, calib_path),
        T_body_cam0=np.eye(4),
        load_stereo=_pair_loader(left, right),
        load_left=lambda k: read_gray(left[k]),
        imu=None,
        gravity_world=KITTI_ODOMETRY_GRAVITY.copy(),
        groundtruth=groundtruth,
        metadata={
            "source": "KITTI odometry",
            "poses_file": str(poses_path) if poses_path else "",
            "world": "first cam0 frame of the poses file (y down)",
        },
    )


def _baseline_from_projections(P0: np.ndarray, P1: np.ndarray, path: Path) -> float:
    """Rectified baseline from P0, P1 (P_i[0, 3] = -fx * x_i of camera i in the cam0 frame)."""
    baseline_m = float(-(P1[0, 3] - P0[0, 3]) / P1[0, 0])
    if not baseline_m > 0:
        raise IslamError(f"{path}: P1 does not place cam1 to the right of cam0 (baseline {baseline_m:.3f} m)")
    return baseline_m


def _find_poses(seq: Path) -> Path | None:
    """The poses file of a sequence: dataset/poses/XX.txt beside sequences/, or one in the folder."""
    for candidate in (seq.parent.parent / "poses" / f"{seq.name}.txt", seq / "poses.txt", seq / f"{seq.name}.txt"):
        if candidate.is_file():
            return candidate
    log.info("%s: no ground-truth poses file found", seq)
    return None


_FRAME_RE = re.compile(r"^(?P<prefix>.+)-(?P<index>\d+)(?P<right>-R)?\.png$")


def read_kitti_frames_excerpt(folder: Path) -> Sequence:
    """The sparse-frame excerpt layout (see the module docstring) -> Sequence of the frames present."""
    camera, baseline_m = _excerpt_calibration(folder / "calib.yaml")
    left, right = _excerpt_frames(folder)
    index = np.array(sorted(left), dtype=np.int64)
    times_path, poses_path = _one_file(folder, "*_times.txt"), _one_file(folder, "*_poses.txt")
    assert times_path is not None  # _one_file raises for a missing timestamps file
    times_ns = read_kitti_times(times_path)
    if index[-1] >= len(times_ns):
        raise IslamError(f"{times_path}: {len(times_ns)} stamps, but frame {index[-1]} is present")
    groundtruth = None
    if poses_path is not None:
        T = read_kitti_poses(poses_path)
        if len(T) != len(times_ns):
            raise IslamError(f"{poses_path}: {len(T)} poses for {len(times_ns)} stamps in {times_path.name}")
        groundtruth = GroundTruth(times_ns.copy(), T)  # the whole sequence; frames pick theirs by stamp
    left_files = [left[i] for i in index]
    right_files = [right.get(int(i)) for i in index]

    def load_stereo(k: int) -> tuple[np.ndarray, np.ndarray]:
        right_file = right_files[k]
        if right_file is None:
            raise IslamError(
                f"{folder}: frame {index[k]} has no right image "
                f"(right images exist for frames {sorted(right)}); use Sequence.left(k)"
            )
        return read_gray(left_files[k]), read_gray(right_file)

    return Sequence(
        name=folder.name,
        format="kitti",
        root=str(folder),
        t_ns=times_ns[index],
        camera=camera,
        baseline_m=baseline_m,
        T_body_cam0=np.eye(4),
        load_stereo=load_stereo,
        imu=None,
        gravity_world=KITTI_ODOMETRY_GRAVITY.copy(),
        groundtruth=groundtruth,
        metadata={
            "source": "KITTI odometry (sparse-frame excerpt)",
            "frame_index": index,
            "has_right": np.array([f is not None for f in right_files]),
            "world": "first cam0 frame of the poses file (y down)",
        },
        load_left=lambda k: read_gray(left_files[k]),
    )


def _excerpt_calibration(calib_path: Path) -> tuple[PinholeCamera, float]:
    """(rectified cam0 PinholeCamera, baseline_m) of an excerpt's calib.yaml."""
    try:
        calib = yaml.safe_load(calib_path.read_text())
        fx, fy, cx, cy = (float(calib[k]) for k in ("fx", "fy", "cx", "cy"))
        baseline_m, width, height = float(calib["baseline_m"]), int(calib["width"]), int(calib["height"])
    except (yaml.YAMLError, KeyError, TypeError, ValueError):
        raise IslamError(f"{calib_path}: needs fx, fy, cx, cy, baseline_m, width, height") from None
    return PinholeCamera(fx, fy, cx, cy, width, height), baseline_m


def _excerpt_frames(folder: Path) -> tuple[dict[int, Path], dict[int, Path]]:
    """(left, right): frame index -> <prefix>-<N>.png / <prefix>-<N>-R.png; at least one left frame."""
    left: dict[int, Path] = {}
    right: dict[int, Path] = {}
    for p in folder.glob("*.png"):
        m = _FRAME_RE.match(p.name)
        if m:
            (right if m["right"] else left)[int(m["index"])] = p
    if not left:
        raise IslamError(f"{folder}: no left frames <prefix>-<N>.png")
    return left, right


def _one_file(folder: Path, pattern: str) -> Path | None:
    found = sorted(folder.glob(pattern))
    if len(found) > 1:
        raise IslamError(f"{folder}: several files match {pattern}: {[p.name for p in found]}")
    if not found and "times" in pattern:
        raise IslamError(f"{folder}: no {pattern} timestamps file")
    return found[0] if found else None


# ------------------------------------------------------------------ KITTI raw
def read_oxts(oxts_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """oxts/ -> (t_ns [M], packets float64 [M, 30]) in time order."""
    t_ns = read_datetime_file(oxts_dir / "timestamps.txt")
    files = sorted((oxts_dir / "data").glob("*.txt")) if (oxts_dir / "data").is_dir() else []
    if len(files) != len(t_ns):
        raise IslamError(f"{oxts_dir}: {len(files)} packets in data/ for {len(t_ns)} timestamps")
    packets = np.empty((len(files), 30))
    for i, f in enumerate(files):
        try:
            row = [float(x) for x in f.read_text().split()]
        except ValueError:
            raise IslamError(f"{f}: non-numeric OXTS packet") from None
        if len(row) < 23:
            raise IslamError(f"{f}: OXTS packet has {len(row)} values, expected 30")
        packets[i, : len(row[:30])] = row[:30]
        packets[i, len(row[:30]) :] = np.nan
    return t_ns, packets


def oxts_to_poses(packets: np.ndarray) -> np.ndarray:
    """OXTS packets [M, >=6] -> T_world_imu [M, 4, 4] (devkit Mercator, first position at the origin)."""
    lat, lon, alt = packets[:, 0], packets[:, 1], packets[:, 2]
    roll, pitch, yaw = packets[:, 3], packets[:, 4], packets[:, 5]
    scale = np.cos(np.deg2rad(lat[0]))
    x = scale * np.deg2rad(lon) * EARTH_RADIUS_M
    y = scale * EARTH_RADIUS_M * np.log(np.tan(np.deg2rad(90.0 + lat) / 2.0))
    t = np.stack([x, y, alt], axis=1)
    R = _rot_z(yaw) @ _rot_y(pitch) @ _rot_x(roll)
    return make_se3(R, t - t[0])


def _rot_x(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def _rot_y(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def _rot_z(a: np.ndarray) -> np.ndarray:
    c, s, o, z = np.cos(a), np.sin(a), np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _rigid_from_R_T(calib: dict[str, np.ndarray], path: Path) -> np.ndarray:
    return make_se3(_need(calib, "R", 9, path).reshape(3, 3), _need(calib, "T", 3, path))


def read_kitti_raw_calibration(calib_dir: Path) -> tuple[PinholeCamera, float, np.ndarray]:
    """(rectified camera, baseline_m, T_imu_cam0rect [4, 4]) from the three calib_*.txt files."""
    cam_path = calib_dir / "calib_cam_to_cam.txt"
    velo_path, imu_path = calib_dir / "calib_velo_to_cam.txt", calib_dir / "calib_imu_to_velo.txt"
    cam = read_key_values(cam_path)
    T_cam0_velo = _rigid_from_R_T(read_key_values(velo_path), velo_path)
    T_velo_imu = _rigid_from_R_T(read_key_values(imu_path), imu_path)
    R_rect = make_se3(_need(cam, "R_rect_00", 9, cam_path).reshape(3, 3), np.zeros(3))
    P0 = _need(cam, "P_rect_00", 12, cam_path).reshape(3, 4)
    P1 = _need(cam, "P_rect_01", 12, cam_path).reshape(3, 4)
    width, height = (int(round(v)) for v in _need(cam, "S_rect_00", 2, cam_path))
    camera = PinholeCamera(P0[0, 0], P0[1, 1], P0[0, 2], P0[1, 2], width, height)
    T_rect0_imu = R_rect @ T_cam0_velo @ T_velo_imu
    return camera, _baseline_from_projections(P0, P1, cam_path), invert_se3(T_rect0_imu)


def _raw_oxts_dir(drive: Path) -> Path:
    """The 100 Hz extract's oxts/ beside a _sync drive when present, else the drive's own."""
    if drive.name.endswith("_sync"):
        extract = drive.parent / (drive.name[: -len("_sync")] + "_extract") / "oxts"
        if (extract / "timestamps.txt").is_file():
            log.info("%s: using the unsynced 100 Hz OXTS of %s", drive, extract.parent.name)
            return extract
    return drive / "oxts"


def read_kitti_raw(path: str | Path, max_imu_gap_s: float = 0.05) -> Sequence:
    """A KITTI raw drive folder (date/date_drive_XXXX_sync) -> Sequence with IMU and OXTS ground truth."""
    drive = Path(path)
    if not drive.is_dir():
        raise IslamError(f"{drive}: folder not found")
    left = list_images(drive / "image_00" / "data")
    right = list_images(drive / "image_01" / "data")
    if len(left) != len(right):
        raise IslamError(f"{drive}: stereo count mismatch: image_00 has {len(left)} images, image_01 {len(right)}")
    t_ns = read_datetime_file(drive / "image_00" / "timestamps.txt")
    if len(t_ns) != len(left):
        raise IslamError(f"{drive / 'image_00' / 'timestamps.txt'}: {len(t_ns)} stamps for {len(left)} images")
    calib_dir = drive if (drive / "calib_cam_to_cam.txt").is_file() else drive.parent
    camera, baseline_m, T_imu_cam0 = read_kitti_raw_calibration(calib_dir)
    oxts_dir = _raw_oxts_dir(drive)
    imu, groundtruth = None, None
    if oxts_dir.is_dir():
        imu_t_ns, packets = read_oxts(oxts_dir)
        imu = ImuSamples(imu_t_ns, packets[:, 20:23].copy(), packets[:, 14:17].copy())
        check_imu(imu, max_imu_gap_s, str(oxts_dir))
        groundtruth = GroundTruth(
            imu_t_ns.copy(), oxts_to_poses(packets), v_world=packets[:, [7, 6, 10]].copy()
        )  # (ve, vn, vu): ENU world
    else:
        log.warning("%s: no oxts/ folder; the drive has neither IMU nor ground truth", drive)
    return Sequence(
        name=drive.name,
        format="kitti_raw",
        root=str(drive),
        t_ns=t_ns,
        camera=camera,
        baseline_m=baseline_m,
        T_body_cam0=T_imu_cam0,
        load_stereo=_pair_loader(left, right),
        load_left=lambda k: read_gray(left[k]),
        imu=imu,
        groundtruth=groundtruth,
        metadata={
            "source": "KITTI raw",
            "oxts": str(oxts_dir) if imu is not None else "",
            "imu_source": str(oxts_dir),
            "world": "ENU (Mercator) at the first OXTS position, z up",
        },
    )


# ------------------------------------------------------------------ gtsam's KITTI IMU
def read_gtsam_kitti_imu(path: str | Path | None = None, max_gap_s: float = 0.05) -> ImuSamples:
    """gtsam's real KITTI 00 IMU log (`KittiEquivBiasedImu.txt`) -> ImuSamples (body = IMU).

    Columns: Time [s], dt [s], accelX..Z [m/s^2], omegaX..Z [rad/s]. The first row has no
    predecessor (its dt column repeats its time) and lies 1.9 s before the second, a start-up
    sample that gtsam's own ImuFactor example never integrates; it is dropped, so the log
    validates with the usual gap check. Stamps are parsed exactly (Decimal) to int64 ns.
    """
    if path is None:
        import gtsam  # lazy: only the file shipped in the gtsam wheel needs it; the readers stay numpy-only

        path = gtsam.findExampleDataFile("KittiEquivBiasedImu.txt")
    path = Path(path)
    if not path.is_file():
        raise IslamError(f"{path}: file not found")
    t_list, rows = [], []
    for line_no, line in enumerate(path.read_text().splitlines(), 1):
        cells = line.split()
        if not cells or not cells[0][0].isdigit():
            continue  # header
        if len(cells) != 8:
            raise IslamError(f"{path}:{line_no}: expected 8 columns (Time dt accel xyz omega xyz)")
        try:
            t_list.append(seconds_text_to_ns(cells[0]))
            rows.append([float(c) for c in cells[1:]])
        except ValueError:
            raise IslamError(f"{path}:{line_no}: non-numeric value in '{line[:60]}'") from None
    if not rows:
        raise IslamError(f"{path}: no IMU rows")
    values = np.asarray(rows, dtype=np.float64)
    t_ns = np.asarray(t_list, dtype=np.int64)
    if len(t_ns) > 1 and abs(values[0, 0] - t_ns[0] * 1e-9) < 1e-6:
        t_ns, values = t_ns[1:], values[1:]
    imu = ImuSamples(t_ns, values[:, 4:7].copy(), values[:, 1:4].copy())
    check_imu(imu, max_gap_s, str(path))
    return imu


def read_gtsam_kitti_imu_metadata(path: str | Path | None = None) -> dict[str, float]:
    """`KittiEquivBiasedImu_metadata.txt` -> {BodyPtx, ..., AccelerometerSigma, GyroscopeSigma, ...}."""
    if path is None:
        import gtsam  # lazy: only the file shipped in the gtsam wheel needs it; the readers stay numpy-only

        path = gtsam.findExampleDataFile("KittiEquivBiasedImu_metadata.txt")
    lines = [line.split() for line in Path(path).read_text().splitlines() if line.strip()]
    if len(lines) < 2 or len(lines[0]) != len(lines[1]):
        raise IslamError(f"{path}: expected a header line and one value line of equal length")
    return {key: float(value) for key, value in zip(lines[0], lines[1])}
