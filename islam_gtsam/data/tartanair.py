"""TartanAir reader: `image_left/`, `image_right/`, `pose_left.txt` (NED), optional `imu/`.

Frames: `image_left/*.png` and `image_right/*.png` sorted by name (equal counts). Every TartanAir
camera is a 90 deg horizontal-FoV pinhole, so the intrinsics follow from the image size W x H:
fx = fy = W / 2, cx = W / 2, cy = H / 2 (640x480: 320, 320, 320, 240; TartanAir v2's 640x640:
cx = cy = 320); baseline 0.25 m (the dataset's fixed rig). TartanAir has no
frame stamps; frames are at 10 Hz from t = 0 (the dataset's rate) unless a `times.txt` (seconds,
one per frame) lies in the folder.

Frames of reference. `pose_left.txt` holds "tx ty tz qx qy qz qw" (quat_xyzw) of the left camera
in TartanAir's NED convention: world x north, y east, z down; camera body x forward, y right,
z down. The project uses a z-up world and the optical camera frame, so
    world = NED rotated 180 deg about x (x north, y west, z up):  T_world_ned = diag(1, -1, -1)
    cam0  = optical (x right, y down, z forward):  R_nedcam_cam0 = [[0,0,1],[1,0,0],[0,1,0]]
    T_world_cam0 = T_world_ned @ T_ned_nedcam @ T_nedcam_cam0.
body = cam0 (T_body_cam0 = I): the IMU is taken to sit at the left camera.

IMU (`imu/`), two layouts are understood; anything else is ignored with a warning. TartanAir's IMU
is simulated, not measured; the frame and gravity conventions below are this reader's documented
ASSUMPTIONS about those files (no real TartanAir folder was available to check them):
1. `acc.npy` [M, 3] (specific force, gravity included) and `gyro.npy` [M, 3] in the NED camera body
   frame (x forward, y right, z down; TartanAir v2), with `imu_time.npy` (or `time.npy`, seconds) when present, else evenly
   spaced from t = 0 at frame_rate * round(M / N) Hz (v2 logs 10 samples per frame at 100 Hz).
2. `accel_left.npy`, `gyro_left.npy` [N, 3] and optional `vel_left.npy` (the iSLAM authors'
   layout): one sample per frame, in the optical camera frame, acceleration WITHOUT gravity
   (they set gravity = 0) and velocity in the optical-convention world. They are converted to the
   specific force f = a_body - R_world_body^T g with the ground-truth rotation, and the velocity
   to the z-up world. At 10 Hz this log needs data.max_imu_gap_s >= 0.1.
Vectors are rotated into cam0 (v_cam0 = R_nedcam_cam0^T v_nedcam).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from islam_gtsam.data.sequence import (
    GRAVITY_M_S2,
    GroundTruth,
    ImuSamples,
    PinholeCamera,
    Sequence,
    check_imu,
    list_images,
    read_gray,
)
from islam_gtsam.data.trajectory_io import read_kitti_times
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import make_se3, quat_xyzw_to_rotmat

log = logging.getLogger(__name__)

FRAME_RATE_HZ = 10.0
BASELINE_M = 0.25
T_WORLD_NED = np.diag([1.0, -1.0, -1.0, 1.0])
R_NEDCAM_CAM0 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
# The authors' "kitti" convention maps NED vectors by p_optical = R_OPT_NED p_ned (their tartan2kitti).
R_OPT_NED = R_NEDCAM_CAM0.T


def ned_poses_to_world_cam0(pose_ned: np.ndarray) -> np.ndarray:
    """pose_left.txt rows [N, 7] (t xyz, quat_xyzw; NED) -> T_world_cam0 [N, 4, 4] (z-up world, optical cam)."""
    quat_xyzw = pose_ned[:, 3:7] / np.linalg.norm(pose_ned[:, 3:7], axis=1, keepdims=True)
    T_ned_nedcam = make_se3(quat_xyzw_to_rotmat(quat_xyzw), pose_ned[:, 0:3])
    return T_WORLD_NED @ T_ned_nedcam @ make_se3(R_NEDCAM_CAM0, np.zeros(3))


def camera_for_size(width_px: int, height_px: int) -> PinholeCamera:
    """TartanAir's 90 deg horizontal-FoV pinhole for a W x H image (640x480 -> fx = fy = cx = 320, cy = 240)."""
    return PinholeCamera(width_px / 2.0, width_px / 2.0, width_px / 2.0, height_px / 2.0, width_px, height_px)


def _checked_loader(files: list[Path], shape: tuple[int, int]):
    def load(k: int) -> np.ndarray:
        image = read_gray(files[k])
        if image.shape != shape:
            raise IslamError(
                f"{files[k]}: image is {image.shape[1]}x{image.shape[0]}, "
                f"the sequence's first frame is {shape[1]}x{shape[0]}"
            )
        return image

    return load


def _read_pose_file(path: Path) -> np.ndarray:
    if not path.is_file():
        raise IslamError(f"{path}: file not found")
    try:
        rows = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError:
        raise IslamError(f"{path}: expected 7 numbers per line (tx ty tz qx qy qz qw)") from None
    if rows.shape[1] != 7:
        raise IslamError(f"{path}: expected 7 numbers per line (tx ty tz qx qy qz qw), got {rows.shape[1]}")
    if not np.all(np.abs(np.linalg.norm(rows[:, 3:7], axis=1) - 1.0) < 1e-2):
        raise IslamError(f"{path}: quaternions are not unit length")
    return rows


def _load_npy(path: Path, rows: int | None = None) -> np.ndarray:
    try:
        array = np.load(path, allow_pickle=False)  # data, never code
    except (ValueError, OSError) as exc:
        raise IslamError(f"{path}: not a readable .npy array ({exc})") from None
    array = np.asarray(array, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3 or (rows is not None and array.shape[0] != rows):
        want = f"[{rows}, 3]" if rows is not None else "[M, 3]"
        raise IslamError(f"{path}: expected an array {want}, got {list(array.shape)}")
    return array


def read_tartanair_imu(
    imu_dir: Path, t_frames_ns: np.ndarray, T_world_body: np.ndarray | None, max_gap_s: float
) -> tuple[ImuSamples | None, np.ndarray | None]:
    """(IMU log in the cam0/body frame, v_world [N, 3] or None) from imu/ (see the module docstring)."""
    n = len(t_frames_ns)
    if (imu_dir / "acc.npy").is_file() and (imu_dir / "gyro.npy").is_file():
        acc, gyro = _load_npy(imu_dir / "acc.npy"), _load_npy(imu_dir / "gyro.npy")
        if len(acc) != len(gyro):
            raise IslamError(f"{imu_dir}: acc.npy has {len(acc)} samples, gyro.npy {len(gyro)}")
        t_ns = _imu_times(imu_dir, len(acc), n, t_frames_ns)
        imu = ImuSamples(t_ns, gyro @ R_NEDCAM_CAM0, acc @ R_NEDCAM_CAM0)  # rows: v^T R = (R^T v)^T
        check_imu(imu, max_gap_s, str(imu_dir))
        return imu, None
    if (imu_dir / "accel_left.npy").is_file() and (imu_dir / "gyro_left.npy").is_file():
        if T_world_body is None:
            raise IslamError(f"{imu_dir}: accel_left.npy has gravity removed; pose_left.txt is needed to restore it")
        acc_nograv = _load_npy(imu_dir / "accel_left.npy", n)
        gyro = _load_npy(imu_dir / "gyro_left.npy", n)
        g_world = np.array([0.0, 0.0, -GRAVITY_M_S2])
        # f = R^T (a_world - g): the authors' accel already is R^T a_world in the body frame
        accel = acc_nograv - np.einsum("nji,j->ni", T_world_body[:, :3, :3], g_world)
        imu = ImuSamples(t_frames_ns.copy(), gyro, accel)
        check_imu(imu, max_gap_s, str(imu_dir / "accel_left.npy"))
        v_world = None
        if (imu_dir / "vel_left.npy").is_file():
            v_opt_world = _load_npy(imu_dir / "vel_left.npy", n)
            v_world = (v_opt_world @ R_OPT_NED) @ T_WORLD_NED[:3, :3].T  # optical world -> NED -> z-up
        return imu, v_world
    log.warning("%s: no acc.npy/gyro.npy or accel_left.npy/gyro_left.npy; the sequence has no IMU", imu_dir)
    return None, None


def _imu_times(imu_dir: Path, m: int, n: int, t_frames_ns: np.ndarray) -> np.ndarray:
    for name in ("imu_time.npy", "time.npy", "imu_times.npy"):
        if (imu_dir / name).is_file():
            seconds = np.asarray(np.load(imu_dir / name, allow_pickle=False), dtype=np.float64).ravel()
            if len(seconds) != m:
                raise IslamError(f"{imu_dir / name}: {len(seconds)} stamps for {m} IMU samples")
            return np.round(seconds * 1e9).astype(np.int64)
    per_frame = max(1, int(round(m / max(1, n))))
    rate_hz = FRAME_RATE_HZ * per_frame
    log.info(
        "%s: no IMU stamps; assuming %g Hz from the first frame (%d samples per frame)", imu_dir, rate_hz, per_frame
    )
    return t_frames_ns[0] + np.round(np.arange(m) * (1e9 / rate_hz)).astype(np.int64)


def read_tartanair(path: str | Path, max_imu_gap_s: float = 0.05) -> Sequence:
    """A TartanAir trajectory folder (e.g. abandonedfactory/Easy/P000) -> Sequence."""
    root = Path(path)
    if not root.is_dir():
        raise IslamError(f"{root}: folder not found")
    left, right = list_images(root / "image_left"), list_images(root / "image_right")
    if len(left) != len(right):
        raise IslamError(f"{root}: stereo count mismatch: image_left has {len(left)} images, image_right {len(right)}")
    n = len(left)
    if (root / "times.txt").is_file():
        t_ns = read_kitti_times(root / "times.txt")
        if len(t_ns) != n:
            raise IslamError(f"{root / 'times.txt'}: {len(t_ns)} stamps for {n} frames")
    else:
        t_ns = np.round(np.arange(n) * (1e9 / FRAME_RATE_HZ)).astype(np.int64)
    T_world_cam0 = None
    if (root / "pose_left.txt").is_file():
        pose_ned = _read_pose_file(root / "pose_left.txt")
        if len(pose_ned) != n:
            raise IslamError(f"{root / 'pose_left.txt'}: {len(pose_ned)} poses for {n} frames")
        T_world_cam0 = ned_poses_to_world_cam0(pose_ned)
    imu, v_world = None, None
    if (root / "imu").is_dir():
        imu, v_world = read_tartanair_imu(root / "imu", t_ns, T_world_cam0, max_imu_gap_s)
    groundtruth = None if T_world_cam0 is None else GroundTruth(t_ns.copy(), T_world_cam0, v_world)
    first = read_gray(left[0])  # one read for the size; frames stay lazy
    load_left, load_right = _checked_loader(left, first.shape), _checked_loader(right, first.shape)
    return Sequence(
        name=f"{root.parent.parent.name}_{root.parent.name}_{root.name}".strip("_"),
        format="tartanair",
        root=str(root),
        t_ns=t_ns,
        camera=camera_for_size(first.shape[1], first.shape[0]),
        baseline_m=BASELINE_M,
        T_body_cam0=np.eye(4),
        load_stereo=lambda k: (load_left(k), load_right(k)),
        load_left=load_left,
        imu=imu,
        groundtruth=groundtruth,
        metadata={
            "source": "TartanAir",
            "world": "NED rotated 180 deg about x (x north, y west, z up)",
            "imu_source": str(root / "imu")
            if (root / "imu" / "acc.npy").is_file()
            else str(root / "imu" / "accel_left.npy"),
        },
    )
