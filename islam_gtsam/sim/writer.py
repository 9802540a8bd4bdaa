"""Writers of the EuRoC ASL layout (and the depth / flow folders), every file atomic.

Layout under OUT/mav0: cam0|cam1/{data/<t_ns>.png, data.csv, sensor.yaml}, imu0/{data.csv,
sensor.yaml}, state_groundtruth_estimate0/{data.csv, sensor.yaml}, and on request
depth0|depth1/data/<t_ns>.png (uint16, depth_m * 256, 0 = no surface: KITTI's depth PNG
convention) and flow0/data/<t_ns>.png (flow of cam0 from frame t to the next frame, KITTI's
flow PNG: u, v = (value - 2^15) / 64 px, third channel = valid).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from islam_gtsam.data.sequence import ImuSamples, PinholeCamera
from islam_gtsam.errors import IslamError
from islam_gtsam.geometry.lie import rotmat_to_quat_wxyz
from islam_gtsam.io_utils import atomic_open, write_text_atomic
from islam_gtsam.sim.imu_sim import ImuNoise

DEPTH_SCALE = 256.0
FLOW_SCALE = 64.0


def _matrix_yaml(T: np.ndarray) -> str:
    rows = [", ".join(f"{v:.12g}" for v in row) for row in T]
    return "  cols: 4\n  rows: 4\n  data: [" + ",\n         ".join(rows) + "]\n"


def camera_yaml(camera: PinholeCamera, T_body_cam: np.ndarray, rate_hz: float, comment: str) -> str:
    """A EuRoC cam sensor.yaml for a rectified (distortion-free) pinhole camera."""
    return (
        "%YAML:1.0\n"
        "sensor_type: camera\n"
        f"comment: {comment}\n"
        "T_BS:\n" + _matrix_yaml(T_body_cam) + f"rate_hz: {rate_hz:g}\n"
        f"resolution: [{camera.width_px}, {camera.height_px}]\n"
        "camera_model: pinhole\n"
        f"intrinsics: [{camera.fx:.9g}, {camera.fy:.9g}, {camera.cx:.9g}, {camera.cy:.9g}] #fu, fv, cu, cv\n"
        "distortion_model: radial-tangential\n"
        "distortion_coefficients: [0.0, 0.0, 0.0, 0.0]\n"
    )


def imu_yaml(noise: ImuNoise, rate_hz: float, comment: str) -> str:
    """A EuRoC imu0/sensor.yaml with the noise densities used (body = IMU, so T_BS = I)."""
    return (
        "%YAML:1.0\n"
        "sensor_type: imu\n"
        f"comment: {comment}\n"
        "T_BS:\n" + _matrix_yaml(np.eye(4)) + f"rate_hz: {rate_hz:g}\n"
        f"gyroscope_noise_density: {noise.gyro_noise_density:.6g}\n"
        f"gyroscope_random_walk: {noise.gyro_random_walk:.6g}\n"
        f"accelerometer_noise_density: {noise.accel_noise_density:.6g}\n"
        f"accelerometer_random_walk: {noise.accel_random_walk:.6g}\n"
    )


def groundtruth_yaml() -> str:
    return (
        "%YAML:1.0\nsensor_type: visual-inertial\ncomment: synthetic ground truth sampled from the trajectory spline\n"
        "T_BS:\n" + _matrix_yaml(np.eye(4))
    )


def write_imu_csv(path: Path, imu: ImuSamples) -> None:
    with atomic_open(path) as f:
        f.write(
            "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
            "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]\n"
        )
        for t, w, a in zip(imu.t_ns, imu.gyro_rad_s, imu.accel_m_s2):
            f.write(f"{t},{w[0]:.17g},{w[1]:.17g},{w[2]:.17g},{a[0]:.17g},{a[1]:.17g},{a[2]:.17g}\n")


def write_groundtruth_csv(
    path: Path,
    t_ns: np.ndarray,
    T_world_body: np.ndarray,
    v_world: np.ndarray,
    bias_gyro: np.ndarray,
    bias_acc: np.ndarray,
) -> None:
    """EuRoC state_groundtruth_estimate0/data.csv: t_ns, p, q_wxyz, v, b_w, b_a."""
    q = rotmat_to_quat_wxyz(T_world_body[:, :3, :3])
    p = T_world_body[:, :3, 3]
    with atomic_open(path) as f:
        f.write(
            "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
            "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], "
            "b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], "
            "b_a_RS_S_z [m s^-2]\n"
        )
        for k in range(len(t_ns)):
            vals = np.concatenate([p[k], q[k], v_world[k], bias_gyro[k], bias_acc[k]])
            f.write(f"{t_ns[k]}," + ",".join(f"{x:.17g}" for x in vals) + "\n")


def write_frame_csv(path: Path, t_ns: np.ndarray) -> None:
    with atomic_open(path) as f:
        f.write("#timestamp [ns],filename\n")
        for t in t_ns:
            f.write(f"{t},{t}.png\n")


def write_png(path: Path, image: np.ndarray) -> None:
    """Encode in memory, then write atomically (a present PNG is always a complete one)."""
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"PNG encoding failed for {path}")
    with atomic_open(path, "wb") as f:
        f.write(buf.tobytes())


def png_is_valid(path: Path) -> bool:
    """True when the file exists and decodes (used when resuming)."""
    if not path.is_file() or path.stat().st_size == 0:
        return False
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is not None


def encode_depth(depth_m: np.ndarray) -> np.ndarray:
    """float depth [H, W] (m, 0 = none) -> uint16 (m x 256, saturating at 255.99 m)."""
    return np.clip(np.round(depth_m * DEPTH_SCALE), 0, 65535).astype(np.uint16)


def read_depth_png(path: str | Path) -> np.ndarray:
    """depth_m [H, W] float32 from a depth PNG written by the simulator (0 = no surface)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise IslamError(f"{path}: not a 16-bit single-channel depth PNG")
    return img.astype(np.float32) / DEPTH_SCALE


def encode_flow(flow_px: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """flow [H, W, 2] (px), valid [H, W] -> KITTI flow PNG array (uint16, BGR order for OpenCV)."""
    enc = np.clip(np.round(flow_px * FLOW_SCALE + 2**15), 0, 65535).astype(np.uint16)
    out = np.zeros(flow_px.shape[:2] + (3,), np.uint16)
    out[..., 2], out[..., 1] = enc[..., 0], enc[..., 1]  # R = u, G = v
    out[..., 0] = valid.astype(np.uint16)  # B = valid
    out[~valid, 1:] = 2**15
    return out


def read_flow_png(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(flow_px [H, W, 2] float32, valid [H, W] bool) from a KITTI-format flow PNG."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 3:
        raise IslamError(f"{path}: not a 16-bit 3-channel KITTI flow PNG")
    flow = (np.stack([img[..., 2], img[..., 1]], -1).astype(np.float32) - 2**15) / FLOW_SCALE
    return flow, img[..., 0] > 0


def check_output_folder(out_dir: Path) -> None:
    """OUT must be absent or empty: a finished sequence is never overwritten."""
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise IslamError(f"{out_dir} exists and is not empty; choose a new output folder or delete it")


def write_sensor_files(
    mav0: Path,
    camera: PinholeCamera,
    T_body_cam0: np.ndarray,
    T_body_cam1: np.ndarray,
    rate_hz: float,
    noise: ImuNoise,
    imu_rate_hz: float,
    imu_real: bool,
) -> None:
    write_text_atomic(
        mav0 / "cam0" / "sensor.yaml", camera_yaml(camera, T_body_cam0, rate_hz, "synthetic rectified cam0")
    )
    write_text_atomic(
        mav0 / "cam1" / "sensor.yaml", camera_yaml(camera, T_body_cam1, rate_hz, "synthetic rectified cam1")
    )
    write_text_atomic(
        mav0 / "imu0" / "sensor.yaml",
        imu_yaml(noise, imu_rate_hz, "real IMU log" if imu_real else "synthetic IMU (noise as below)"),
    )
    write_text_atomic(mav0 / "state_groundtruth_estimate0" / "sensor.yaml", groundtruth_yaml())
