"""Writers of tiny sequence folders (EuRoC ASL, KITTI odometry / raw, TartanAir) for reader tests.

Each writes known numbers so the tests can check the readers against them.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

T_BS_CAM0 = np.array(
    [
        [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
        [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
        [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A smooth random uint8 texture [H, W] (blurred noise, so features are trackable)."""
    noise = rng.uniform(0, 255, (height, width)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(noise, (0, 0), 2.0) * 3 - 255, 0, 255).astype(np.uint8)


def _yaml_matrix(T: np.ndarray) -> str:
    return "  cols: 4\n  rows: 4\n  data: [" + ", ".join(f"{v:.17g}" for v in T.reshape(-1)) + "]\n"


def write_camera_yaml(
    path: Path, K: np.ndarray, size: tuple[int, int], T_BS: np.ndarray, distortion=(0.0, 0.0, 0.0, 0.0)
) -> None:
    path.write_text(
        "%YAML:1.0\nsensor_type: camera\nT_BS:\n"
        + _yaml_matrix(T_BS)
        + f"rate_hz: 20\nresolution: [{size[0]}, {size[1]}]\ncamera_model: pinhole\n"
        + f"intrinsics: [{float(K[0, 0])!r}, {float(K[1, 1])!r}, {float(K[0, 2])!r}, {float(K[1, 2])!r}]\n"
        + "distortion_model: radial-tangential\n"
        + "distortion_coefficients: ["
        + ", ".join(repr(float(d)) for d in distortion)
        + "]\n"
    )


def write_euroc(
    root: Path,
    rng: np.random.Generator,
    n_frames: int = 4,
    baseline_m: float = 0.12,
    K: np.ndarray | None = None,
    size: tuple[int, int] = (160, 120),
    T_B_imu: np.ndarray | None = None,
    imu_rate_hz: float = 200.0,
    t0_ns: int = 1_000_000_000_000,
) -> dict:
    """A simulator-style EuRoC folder: already-rectified pinhole pair (zero distortion), IMU, gt0.

    Returns what was written: K, baseline_m, T_B_cam0, t_ns [N], images (left, right) lists.
    """
    K = np.array([[100.0, 0.0, 79.5], [0.0, 100.0, 59.5], [0.0, 0.0, 1.0]]) if K is None else K
    mav = root / "mav0"
    T_B_cam1 = T_BS_CAM0.copy()
    T_B_cam1[:3, 3] += T_BS_CAM0[:3, 0] * baseline_m  # cam1 at +x of cam0, same orientation
    t_ns = t0_ns + np.arange(n_frames, dtype=np.int64) * 50_000_000
    images: dict[str, list[np.ndarray]] = {"cam0": [], "cam1": []}
    for cam, T_BS in (("cam0", T_BS_CAM0), ("cam1", T_B_cam1)):
        (mav / cam / "data").mkdir(parents=True)
        write_camera_yaml(mav / cam / "sensor.yaml", K, size, T_BS)
        lines = ["#timestamp [ns],filename"]
        for t in t_ns:
            image = texture(rng, size[1], size[0])
            cv2.imwrite(str(mav / cam / "data" / f"{t}.png"), image)
            images[cam].append(image)
            lines.append(f"{t},{t}.png")
        (mav / cam / "data.csv").write_text("\n".join(lines) + "\n")
    (mav / "imu0").mkdir()
    T_B_imu = np.eye(4) if T_B_imu is None else T_B_imu
    (mav / "imu0" / "sensor.yaml").write_text("%YAML:1.0\nsensor_type: imu\nT_BS:\n" + _yaml_matrix(T_B_imu))
    step_ns = int(round(1e9 / imu_rate_hz))
    imu_t = np.arange(t_ns[0] - 100_000_000, t_ns[-1] + 100_000_000, step_ns, dtype=np.int64)
    gyro = rng.normal(0, 0.1, (len(imu_t), 3))
    accel = rng.normal(0, 0.1, (len(imu_t), 3)) + [0.0, 0.0, 9.81]
    write_csv(mav / "imu0" / "data.csv", "#timestamp [ns],w_x,w_y,w_z,a_x,a_y,a_z", imu_t, np.hstack([gyro, accel]))
    (mav / "gt0").mkdir()
    gt_t = t_ns
    p = np.cumsum(rng.normal(0, 0.01, (len(gt_t), 3)), axis=0)
    quat_wxyz = np.tile([1.0, 0.0, 0.0, 0.0], (len(gt_t), 1))
    v = rng.normal(0, 0.1, (len(gt_t), 3))
    bias = np.tile([0.001, 0.002, 0.003, 0.01, 0.02, 0.03], (len(gt_t), 1))
    write_csv(mav / "gt0" / "data.csv", "#timestamp,p,q,v,bw,ba", gt_t, np.hstack([p, quat_wxyz, v, bias]))
    return dict(
        K=K,
        baseline_m=baseline_m,
        T_B_cam0=T_BS_CAM0,
        T_B_cam1=T_B_cam1,
        t_ns=t_ns,
        images=images,
        imu_t_ns=imu_t,
        gyro=gyro,
        accel=accel,
        gt_p=p,
        gt_v=v,
        T_B_imu=T_B_imu,
    )


def write_csv(path: Path, header: str, t_ns: np.ndarray, values: np.ndarray) -> None:
    lines = [header] + [f"{int(t)}," + ",".join(f"{x:.17g}" for x in row) for t, row in zip(t_ns, values)]
    path.write_text("\n".join(lines) + "\n")
