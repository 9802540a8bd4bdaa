"""EuRoC MAV reader (ASL layout, `mav0/`), which also serves the project's synthetic sequences.

Layout read (paths relative to `mav0/`):
- `cam0/`, `cam1/`: `data.csv` (`#timestamp [ns],filename`), `data/*.png`, `sensor.yaml`
  (`T_BS` = T_body_cam, `intrinsics` [fu, fv, cu, cv], `resolution` [w, h],
  `distortion_model` radial-tangential (k1, k2, p1, p2[, k3]) or none).
- `imu0/data.csv` (`t_ns, w_RS_S [rad/s], a_RS_S [m/s^2]`) and `imu0/sensor.yaml` (T_BS of the IMU).
- ground truth, optional: `state_groundtruth_estimate0/data.csv` or `gt0/data.csv`
  (`t_ns, p_RS_R, q_RS_wxyz, v_RS_R, b_w, b_a`) with `sensor.yaml` (T_BS of the tracked sensor).

Conventions: body = IMU (if `imu0/sensor.yaml` has a non-identity T_BS, everything is re-expressed
in the IMU frame); world = the ground-truth frame R (Vicon / Leica, z up), gravity [0, 0, -9.81].
Both cameras are undistorted and rectified once per sequence with OpenCV's stereoRectify
(CALIB_ZERO_DISPARITY, alpha=0: no black borders) and initUndistortRectifyMap; `T_body_cam0` is
the pose of the RECTIFIED left camera, T_BS(cam0) @ R1^T. A pair that is already rectified with no
distortion (the simulator's) gives back its own intrinsics and baseline and is not resampled.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from islam_gtsam.data.sequence import (
    GroundTruth,
    ImuSamples,
    PinholeCamera,
    Sequence,
    check_imu,
    check_increasing,
    check_intrinsics,
    check_rigid,
    read_gray,
)
from islam_gtsam.data.trajectory_io import read_euroc_csv
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import invert_se3, make_se3

log = logging.getLogger(__name__)

GROUNDTRUTH_FOLDERS = ("state_groundtruth_estimate0", "gt0")


# ------------------------------------------------------------------ CSV and YAML parsing
def read_csv_table(path: Path, n_columns: int) -> tuple[np.ndarray, np.ndarray]:
    """A numeric ASL CSV -> (t_ns int64 [N] from column 0, values float64 [N, n_columns - 1]).

    The first column is parsed as an exact integer (ns stamps exceed float64 precision);
    '#' lines are comments. A short or non-numeric row is an IslamError naming file and line.
    """
    path = Path(path)
    if not path.is_file():
        raise IslamError(f"{path}: file not found")
    t_list: list[int] = []
    rows: list[list[float]] = []
    with open(path, encoding="utf-8", errors="replace") as handle:
        for line_no, line in enumerate(handle, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            cells = [c.strip() for c in line.split(",")]
            if not t_list and not cells[0].lstrip("+-").isdigit():
                continue  # a header line written without its leading '#'
            if len(cells) < n_columns:
                raise IslamError(f"{path}:{line_no}: expected {n_columns} comma-separated columns, got {len(cells)}")
            try:
                t_list.append(int(cells[0]))
                rows.append([float(c) for c in cells[1:n_columns]])
            except ValueError:
                raise IslamError(f"{path}:{line_no}: non-numeric value in '{line[:60]}'") from None
    if not t_list:
        raise IslamError(f"{path}: no data rows")
    return np.asarray(t_list, dtype=np.int64), np.asarray(rows, dtype=np.float64).reshape(len(t_list), n_columns - 1)


def read_asl_yaml(path: Path) -> dict:
    """An ASL / OpenCV-style sensor.yaml (with its '%YAML:1.0' directive) as a dict, parsed safely."""
    path = Path(path)
    if not path.is_file():
        raise IslamError(f"{path}: file not found")
    text = "\n".join(line for line in path.read_text(errors="replace").splitlines() if not line.startswith("%"))
    text = text.replace("!!opencv-matrix", "")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise IslamError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise IslamError(f"{path}: expected a YAML mapping")
    return data


def _matrix_4x4(data: dict, key: str, path: Path) -> np.ndarray:
    """The 4x4 matrix stored under key as {rows, cols, data} (or a flat list of 16)."""
    value = data.get(key)
    if isinstance(value, dict):
        value = value.get("data")
    try:
        T = np.asarray(value, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise IslamError(f"{path}: '{key}' must be a 4x4 matrix (16 numbers)") from None
    check_rigid(T, key, str(path))
    return T


# ------------------------------------------------------------------ sensors
@dataclass(frozen=True)
class CameraCalibration:
    """One raw camera of an ASL sensor.yaml: K [3, 3], distortion [4 or 5] (OpenCV order), size, T_body_cam [4, 4]."""

    K: np.ndarray
    distortion: np.ndarray
    width_px: int
    height_px: int
    T_body_cam: np.ndarray


def read_camera_yaml(path: Path) -> CameraCalibration:
    """Parse cam*/sensor.yaml (pinhole, radial-tangential or no distortion)."""
    path = Path(path)
    data = read_asl_yaml(path)
    model = str(data.get("camera_model", "pinhole")).lower()
    if model != "pinhole":
        raise IslamError(f"{path}: camera_model '{model}' is not supported (only pinhole)")
    try:
        fu, fv, cu, cv = (float(x) for x in data["intrinsics"])
        width_px, height_px = (int(x) for x in data["resolution"])
    except (KeyError, TypeError, ValueError):
        raise IslamError(f"{path}: needs 'intrinsics: [fu, fv, cu, cv]' and 'resolution: [w, h]'") from None
    dist_model = str(data.get("distortion_model", "radial-tangential")).lower()
    coeffs = np.asarray(data.get("distortion_coefficients", [0, 0, 0, 0]), dtype=np.float64).ravel()
    if dist_model in ("none", ""):
        coeffs = np.zeros(4)
    elif dist_model not in ("radial-tangential", "radtan", "plumb_bob"):
        raise IslamError(f"{path}: distortion_model '{dist_model}' is not supported (use radial-tangential or none)")
    if coeffs.size not in (4, 5):
        raise IslamError(f"{path}: radial-tangential needs 4 or 5 distortion coefficients, got {coeffs.size}")
    check_intrinsics(fu, fv, cu, cv, width_px, height_px, f"{path} ('intrinsics')")
    if not np.isfinite(coeffs).all():
        raise IslamError(f"{path}: distortion_coefficients are not finite")
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    return CameraCalibration(K, coeffs, width_px, height_px, _matrix_4x4(data, "T_BS", path))


@dataclass(frozen=True)
class StereoRectification:
    """Result of rectifying a calibrated pair.

    camera: intrinsics of the rectified pair; baseline_m: distance between the rectified centres;
    T_cam0_rect0 [4, 4]: the rectified left camera in the raw left camera (rotation R1^T);
    maps: (map0, map1) for cv2.remap, or None when the pair needs no resampling.
    """

    camera: PinholeCamera
    baseline_m: float
    T_cam0_rect0: np.ndarray
    maps: tuple | None


def rectify_stereo(cam0: CameraCalibration, cam1: CameraCalibration) -> StereoRectification:
    """Undistort + rectify with cv2.stereoRectify (zero disparity, alpha=0); maps computed once."""
    if (cam0.width_px, cam0.height_px) != (cam1.width_px, cam1.height_px):
        raise IslamError(
            f"cam0 is {cam0.width_px}x{cam0.height_px} but cam1 is {cam1.width_px}x{cam1.height_px}; "
            "both cameras must share one resolution"
        )
    # OpenCV wants the motion taking points of cam0 into cam1: p_cam1 = R p_cam0 + T.
    T_cam1_cam0 = invert_se3(cam1.T_body_cam) @ cam0.T_body_cam
    size = (cam0.width_px, cam0.height_px)
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(
        cam0.K,
        cam0.distortion,
        cam1.K,
        cam1.distortion,
        size,
        T_cam1_cam0[:3, :3].copy(),
        T_cam1_cam0[:3, 3].reshape(3, 1).copy(),
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=0,
    )
    if P2[0, 3] >= 0:
        raise IslamError("cam1 is not to the right of cam0 after rectification (T_BS of the cameras swapped?)")
    baseline_m = float(-P2[0, 3] / P2[0, 0])
    camera = PinholeCamera(float(P1[0, 0]), float(P1[1, 1]), float(P1[0, 2]), float(P1[1, 2]), *size)
    identity = (
        np.allclose(R1, np.eye(3), atol=1e-9)
        and np.allclose(R2, np.eye(3), atol=1e-9)
        and not cam0.distortion.any()
        and not cam1.distortion.any()
        and np.allclose(P1[:3, :3], cam0.K, atol=1e-6)
        and np.allclose(P2[:3, :3], cam1.K, atol=1e-6)
    )
    maps = None
    if not identity:
        maps = (
            cv2.initUndistortRectifyMap(cam0.K, cam0.distortion, R1, P1[:3, :3], size, cv2.CV_16SC2),
            cv2.initUndistortRectifyMap(cam1.K, cam1.distortion, R2, P2[:3, :3], size, cv2.CV_16SC2),
        )
    return StereoRectification(camera, baseline_m, make_se3(R1.T, np.zeros(3)), maps)


def read_imu_csv(path: Path, max_gap_s: float) -> ImuSamples:
    """imu0/data.csv (t_ns, gyro xyz rad/s, accel xyz m/s^2) -> validated ImuSamples."""
    t_ns, values = read_csv_table(path, 7)
    imu = ImuSamples(t_ns, values[:, 0:3].copy(), values[:, 3:6].copy())
    check_imu(imu, max_gap_s, str(path))
    return imu


def read_groundtruth_csv(path: Path, T_body_sensor: np.ndarray | None = None) -> GroundTruth:
    """EuRoC ground truth (t_ns, p, q_wxyz[, v[, b_gyro, b_acc]]) -> GroundTruth of the body.

    Parsed by `trajectory_io.read_euroc_csv`; T_body_sensor [4, 4] is the T_BS of the tracked
    sensor (identity for EuRoC), and the poses are re-expressed for the body,
    T_world_body = T_world_sensor @ T_body_sensor^-1.
    """
    path = Path(path)
    if not path.is_file():
        raise IslamError(f"{path}: file not found")
    gt = read_euroc_csv(path)
    if T_body_sensor is None or np.allclose(T_body_sensor, np.eye(4)):
        return gt
    v_world = gt.v_world
    if v_world is not None and np.linalg.norm(T_body_sensor[:3, 3]) > 0:
        # A lever-armed sensor moves at v_body + omega x lever arm, and the file gives no omega;
        # keep only what is exact. (A pure rotation leaves the world velocity unchanged.)
        log.warning("%s: tracked sensor is offset from the body; its velocities are dropped", path)
        v_world = None
    return GroundTruth(gt.t_ns, gt.T_world_body @ invert_se3(T_body_sensor), v_world, gt.bias_gyro, gt.bias_acc)


# ------------------------------------------------------------------ images
def read_camera_csv(cam_dir: Path) -> tuple[np.ndarray, list[Path]]:
    """cam*/data.csv -> (t_ns [N], image paths [N]); rows whose image is absent are skipped with a warning."""
    csv_path = cam_dir / "data.csv"
    if not csv_path.is_file():
        raise IslamError(f"{csv_path}: file not found")
    t_list: list[int] = []
    files: list[Path] = []
    missing: list[str] = []
    with open(csv_path, encoding="utf-8", errors="replace") as handle:
        for line_no, line in enumerate(handle, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            stamp, _, name = line.partition(",")
            if not t_list and not missing and not stamp.strip().isdigit():
                continue  # a header line written without its leading '#'
            try:
                t_ns = int(stamp.strip())
            except ValueError:
                raise IslamError(f"{csv_path}:{line_no}: timestamp '{stamp[:30]}' is not an integer (ns)") from None
            image = cam_dir / "data" / (name.strip() or f"{t_ns}.png")
            if not image.is_file():
                missing.append(image.name)
                continue
            t_list.append(t_ns)
            files.append(image)
    if missing:
        log.warning("%s: %d rows without an image skipped (first: %s)", csv_path, len(missing), missing[0])
    if not files:
        raise IslamError(f"{csv_path}: none of its rows has an image in {cam_dir / 'data'}")
    times = np.asarray(t_list, dtype=np.int64)
    check_increasing(times, str(csv_path))
    return times, files


def match_stereo(t0_ns: np.ndarray, t1_ns: np.ndarray, tolerance_ns: int, source: str) -> tuple[np.ndarray, np.ndarray]:
    """Pair left and right stamps (nearest within tolerance) -> (index0 [P], index1 [P]).

    Extra images of the longer side are dropped with a warning; an image of the shorter side
    without a partner means the two streams cannot be matched, an IslamError.
    """
    j = np.clip(np.searchsorted(t1_ns, t0_ns), 1, len(t1_ns) - 1) if len(t1_ns) > 1 else np.zeros(len(t0_ns), int)
    if len(t1_ns) > 1:
        j = np.where(np.abs(t1_ns[j - 1] - t0_ns) <= np.abs(t1_ns[j] - t0_ns), j - 1, j)
    ok = np.abs(t1_ns[j] - t0_ns) <= tolerance_ns
    i0, i1 = np.flatnonzero(ok), j[ok]
    if len(np.unique(i1)) != len(i1):
        raise IslamError(f"{source}: several left images match one right image; the stereo timestamps are ambiguous")
    short = min(len(t0_ns), len(t1_ns))
    if len(i0) < short:
        raise IslamError(
            f"{source}: stereo count mismatch that cannot be matched: cam0 has {len(t0_ns)} images, "
            f"cam1 {len(t1_ns)}, only {len(i0)} pairs agree within {tolerance_ns * 1e-6:g} ms"
        )
    if len(i0) < max(len(t0_ns), len(t1_ns)):
        log.warning(
            "%s: %d cam0 and %d cam1 images have no partner and are skipped",
            source,
            len(t0_ns) - len(i0),
            len(t1_ns) - len(i1),
        )
    return i0, i1


def _stereo_loader(files0: list, files1: list, rect: StereoRectification, read=None):
    """Loaders (k -> (left, right), k -> left) of rectified uint8 images [H, W], reading on each call;
    read(item) gives the raw grey image of one entry of files0 / files1 (default: a PNG path)."""
    size = (rect.camera.height_px, rect.camera.width_px)

    def load_one(path, maps) -> np.ndarray:
        image = read(path) if read is not None else read_gray(path)  # read_gray looked up now (tests patch it)
        if image.shape != size:
            raise IslamError(
                f"{path}: image is {image.shape[1]}x{image.shape[0]}, sensor.yaml says {size[1]}x{size[0]}"
            )
        return image if maps is None else cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR)

    def load_left(k: int) -> np.ndarray:
        return load_one(files0[k], None if rect.maps is None else rect.maps[0])

    def load(k: int) -> tuple[np.ndarray, np.ndarray]:
        return load_left(k), load_one(files1[k], None if rect.maps is None else rect.maps[1])

    return load, load_left


# ------------------------------------------------------------------ the reader
def euroc_mav_dir(path: Path) -> Path:
    """The `mav0/` folder of a sequence given as .../SEQ, .../SEQ/mav0 (IslamError if neither)."""
    path = Path(path)
    if not path.is_dir():
        raise IslamError(f"{path}: folder not found")
    for candidate in (path / "mav0", path):
        if (candidate / "cam0").is_dir():
            return candidate
    raise IslamError(f"{path}: not an EuRoC ASL folder (no mav0/cam0/)")


def _read_body_imu(mav: Path, max_imu_gap_s: float) -> tuple[ImuSamples | None, np.ndarray]:
    """(IMU log or None, T_B_imu [4, 4] from imu0/sensor.yaml, identity when absent)."""
    imu_dir = mav / "imu0"
    T_B_imu = np.eye(4)
    if (imu_dir / "sensor.yaml").is_file():
        T_B_imu = _matrix_4x4(read_asl_yaml(imu_dir / "sensor.yaml"), "T_BS", imu_dir / "sensor.yaml")
    if not (imu_dir / "data.csv").is_file():
        log.warning("%s: no imu0/data.csv; the sequence has no IMU", mav)
        return None, T_B_imu
    return read_imu_csv(imu_dir / "data.csv", max_imu_gap_s), T_B_imu


def read_groundtruth_folder(mav: Path, T_B_imu: np.ndarray) -> GroundTruth | None:
    """Ground truth of the IMU body from state_groundtruth_estimate0/ or gt0/ (None if neither has data.csv)."""
    for name in GROUNDTRUTH_FOLDERS:
        gt_dir = mav / name
        if (gt_dir / "data.csv").is_file():
            T_B_sensor = np.eye(4)
            if (gt_dir / "sensor.yaml").is_file():
                T_B_sensor = _matrix_4x4(read_asl_yaml(gt_dir / "sensor.yaml"), "T_BS", gt_dir / "sensor.yaml")
            # T_imu_sensor = T_B_imu^-1 T_B_sensor: the GT sensor seen from the IMU (= body)
            return read_groundtruth_csv(gt_dir / "data.csv", invert_se3(T_B_imu) @ T_B_sensor)
    return None


def read_euroc(path: str | Path, max_imu_gap_s: float = 0.05) -> Sequence:
    """Read an EuRoC ASL sequence (or a synthetic one in the same layout) -> rectified Sequence."""
    mav = euroc_mav_dir(Path(path))
    cam0 = read_camera_yaml(mav / "cam0" / "sensor.yaml")
    cam1 = read_camera_yaml(mav / "cam1" / "sensor.yaml")
    t0_ns, files0 = read_camera_csv(mav / "cam0")
    t1_ns, files1 = read_camera_csv(mav / "cam1")
    period_ns = int(np.median(np.diff(t0_ns))) if len(t0_ns) > 1 else 10**8
    i0, i1 = match_stereo(t0_ns, t1_ns, min(2_000_000, period_ns // 4), str(mav))
    rect = rectify_stereo(cam0, cam1)
    imu, T_B_imu = _read_body_imu(mav, max_imu_gap_s)
    T_imu_B = invert_se3(T_B_imu)
    t_ns = t0_ns[i0]
    if imu is not None and (imu.t_ns[0] > t_ns[0] or imu.t_ns[-1] < t_ns[-1]):
        log.warning(
            "%s: the IMU log (%.3f..%.3f s) does not cover all frames (%.3f..%.3f s)",
            mav,
            imu.t_ns[0] * 1e-9,
            imu.t_ns[-1] * 1e-9,
            t_ns[0] * 1e-9,
            t_ns[-1] * 1e-9,
        )
    name = mav.parent.name if mav.name == "mav0" else mav.name
    load_stereo, load_left = _stereo_loader([files0[i] for i in i0], [files1[i] for i in i1], rect)
    return Sequence(
        name=name,
        format="euroc",
        root=str(mav),
        t_ns=t_ns,
        camera=rect.camera,
        baseline_m=rect.baseline_m,
        T_body_cam0=T_imu_B @ cam0.T_body_cam @ rect.T_cam0_rect0,
        load_stereo=load_stereo,
        load_left=load_left,
        imu=imu,
        groundtruth=read_groundtruth_folder(mav, T_B_imu),
        metadata={
            "source": "EuRoC ASL",
            "resampled": rect.maps is not None,
            "imu_source": str(mav / "imu0" / "data.csv"),
            "raw_K0": cam0.K,
            "raw_distortion0": cam0.distortion,
            "raw_K1": cam1.K,
            "raw_distortion1": cam1.distortion,
        },
    )
