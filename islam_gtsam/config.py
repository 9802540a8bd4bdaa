"""Typed, frozen run configuration.

Resolution order: dataclass defaults < YAML preset in `configs/` (or a YAML file) < CLI flags.
Every field carries its help text in `metadata["help"]` (shown by `islam-gtsam config --fields`).
An unknown or mistyped key is an `IslamError` naming the key and the file it came from.
The resolved config is written into every run's output folder (`config.yaml`).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from islam_gtsam.errors import IslamError
from islam_gtsam.paths import repo_root


def _f(default: Any, help: str) -> Any:
    """A dataclass field with a default and its help text."""
    if isinstance(default, (list, dict)):
        raise TypeError("mutable defaults are not allowed; use tuples")
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class DataConfig:
    """Which sequence to read and how."""

    format: Literal["auto", "euroc", "kitti", "kitti_raw", "tartanair", "rosbag"] = _f(
        "auto", "Sequence format; 'auto' detects it from the folder layout (a .bag file or a ROS2 bag folder: rosbag)."
    )
    rosbag_topics: str = _f(
        "",
        "ROS bag topics overriding the EuRoC ASL bag layout, e.g. 'cam0=/left/image_raw,cam1=/right/image_raw,"
        "imu=/imu,groundtruth=/vicon/pose' (names: cam0, cam1, imu, groundtruth).",
    )
    calibration: str = _f(
        "",
        "ROS bag: folder with the ASL sensor yamls (cam0/sensor.yaml, cam1/sensor.yaml, imu0/sensor.yaml); "
        "'' = the bag's folder or its mav0/.",
    )
    image_width_px: int = _f(
        640,
        "Width the rectified frames are resized to for the front-end. Frames are never upsampled: when this "
        "size would enlarge them in either direction they are shrunk uniformly (aspect kept) to fit inside it "
        "instead, e.g. KITTI's 1241x376 to 640x192 (working_size_for in islam_gtsam/frontend/vo.py).",
    )
    image_height_px: int = _f(448, "Height the rectified frames are resized to for the front-end (see image_width_px).")
    allow_upsample: bool = _f(
        False,
        "Resize frames smaller than the working size up to it anyway (the behaviour before issue 10). Measured "
        "on the 320x224 demo render (euroc preset): VO ATE 0.067 m upsampled to 640x448, 0.373 m at 320x224; "
        "the shipped pose net was trained mostly on the 160x112 grid of 640x448.",
    )
    start_frame: int = _f(0, "First stereo frame used.")
    max_frames: int = _f(0, "Number of frames used after start_frame (0 = all).")
    stride: int = _f(1, "Use every stride-th frame.")
    start_s: float = _f(
        0.0, "Skip the frames of the first start_s seconds (after data.start_frame); a time range in seconds."
    )
    duration_s: float = _f(0.0, "Use only the frames of this many seconds from the first selected frame (0 = all).")
    groundtruth: str = _f(
        "", "Optional ground truth of the body (TUM, or EuRoC csv with velocities) overriding the sequence's own."
    )
    max_imu_gap_s: float = _f(0.05, "Largest allowed gap between IMU samples before the reader rejects the log.")


@dataclass(frozen=True)
class VOConfig:
    """Stereo VO (`frontend.vo`): optical flow, pose network and the VO's plausibility flags."""

    flow: Literal["dis", "learned"] = _f("dis", "Optical-flow estimator.")
    dis_preset: Literal["ultrafast", "fast", "medium"] = _f(
        "medium", "OpenCV DIS preset of the 'dis' flow (speed vs accuracy)."
    )
    flow_temporal_init: bool = _f(
        True,
        "DIS flow of a frame pair starts from the previous pair's flow as a candidate (the large displacements "
        "of fast driving, docs/frontend.md); false: every pair from zero.",
    )
    flow_compute_scale: Literal[0, 1, 2, 4] = _f(
        0,
        "Flow runs on the working-size images shrunk by this factor and is pooled to the 1/4 grid the pose net "
        "sees (2: DIS 'medium' then finishes at that grid; 1: flow at the full working size, 4x the cost; "
        "0 = auto: 2 from a working width of 480 px, else 1).",
    )
    pose_checkpoint: str = _f("", "Pose-network checkpoint ('' = the shipped one).")
    pose_refine_iterations: int = _f(
        -1,
        "Epipolar Gauss-Newton steps after the pose network's regression (-1 = the checkpoint's setting; "
        "0 = the network alone, the paper's purely learned VO).",
    )
    max_speed_m_s: float = _f(50.0, "VO translations faster than this are flagged as unusable.")
    max_rotation_rad: float = _f(1.0, "VO rotations larger than this per frame pair are flagged as unusable.")
    threads: int = _f(
        2,
        "Threads of the VO: 2 runs flow beside disparity + edges (OpenCV releases the GIL) and the pose net beside "
        "the next batch (run --online: the next pair's flow + disparity beside this pair's pose net, scale, IMU "
        "and iSAM2 update); 1 = sequential (same numbers); more than 2 adds nothing.",
    )


@dataclass(frozen=True)
class StereoConfig:
    """Stereo disparity (`frontend.stereo`), the depth behind the VO's metric scale."""

    disparity: Literal["sgbm", "learned"] = _f("sgbm", "Stereo disparity estimator.")
    compute_scale: Literal[1, 2, 4] = _f(
        2, "Stereo is matched on the working-size images shrunk by this factor; disparity is rescaled to 1/4 pixels."
    )
    sgbm_mode: Literal["sgbm", "hh", "3way"] = _f(
        "3way",
        "OpenCV SGBM path aggregation: '3way' (fastest, the default), 'sgbm' (5 paths), 'hh' (8 paths, slowest).",
    )
    sgbm_max_disparity_px: int = _f(128, "SGBM search range in working-resolution pixels (nearest depth fx*b/range).")


@dataclass(frozen=True)
class ScaleConfig:
    """Stereo scale corrector (`frontend.scale`): the edge mask and the robust scale fit (docs/scale.md)."""

    min_disparity_px: float = _f(1.0, "Pixels with a smaller disparity (far or sky) are left out of the scale fit.")
    canny_low: int = _f(50, "Lower Canny threshold of the edge mask used by the scale corrector.")
    canny_high: int = _f(150, "Upper Canny threshold of the edge mask used by the scale corrector.")
    edge_compute_scale: Literal[0, 1, 2, 4] = _f(
        0,
        "Canny edges of the scale mask are found on the working-size left image shrunk by this factor, then "
        "max-pooled to 1/4 (0 = auto: 2 from a working width of 480 px, else 1: small images keep their edges).",
    )
    refine_iterations: int = _f(
        8, "IRLS steps of the scale fit towards the robust reprojection error (0 = the paper's closed form)."
    )
    robust: Literal["none", "huber", "cauchy"] = _f(
        "cauchy", "Robust kernel of the scale IRLS on the per-pixel reprojection error."
    )
    robust_px: float = _f(1.0, "Width of the scale fit's robust kernel, in working-resolution pixels.")
    min_pixels: int = _f(50, "Fewest kept pixels for a valid scale; fewer flag the pair (IMU-only edge).")


@dataclass(frozen=True)
class ImuConfig:
    """IMU front-end (`frontend.imu`): the denoiser's windows and the preintegration."""

    denoiser_checkpoint: str = _f("", "IMU-denoiser checkpoint ('' = the shipped one).")
    window: int = _f(200, "IMU samples seen by the denoiser per window.")
    context: int = _f(20, "Samples before each denoiser window that warm up its GRU (discarded).")
    rest_max_vo_speed_m_s: float = _f(
        0.1,
        "The denoiser's bias filter takes no rest evidence from camera intervals where the VO moves faster than "
        "this (to an IMU, a car driving straight at a constant speed is at rest).",
    )
    preintegration_scheme: Literal["euler", "midpoint"] = _f(
        "euler", "IMU integration per sample: 'euler' (gtsam's scheme) or 'midpoint' (VINS-Mono's)."
    )
    gyro_noise_density: float = _f(1.6968e-4, "Gyro white-noise density (rad/s/sqrt(Hz)); EuRoC's datasheet value.")
    accel_noise_density: float = _f(2.0e-3, "Accelerometer white-noise density (m/s^2/sqrt(Hz)); EuRoC's value.")


@dataclass(frozen=True)
class FrontendConfig:
    """Learned VO, stereo scale corrector and IMU denoiser."""

    device: str = _f(
        "cpu",
        "Torch device of the networks: cpu | cuda | cuda:N | auto (CUDA when torch sees it); "
        "everything else stays on the CPU.",
    )
    vo: VOConfig = field(default_factory=VOConfig, metadata={"help": "Stereo VO: flow, pose network, flags."})
    stereo: StereoConfig = field(default_factory=StereoConfig, metadata={"help": "Stereo disparity."})
    scale: ScaleConfig = field(default_factory=ScaleConfig, metadata={"help": "Stereo scale corrector."})
    imu: ImuConfig = field(default_factory=ImuConfig, metadata={"help": "IMU denoiser and preintegration."})


# Where the keys of the flat FrontendConfig (before the nested sections) live now: an old key in a
# YAML file or a --set is an IslamError naming its new key (merge; tests/test_config_moved_keys.py).
MOVED_KEYS: dict[str, str] = {
    "frontend.flow": "frontend.vo.flow",
    "frontend.flow_dis_preset": "frontend.vo.dis_preset",
    "frontend.flow_compute_scale": "frontend.vo.flow_compute_scale",
    "frontend.pose_checkpoint": "frontend.vo.pose_checkpoint",
    "frontend.pose_refine_iterations": "frontend.vo.pose_refine_iterations",
    "frontend.vo_max_speed_m_s": "frontend.vo.max_speed_m_s",
    "frontend.vo_max_rotation_rad": "frontend.vo.max_rotation_rad",
    "frontend.frontend_threads": "frontend.vo.threads",
    "frontend.disparity": "frontend.stereo.disparity",
    "frontend.disparity_compute_scale": "frontend.stereo.compute_scale",
    "frontend.sgbm_mode": "frontend.stereo.sgbm_mode",
    "frontend.sgbm_max_disparity_px": "frontend.stereo.sgbm_max_disparity_px",
    "frontend.scale_min_disparity_px": "frontend.scale.min_disparity_px",
    "frontend.scale_canny_low": "frontend.scale.canny_low",
    "frontend.scale_canny_high": "frontend.scale.canny_high",
    "frontend.edge_compute_scale": "frontend.scale.edge_compute_scale",
    "frontend.scale_refine_iterations": "frontend.scale.refine_iterations",
    "frontend.scale_robust": "frontend.scale.robust",
    "frontend.scale_robust_px": "frontend.scale.robust_px",
    "frontend.scale_min_pixels": "frontend.scale.min_pixels",
    "frontend.denoiser_checkpoint": "frontend.imu.denoiser_checkpoint",
    "frontend.imu_window": "frontend.imu.window",
    "frontend.imu_context": "frontend.imu.context",
    "frontend.preintegration_scheme": "frontend.imu.preintegration_scheme",
    "frontend.gyro_noise_density": "frontend.imu.gyro_noise_density",
    "frontend.accel_noise_density": "frontend.imu.accel_noise_density",
}


@dataclass(frozen=True)
class BackendConfig:
    """Pose-velocity graph (PVGO) and its solver."""

    enabled: bool = _f(True, "Solve the PVGO; false = front-end only (VO and IMU trajectories, no learning).")
    backend: Literal["gtsam", "pypose"] = _f("gtsam", "Which library solves the graph.")
    solver: Literal["lm", "isam2", "window"] = _f("lm", "Batch LM, incremental iSAM2, or chained windows.")
    formulation: Literal["auto", "custom", "native"] = _f(
        "auto",
        "Which factors express the PVGO (GTSAM back-end). 'custom': the paper-exact CustomFactors / batched "
        "numpy terms (graph.py); 'native': GTSAM's own ImuFactor and BetweenFactorPose3 only, no Python in "
        "the solver (backend/native.py; the same cost with isotropic weights and imu_bias none, differences "
        "otherwise stated in factors/native.py); 'auto': native for iSAM2, custom for LM and windows.",
    )
    imu_frame: Literal["graph", "dead_reckoning"] = _f(
        "graph", "How body-frame IMU deltas reach the world frame (DESIGN.md section 2)."
    )
    init: Literal["imu", "vo"] = _f(
        "vo",
        "Initial values. 'vo': poses chained from VO (IMU across pairs without VO), velocities from smoothed "
        "VO finite differences; holds on long sequences. 'imu': IMU dead reckoning from the first pose; unsafe "
        "beyond a few seconds when the IMU bias is unknown (its error grows with t^2 to t^3 and LM may not "
        "recover), e.g. on long sequences or any that starts in flight.",
    )
    init_velocity_window_s: float = _f(
        0.25,
        "init 'vo': initial velocities are centered differences of the chained positions over +- this many "
        "seconds (at least the neighbouring frames).",
    )
    w_vo: float = _f(
        4.0,
        "Weight w1 of C_VO (and loop edges without a covariance); sigma = 1/w. The rotation / "
        "translation rows use it only where w_vo_rot / w_vo_trans are unset (the kitti and euroc "
        "presets set both).",
    )
    w_vo_rot: float | None = _f(
        None,
        "Weight of C_VO's rotation rows (1/rad) and of loop edges without a covariance; unset (null) = w_vo. "
        "With w_vo_trans, a diagonal C_VO: a VO whose rotation is far better than its translation (KITTI) "
        "says so (docs/fusion.md). Both unset is the paper's isotropic C_VO.",
    )
    w_vo_trans: float | None = _f(
        None, "Weight of C_VO's translation rows (1/m) and of loop edges without a covariance; unset (null) = w_vo."
    )
    w_dv: float = _f(0.1, "Weight w2 of C_dv.")
    w_imu_rot: float = _f(2.0, "Weight w3 of C_IMU^R.")
    w_tv: float = _f(0.1, "Weight w4 of C_txv.")
    use_covariances: bool = _f(False, "Use per-edge covariances (preintegration, denoiser) instead of the weights.")
    imu_bias: Literal["none", "estimate"] = _f(
        "estimate",
        "IMU bias states B(k) with a random walk and bias-aware IMU constraints ('estimate'), or the "
        "paper's four-constraint graph without biases ('none'). Needs the preintegration's bias Jacobians.",
    )
    bias_prior_sigma_gyro: float = _f(
        1.0, "Sigma (rad/s) of the weak prior on the first gyro bias: a gauge, not a belief (docs/imu_bias.md)."
    )
    bias_prior_sigma_acc: float = _f(
        5.0, "Sigma (m/s^2) of the weak prior on the first accelerometer bias: a gauge (docs/imu_bias.md)."
    )
    bias_random_walk_gyro: float = _f(
        1.9393e-5, "Gyro bias random walk (rad/s^2/sqrt(Hz)) between consecutive bias states; EuRoC's datasheet value."
    )
    bias_random_walk_acc: float = _f(
        3.0e-3, "Accelerometer bias random walk (m/s^3/sqrt(Hz)) between consecutive bias states; EuRoC's value."
    )
    vo_robust: Literal["none", "huber", "cauchy"] = _f(
        "none",
        "Robust kernel on the C_VO edges (frame pairs), on the norm of each edge's whitened 6-D residual: a VO "
        "outlier pair (a flow / pose failure; EuRoC-like 60 s renders: 1 % of the pairs carry ~30 % of the VO's "
        "squared error) is then bridged by the IMU instead of bending the trajectory (docs/fusion.md). Every "
        "solver honours it (LM, iSAM2, windows, PyPose, the loop reweighting) and so does the learning's U.",
    )
    vo_robust_k: float = _f(
        1.0, "Parameter of the C_VO robust kernel (whitened units: an edge k sigmas off starts to lose weight)."
    )
    loop_robust: Literal["none", "huber", "cauchy"] = _f("huber", "Robust kernel on loop edges.")
    loop_robust_k: float = _f(1.345, "Parameter of the loop-edge robust kernel (whitened units).")
    loop_robust_start: Literal["odometry", "all"] = _f(
        "odometry",
        "loop.robust gnc / dcs: where the reweighting starts. 'odometry': solve without loop edges first, then "
        "weigh each edge (DCS rule) by its Mahalanobis distance from that solution under its covariance plus the "
        "odometry's marginal uncertainty of the relative pose, so a wrong edge never pulls at full weight "
        "(KITTI 03 / 02 full: one 449 m off, three 180 m off, folded the least-squares start; docs/fusion.md). "
        "'all': the least-squares solution with every edge at full weight (GNC's textbook start).",
    )
    prior_sigma_rot: float = _f(1e-3, "Sigma (rad) of the prior on the first rotation.")
    prior_sigma_pos_m: float = _f(1e-3, "Sigma (m) of the prior on the first position.")
    prior_sigma_vel_m_s: float = _f(0.1, "Sigma (m/s) of the prior on the first velocity.")
    window_size: int = _f(8, "Frames per window for solver 'window' (the authors' N = 8).")
    max_iterations: int = _f(
        100,
        "Most LM iterations (KITTI 03 full, 799 frames, needs 54 to its certified optimum, KITTI 01 full more; "
        "a converged solve stops earlier).",
    )
    relative_tolerance: float = _f(1e-8, "LM stops when the relative cost decrease is below this.")
    lm_lambda_initial: float = _f(
        1e-9,
        "LM's first damping lambda (whitened units, GTSAM's default is 1e-5; 1e-9 measured faster on PVGO, "
        "docs/backend_gtsam.md).",
    )
    lm_lambda_factor: float = _f(
        10.0,
        "LM divides lambda by this after an accepted step and multiplies it after a "
        "rejected one (GTSAM's fixed factor).",
    )
    isam2_relinearize_threshold: float = _f(
        0.01,
        "solver 'isam2': relinearize a variable when its tangent update exceeds this (GTSAM's default 0.1 is loose).",
    )
    isam2_relinearize_threshold_linear: float | None = _f(
        0.1,
        "solver 'isam2' (native formulation): the relinearization threshold of translations (m), velocities (m/s) "
        "and biases, which enter the residuals linearly for fixed rotations (GTSAM's default 0.1); "
        "isam2_relinearize_threshold then applies to rotations (rad) only. null = isam2_relinearize_threshold for "
        "every variable (docs/online.md: the tail latency it costs).",
    )
    isam2_relinearize_skip: int = _f(
        10, "solver 'isam2': check for relinearization every this many updates (GTSAM default)."
    )
    isam2_factorization: Literal["qr", "cholesky"] = _f(
        "qr",
        "solver 'isam2' (native formulation): how iSAM2 factorizes its cliques. GTSAM's Cholesky declares a "
        "clique indeterminate when the last two diagonal entries of its R differ by 2^12 or more, which a long PVGO's weak drift "
        "direction triggers (KITTI 00 synthetic: at frames 549-557), costing a restart; QR has no such test "
        "(docs/online.md).",
    )
    isam2_final_updates: int = _f(
        10, "solver 'isam2': most extra updates after the last frame to let the estimate settle (converged flag)."
    )
    isam2_tolerance: float = _f(
        1e-7,
        "solver 'isam2': converged when one Gauss-Newton step from the final estimate would lower the cost by less "
        "than this fraction (the batch optimum to about this relative cost; else isam2_final_batch).",
    )
    isam2_final_batch: bool = _f(
        True,
        "solver 'isam2': when the final estimate fails that test, finish with batch LM from it (the result is "
        "then the batch optimum; the per-frame estimates stay iSAM2's).",
    )
    pypose_max_jacobian_mb: float = _f(
        2048.0, "backend 'pypose': refuse problems whose dense Jacobian (PyPose's LM is dense) exceeds this many MB."
    )
    pypose_time_limit_s: float = _f(
        0.0, "backend 'pypose': stop LM after this wall time, marked not converged (0 = no limit)."
    )
    pypose_device: str = _f("cpu", "backend 'pypose': torch device of the solve: cpu | cuda | cuda:N | auto.")


@dataclass(frozen=True)
class LearningConfig:
    """Imperative (bilevel, one-step) self-supervised learning."""

    iterations: int = _f(0, "Imperative iterations (0 = inference only).")
    schedule: Literal["alternate", "vo", "imu", "both"] = _f(
        "alternate", "Which network each iteration trains; 'alternate' switches every epoch."
    )
    lr_vo: float = _f(3e-6, "Adam learning rate of the pose network (paper: 3e-6).")
    lr_imu: float = _f(3e-6, "Adam learning rate of the IMU denoiser.")
    gradient: Literal["one_step", "unrolled"] = _f("one_step", "One-step (stationary point) or unrolled gradient.")
    unrolled_iterations: int = _f(10, "Solver iterations differentiated through when gradient = unrolled.")
    epoch_iterations: int = _f(
        1, "Imperative iterations per epoch; schedule 'alternate' trains VO on even epochs, IMU on odd ones."
    )
    one_step_method: Literal["torch", "gtsam"] = _f(
        "torch",
        "One-step dL/dz from torch autograd of U at P*, or injected from GTSAM's linearization (equal; tested).",
    )
    unrolled_damping: float = _f(
        0.0, "Marquardt damping lambda of the unrolled Gauss-Newton steps (0 = plain Gauss-Newton)."
    )
    max_grad_norm: float = _f(0.0, "Clip each network's gradient to this norm before the Adam step (0 = no clipping).")
    safe_step: bool = _f(
        True,
        "Accept a parameter step only if it does not raise U at the re-solved optimum; else halve it (safe_step_backtracks times), then reject it. The learning rate follows the accepted step (capped at lr_vo / lr_imu). An accepted step costs nothing extra (its check is the next iteration's solve); see docs/imperative.md for the measurement behind the default.",
    )
    safe_step_backtracks: int = _f(3, "learning.safe_step: step halvings tried before a step is rejected.")
    vo_trainable: Literal["all", "head", "confidence"] = _f(
        "all",
        "Pose-network parameters learning moves: all; head (the MLP after the convolutional encoder and the "
        "rotation / translation outputs; the encoder stays as pretrained); or confidence (only the per-pixel "
        "weights of the epipolar refinement, a 3.3 k-parameter head attached at zero where the checkpoint "
        "has none, so learning starts from exactly the unweighted refinement).",
    )
    optimizer: Literal["adam", "sgd"] = _f(
        "adam",
        "Optimizer of imperative learning: Adam (the paper's; its first steps move every weight by about "
        "the learning rate, whatever the gradient's size) or plain SGD (a step proportional to the gradient; "
        "lr_vo / lr_imu are then SGD rates, on another scale than Adam's).",
    )
    validation_fraction: float = _f(
        0.0,
        "Share of the frame pairs held out from the gradient, in contiguous blocks of validation_block pairs "
        "spread over the sequence (0 = none). Their measurements stay in the graph; with safe_step a step is "
        "accepted only if neither U of the training pairs nor U of the held-out pairs rises at the re-solved "
        "optimum (validation in U: no ground truth), so a step that fits the training pairs at the held-out "
        "ones' expense is halved or rejected.",
    )
    validation_block: int = _f(10, "learning.validation_fraction: frame pairs per held-out block.")
    pair_grad_clip: float = _f(
        0.0,
        "Clip each frame pair's dU/dz (its VO part and its IMU part separately) to this multiple of the "
        "median over the pairs before the pull-back (0 = no clipping): a robust upper-level loss, so that a "
        "few pairs with large residuals cannot steer the whole network.",
    )
    vo_hold_mean: Literal["none", "rotation", "motion"] = _f(
        "none",
        "Project each pose-net step onto the parameter directions that leave the sequence mean of the VO "
        "rotation ('rotation') or of the VO rotation and translation ('motion') unchanged, to first order. "
        "With the IMU biases states of the graph (backend.imu_bias estimate), a constant rotation offset of "
        "every VO pair is absorbed by the gyro bias, and at nearly constant velocity a VO scale error is "
        "hardly seen by the accelerometer: U is (nearly) flat along them, so a step that lowers U elsewhere "
        "may drift along them (docs/imperative.md). Costs three ('rotation') or six ('motion') more "
        "pose-net pull-backs per VO iteration.",
    )
    bias: Literal["free", "prior", "fixed"] = _f(
        "free",
        "The IMU bias states (backend.imu_bias estimate) in the learning's lower-level problem, i.e. in the "
        "solves whose U learning lowers (the first pass and the final solve are not changed): 'free' = the "
        "back-end's own (a weak gauge prior on B(0)); 'prior' = a prior on B(0) of sigma "
        "learning.bias_prior_sigma_gyro / _acc around the front-end's bias estimate (the sensor spec's turn-on "
        "bias), so a constant rotation offset of every VO pair is no longer absorbed for free; 'fixed' = the bias "
        "held at the estimate of the first learning solve (the pre-learning P*) in every learning solve. The "
        "one-step gradient is exact for each (tested against finite differences of the re-solved U*).",
    )
    bias_prior_sigma_gyro: float = _f(
        5e-3,
        "learning.bias prior: sigma (rad/s) of the prior on the first gyro bias state (the simulator's turn-on "
        "spread sim.bias0_gyro_sigma).",
    )
    bias_prior_sigma_acc: float = _f(
        5e-2,
        "learning.bias prior: sigma (m/s^2) of the prior on the first accelerometer bias state (sim.bias0_acc_sigma).",
    )
    upper_kernel: Literal["none", "cauchy", "huber"] = _f(
        "none",
        "A robust upper level on the VO terms: each pair's VO dU/dz weighted by rho'(|r_k|^2) of this kernel "
        "(IRLS weights at P*, so a few outlier pairs cannot dominate the step) and the safe step's U* taken "
        "with the same kernel. The lower level stays least squares, so the one-step gradient is then that "
        "of the robust U at P* held fixed, not exact dU*/dtheta (exact where the back-end's VO edges carry "
        "the same kernel).",
    )
    upper_kernel_width: float = _f(
        2.0,
        "learning.upper_kernel: the kernel's width as a multiple of the median VO whitened residual norm "
        "over the pairs at the first learning solve (scale-free; held for the whole run).",
    )
    input_cache: Literal["auto", "memory", "disk"] = _f(
        "auto",
        "Where the cached front-end inputs of learning live: memory, disk (the run folder), or auto (disk above input_cache_memory_mb).",
    )
    input_cache_memory_mb: float = _f(
        1024.0, "learning.input_cache auto: keep the cached inputs in memory up to this size (MB)."
    )


@dataclass(frozen=True)
class LoopConfig:
    """Loop closure: place recognition and geometric verification."""

    enabled: bool = _f(False, "Detect loops and add loop edges.")
    min_frame_gap: int = _f(50, "Smallest frame gap between a loop's two frames.")
    min_inliers: int = _f(30, "Smallest number of verified feature inliers for a loop edge.")
    keyframe_stride: int = _f(
        0,
        "Every n-th frame is a loop keyframe when no frame list is given (1 = all frames; 0 = auto: the stride "
        "that gives about loop.keyframe_rate_hz keyframes per second).",
    )
    keyframe_rate_hz: float = _f(
        5.0, "keyframe_stride 0: the keyframe rate aimed at (frames faster than this are thinned)."
    )
    beside_vo: bool = _f(
        True,
        "islam-gtsam run: place recognition and forward verification (features, vocabulary, PnP) run in a "
        "background thread while the VO runs; only the checks that need the VO's odometry wait for it "
        "(same edges; false = all after the VO).",
    )
    beside_vo_nice: int = _f(
        0,
        "loop.beside_vo: how much lower the loop stage's threads run than the VO (a nice increment, 0-19, "
        "Linux; 0 = the same priority): on an otherwise idle machine they then take the cycles the VO leaves "
        "idle instead of slowing it; on a machine loaded by other processes they starve and the run waits for "
        "them after the VO (docs/loop.md: 121 s on a 30 s render under load 20).",
    )
    threads: int = _f(
        2,
        "Worker threads of the loop stage's feature extraction and verification (OpenCV releases the GIL); "
        "1 = sequential, same results.",
    )
    orb_features: int = _f(1000, "ORB keypoints detected per left (and right) image.")
    vocabulary_words: int = _f(500, "Words of the binary bag-of-words vocabulary trained on the sequence's own frames.")
    vocabulary_iterations: int = _f(6, "k-majority iterations of the vocabulary training.")
    vocabulary_samples: int = _f(10000, "Most ORB descriptors sampled from the frames to train the vocabulary.")
    top_k: int = _f(3, "Retrieved candidates per query frame that go to geometric verification.")
    min_score: float = _f(
        0.05, "Smallest bag-of-words similarity (sum of min over L1-normalized tf-idf vectors) of a candidate."
    )
    ratio_test: float = _f(0.8, "Lowe ratio: best / second-best Hamming distance of an accepted descriptor match.")
    max_hamming: int = _f(64, "Largest Hamming distance (of 256 bits) of an accepted descriptor match.")
    stereo_max_row_px: float = _f(
        2.0, "Largest row difference (px, scaled by the ORB octave) of a left-right stereo match."
    )
    stereo_min_disparity_px: float = _f(1.0, "Smallest disparity of a stereo point (farther points are left out).")
    pnp_threshold_px: float = _f(3.0, "RANSAC inlier threshold of the PnP reprojection error.")
    pnp_iterations: int = _f(300, "RANSAC iterations of cv2.solvePnPRansac.")
    min_inlier_ratio: float = _f(0.25, "Smallest share of the descriptor matches that are PnP inliers.")
    max_rms_px: float = _f(1.5, "Largest RMS reprojection error (px) of the refined inliers.")
    max_translation_m: float = _f(0.0, "Largest translation of an accepted loop edge (0 = no limit).")
    max_translation_baselines: float = _f(
        40.0,
        "Largest translation of a loop edge in stereo baselines (0 = no limit): beyond ORB-SLAM's 'close' "
        "range of 40 baselines a stereo depth is too coarse for an accurate edge, and two frames that far "
        "apart are odometry, not a revisit (4.4 m EuRoC-like, 21.6 m KITTI-like).",
    )
    edges_per_query: int = _f(1, "Verified edges kept per query frame (the ones with most inliers).")
    pixel_sigma_px: float = _f(
        1.0, "Keypoint localization sigma (px) at ORB octave 0, times 1.2 per octave, for the edge covariance."
    )
    disparity_sigma_px: float = _f(
        0.3, "Stereo disparity sigma (px) of the match frame's 3-D points, for the edge covariance."
    )
    covariance_scale: float = _f(
        1.0, "Multiplies the loop-edge covariance from the inlier geometry (>1 = trust loops less)."
    )
    max_error_probability: float = _f(
        0.99,
        "Accuracy check: an edge is kept only when the confidence ellipsoids of its own covariance at this "
        "probability (chi-square, 3 dof per block) lie within loop.max_error_rot_deg / loop.max_error_trans_m "
        "(0 = check off): an edge right on average but too uncertain to be trusted stays out.",
    )
    max_error_rot_deg: float = _f(
        2.0,
        "Accuracy check: largest rotation error (deg) an accepted edge may have (the issue's bound on a wrong edge).",
    )
    max_error_trans_m: float = _f(
        0.0,
        "Accuracy check: largest translation error (m) an accepted edge may have (0 = auto: 0.5 m for a stereo "
        "baseline over 0.3 m, KITTI-like, else 0.2 m, as loop.eval_max_trans_m).",
    )
    bidirectional_check: bool = _f(
        True,
        "Forward/backward stereo consistency: also solve PnP the other way round (the query frame's stereo "
        "points in the match image) and reject the edge when the two poses disagree beyond their own "
        "covariances (and beyond the floors below); a passing edge is re-estimated from both directions.",
    )
    bidirectional_probability: float = _f(
        0.99,
        "Bidirectional check: chi-square quantile (6 dof) of the Mahalanobis gate on the forward-backward "
        "disagreement under the sum of both directions' covariances.",
    )
    bidirectional_min_rot_deg: float = _f(
        1.0,
        "Bidirectional check: a disagreement below this rotation (deg) and below bidirectional_min_trans_m is "
        "never rejected, however significant (half of the 2 deg at which an evaluated edge counts as wrong).",
    )
    bidirectional_min_trans_m: float = _f(
        0.05,
        "Bidirectional check: a disagreement below this translation (m) and below bidirectional_min_rot_deg is "
        "never rejected (a few cm: the stereo depth error of a point a few metres away).",
    )
    temporal_window: int = _f(
        5,
        "Temporal consistency: verified candidates (m', q') support (m, q) when |q - q'| and |m - m'| are at most "
        "this many keyframes (ORB-SLAM's consecutive consistent candidates, offline).",
    )
    temporal_min_support: int = _f(
        2,
        "Temporal consistency: other queries with a supporting verified candidate an edge needs (each query counts "
        "once; 0 = check off; ORB-SLAM: 2).",
    )
    consistency_probability: float = _f(
        0.99, "Odometry and pairwise (PCM) checks: chi-square quantile (6 dof) of the Mahalanobis gate."
    )
    odometry_check: bool = _f(
        True,
        "Reject an edge that disagrees with the chained odometry between its frames "
        "(within the odometry's drift covariance); needs the odometry (the run's VO).",
    )
    pcm: bool = _f(
        True,
        "Pairwise consistency maximization (Mangelson et al. 2018): keep the largest set of edges "
        "that are pairwise consistent through the odometry; needs the odometry.",
    )
    pcm_max_candidates: int = _f(
        1500, "Most edges entering PCM (the ones with most inliers); the clique search is exact below this size."
    )
    odometry_rotation: Literal["vo", "gyro"] = _f(
        "vo",
        "Rotation of the odometry the loop checks use: 'vo' = the VO's; 'gyro' = the IMU's preintegrated rotation "
        "with its bias fitted to the VO's rotations (loop/odometry.py gyro_rotation_motions; the VO's where the "
        "IMU is absent or unusable): a model closer to the truth where the VO's rotation drifts more than a gyro (a "
        "drone turning fast), which keeps more long-gap revisits and also more aliases within the translation "
        "drift (docs/loop.md); the translation is the VO's either way.",
    )
    evidence_rescue: bool = _f(
        True,
        "An edge that fails the odometry check with loop.odometry_rotation vo but passes it with the gyro's "
        "rotation (a model closer to the truth where the VO's rotation drifts, docs/loop.md) is kept when the "
        "image evidence around it backs it: more neighbouring queries re-detect the same place consistently "
        "(short cycles through the odometry within the gate) than show another place for the same view "
        "(loop.evidence_*). Needs an IMU; off = the VO check alone.",
    )
    evidence_probability: float = _f(
        0.9,
        "Image evidence: chi-square quantile (6 dof) the gyro-rotation odometry's Mahalanobis^2 must stay within "
        "for an edge to be kept against a failed VO check (stricter than loop.consistency_probability: the "
        "edge overrides a check it failed; docs/loop.md).",
    )
    evidence_window: int = _f(
        5,
        "Image evidence: candidates of queries within this many keyframes, whose match frames lie within it too, "
        "support a candidate when their cycle with it is within the odometry gate.",
    )
    evidence_conflict_window: int = _f(
        10,
        "Image evidence: candidates of queries within loop.evidence_window keyframes whose match frames lie within "
        "this many keyframes conflict with a candidate when their cycle with it is outside the gate.",
    )
    evidence_ratio: float = _f(
        1.0,
        "Image evidence: a candidate is kept when its supporting queries number at least "
        "loop.temporal_min_support and more than this times its conflicting queries.",
    )
    odometry_trans_drift: float = _f(
        0.10,
        "1-sigma translation scale error of the odometry (10 %: a poor VO), constant along a segment: it moves the "
        "end point along the net displacement.",
    )
    odometry_rot_drift_deg_per_m: float = _f(
        0.05, "1-sigma rotation drift of the odometry per metre travelled (deg/m; 0.05 = 5 deg per 100 m)."
    )
    odometry_rot_drift_frac: float = _f(
        0.05, "1-sigma rotation drift of the odometry as a fraction of the rotation angle turned."
    )
    odometry_rot_bias_rad_per_s: float = _f(
        5e-3,
        "1-sigma rotation-rate bias of the odometry, per body axis (rad/s), constant along a segment: with "
        "loop.odometry_rotation gyro the gyro bias left after its fit to the VO's rotations, which is the size "
        "of the VO's own rotation drift per second.",
    )
    odometry_trans_bias_per_m: float = _f(
        0.05,
        "1-sigma translation bias of the odometry per metre travelled, per body axis (m/m; a sideways or "
        "vertical drift while moving), constant along a segment.",
    )
    odometry_sigma_rot_deg: float = _f(0.2, "Per-frame-pair rotation sigma (deg) of the odometry (random walk).")
    odometry_sigma_trans_m: float = _f(0.01, "Per-frame-pair translation sigma (m) of the odometry (random walk).")
    robust: Literal["gnc", "dcs", "kernel"] = _f(
        "dcs",
        "How the back-end can switch a wrong loop edge off: 'gnc' = graduated non-convexity with a truncated "
        "least-squares cost over the loop edges (rejected edges get weight 0), 'dcs' = dynamic covariance "
        "scaling (default: on a KITTI-length PVGO with 18 of 60 edges wrong it switched off all 18 and no "
        "right one, GNC-TLS also 2 right ones; docs/loop.md), 'kernel' = only the M-estimator "
        "backend.loop_robust (Huber by default).",
    )
    robust_probability: float = _f(
        0.99, "gnc / dcs: chi-square quantile (6 dof) of a loop edge's whitened residual that is still an inlier."
    )
    gnc_max_iterations: int = _f(40, "gnc: most reweighting rounds (each a warm-started LM solve).")
    gnc_mu_step: float = _f(1.4, "gnc: factor by which the control parameter mu grows each round (Yang et al. 2020).")
    eval_max_rot_deg: float = _f(
        2.0, "Evaluation with ground truth: an accepted edge off by more than this rotation is wrong."
    )
    eval_max_trans_m: float = _f(
        0.0,
        "Evaluation with ground truth: an accepted edge off by more than this translation is wrong "
        "(0 = auto: 0.5 m for a stereo baseline over 0.3 m, as KITTI's, else 0.2 m).",
    )
    eval_revisit_radius_m: float = _f(
        0.0, "Evaluation: a true revisit has camera centres within this distance (0 = auto: 10 stereo baselines)."
    )
    eval_revisit_angle_deg: float = _f(30.0, "Evaluation: a true revisit has optical axes within this angle.")
    measurement: Literal["pnp", "network"] = _f(
        "pnp",
        "Where an accepted loop edge's relative pose comes from: 'pnp' = the stereo PnP of the verification "
        "(a constant during learning), 'network' = the VO network on the pair (flow, pose net, stereo scale: "
        "the path of C_VO; a C_VO-type edge with C_VO's noise whose measurement is live during learning, so "
        "the one-step gradient reaches the pose net through it). PnP stays the verifier "
        "(loop/network_edges.py).",
    )
    network_probability: float = _f(
        0.99,
        "measurement network: chi-square quantile (6 dof) of the gate on the network-vs-PnP disagreement under "
        "the sum of the PnP covariance and C_VO's; an edge beyond it is dropped.",
    )
    network_motion_factor: float = _f(
        2.0,
        "measurement network: a pair whose PnP translation (rotation) exceeds this many times the largest "
        "translation (rotation) of the run's own valid VO pairs is beyond the network's range: PnP is kept.",
    )
    network_max_rms_px: float = _f(
        1.0,
        "measurement network: largest reprojection RMS (1/4-grid px) of the network's stereo scale fit on the "
        "pair (the flow's agreement with the motion); above it PnP is kept.",
    )


@dataclass(frozen=True)
class EvalConfig:
    """Trajectory evaluation."""

    ate_alignment: Literal["se3", "sim3", "none"] = _f(
        "se3", "Alignment before ATE; stereo-inertial scale is observable, so SE(3) by default."
    )
    rpe_delta_frames: int = _f(1, "Frame gap of the relative pose error.")
    plots: bool = _f(True, "Write trajectory plots (PNG).")
    max_time_diff_s: float = _f(0.01, "Largest time difference of poses associated by timestamp (evo's max_diff).")
    rme_scale_align: bool = _f(
        True, "Scale-align the estimate before the TartanAir relative motion error, as the TartanAir tools do."
    )


@dataclass(frozen=True)
class GapConfig:
    """A domain gap between the pretraining renders and this one (islam_gtsam/sim/gap.py, docs/simulator.md).

    Every field is continuous; 0 (or 1 for the *_scale fields) is the pretraining domain. Random
    parts (walks, noise, texture patterns, drawn scale factors) come from the render's seed.
    `synth --gap NAME` fills these from a named preset (sim/gap.py GAP_PRESETS)."""

    name: str = _f("none", "Label of the preset these values came from (recorded, not used).")
    # photometric: auto-exposure and sensor
    exposure_walk: float = _f(
        0.0, "Std-dev of the auto-exposure target's log-gain (stationary, smooth random process)."
    )
    exposure_walk_tau_s: float = _f(2.0, "Correlation time (s) of that random process.")
    exposure_jump_hz: float = _f(0.0, "Rate (1/s) of auto-exposure steps (scene brightness changes).")
    exposure_jump_sigma: float = _f(0.0, "Std-dev of the log-gain of one step.")
    exposure_lag_s: float = _f(0.0, "Time constant (s) with which the gain follows its target (auto-exposure lag).")
    stereo_gain_mismatch: float = _f(0.0, "Relative gain of cam1 against cam0 (0.05 = right 5 % brighter).")
    vignetting: float = _f(0.0, "Irradiance lost at the image corners (0.3 = corners at 70 %), smooth radial falloff.")
    vignetting_centre_px: float = _f(
        0.0, "Distance (px) of the vignetting centre from the principal point, direction from the seed."
    )
    gamma: float = _f(1.0, "Camera response exponent: out = in^(1/gamma) (1 = linear, as pretraining).")
    response_s_curve: float = _f(0.0, "Strength of an S-shaped tone curve after the gamma (0 = none, 1 = strong).")
    black_level_dn: float = _f(0.0, "Residual black offset in grey levels.")
    shot_noise_dn: float = _f(
        0.0,
        "Photon shot noise std-dev (grey levels) at mid grey (128) and unit gain; variance grows with the signal and the gain.",
    )
    read_noise_dn: float = _f(0.0, "Read noise std-dev (grey levels) at unit gain; grows with the analog gain.")
    prnu: float = _f(0.0, "Photo-response non-uniformity: std-dev of a fixed per-pixel gain pattern (0.01 = 1 %).")
    blur_exposure_s: float = _f(
        0.0, "Exposure time (s) at unit gain for motion blur along the true camera motion (0 = sharp)."
    )
    blur_max_samples: int = _f(12, "Most samples along a pixel's motion path for the blur.")
    # optics and calibration
    distortion_k1: float = _f(0.0, "Residual radial-tangential distortion left in the rectified images: k1.")
    distortion_k2: float = _f(0.0, "Residual distortion k2.")
    distortion_p1: float = _f(0.0, "Residual distortion p1.")
    distortion_p2: float = _f(0.0, "Residual distortion p2.")
    focal_error: float = _f(
        0.0, "Relative error of the declared focal length (images rendered with f (1 + e), sensor.yaml says f)."
    )
    principal_point_error_px: float = _f(0.0, "Error (px) of the declared principal point, direction from the seed.")
    rectification_error_deg: float = _f(0.0, "Rotation (deg) of cam1 left in the rectified pair, axis from the seed.")
    # world
    texture_mix: float = _f(
        0.0,
        "Weight of a texture family never used in pretraining in every material (0 = pretraining textures, 1 = only the new family).",
    )
    texture_beta: float = _f(
        2.0, "Spectral slope of the new family: power ~ 1/f^beta (2 = natural-image-like; lower = more fine detail)."
    )
    texture_contrast: float = _f(
        1.0, "Multiplies every albedo's deviation from its mean (0.5 = washed out, 1.5 = crisp)."
    )
    texture_scale: float = _f(1.0, "Multiplies the metres per texture tile (2 = features twice as large).")
    light_ambient: float = _f(0.55, "Ambient share of the shading (pretraining 0.55; the rest is Lambertian).")
    light_tilt_deg: float = _f(0.0, "Tilt (deg) of the light from vertical, azimuth from the seed.")
    # IMU
    gyro_scale_sigma: float = _f(
        0.0, "Std-dev of the per-axis gyro scale-factor error (0.01 = 1 %), drawn per sequence."
    )
    acc_scale_sigma: float = _f(0.0, "Std-dev of the per-axis accelerometer scale-factor error.")
    gyro_misalignment_rad: float = _f(0.0, "Std-dev of the gyro's axis misalignment (off-diagonal, rad).")
    acc_misalignment_rad: float = _f(0.0, "Std-dev of the accelerometer's axis misalignment (rad).")
    imu_bias0_scale: float = _f(1.0, "Multiplies sim.bias0_gyro_sigma and sim.bias0_acc_sigma (the turn-on bias).")
    imu_bias_walk_scale: float = _f(
        1.0, "Multiplies the true bias random walk (imu0/sensor.yaml keeps the declared one)."
    )
    imu_time_offset_s: float = _f(0.0, "IMU clock minus camera clock (s): the IMU samples the motion at t + offset.")


@dataclass(frozen=True)
class SimConfig:
    """The simulator behind `islam-gtsam synth` (docs/simulator.md)."""

    profile: Literal["room", "street"] = _f(
        "room",
        "Procedural trajectory when no trajectory file is given: drone/handheld flight in a room, or a car on a street.",
    )
    trajectory: str = _f(
        "", "Ground-truth file (TUM .txt, EuRoC .csv or ASL folder, KITTI poses .txt) to follow instead of a profile."
    )
    world: Literal["auto", "room", "street"] = _f(
        "auto",
        "Scene built around the trajectory; 'auto' = the profile's, or street for KITTI files and paths over 40 m.",
    )
    camera: Literal["euroc", "kitti"] = _f(
        "euroc", "Camera preset: EuRoC-like (752x480, 0.11 m) or KITTI-like (1241x376, 0.54 m)."
    )
    width_px: int = _f(0, "Image width (0 = the preset's); intrinsics scale with it unless sim.intrinsics is given.")
    height_px: int = _f(0, "Image height (0 = the preset's).")
    intrinsics: tuple[float, ...] = _f(
        (), "Rectified pinhole [fx, fy, cx, cy] in pixels of the output size (empty = preset)."
    )
    baseline_m: float = _f(0.0, "Stereo baseline in metres (0 = the preset's).")
    camera_rate_hz: float = _f(0.0, "Stereo frame rate (0 = the preset's: 20 Hz EuRoC, 10 Hz KITTI).")
    imu_rate_hz: float = _f(200.0, "Synthetic IMU rate.")
    duration_s: float = _f(0.0, "Length of the sequence (0 = the whole trajectory; profiles default to 20 s).")
    start_s: float = _f(0.0, "Skip this much of the trajectory file before the first frame.")
    real_imu: bool = _f(
        False,
        "Use the real IMU log recorded with the trajectory (EuRoC ASL folder with imu0) instead of synthesizing one.",
    )
    imu_yaml: str = _f("", "Kalibr/EuRoC imu yaml with the noise densities ('' = EuRoC ADIS16448 values).")
    imu_noise_scale: float = _f(1.0, "Multiplies every IMU noise density (0 = noise-free IMU).")
    bias0_gyro_sigma: float = _f(5e-3, "Sigma (rad/s) of the random initial gyro bias.")
    bias0_acc_sigma: float = _f(5e-2, "Sigma (m/s^2) of the random initial accelerometer bias.")
    knot_spacing_s: float = _f(0.0, "B-spline knot spacing (0 = max(0.05 s, the file's sample interval)).")
    spline_smoothing: float = _f(
        1e-3, "Weight of the spline's second-difference penalty (smooths motion-capture jitter)."
    )
    depth: bool = _f(False, "Write ground-truth depth (depth0/, depth1/: uint16 PNG, metres x 256, 0 = none).")
    flow: bool = _f(False, "Write ground-truth optical flow cam0 k -> k+1 (flow0/: KITTI flow PNG).")
    clutter: int = _f(25, "Number of clutter boxes in a room world.")
    exposure_change: float = _f(
        0.0, "Std-dev of the log exposure gain's random walk per second (0 = constant exposure)."
    )
    image_noise_dn: float = _f(0.0, "Std-dev of Gaussian sensor noise in 8-bit grey levels (0 = none).")
    motion_blur_samples: int = _f(1, "Renders averaged over the exposure time (1 = no motion blur).")
    exposure_time_s: float = _f(0.005, "Exposure time used for motion blur.")
    supersample: int = _f(
        1, "Odd sub-pixel factor for edge anti-aliasing (3 = 9 rays per pixel, 9x the cost); depth stays exact."
    )
    aliasing_period_m: float = _f(
        0.0,
        "Perceptual-aliasing world (0 = off): the world repeats every this many metres. Street: the facades "
        "and parked cars of one block (rounded to whole 8 m road tiles) repeat along the road; room: the "
        "clutter and wall panels of one cell repeat on a lattice and the textures become periodic.",
    )
    gap: GapConfig = field(
        default_factory=GapConfig, metadata={"help": "Domain gap to the pretraining renders (synth --gap NAME)."}
    )


@dataclass(frozen=True)
class Config:
    """The whole resolved configuration of one run."""

    preset: str = _f("default", "Name of the preset or file this config was resolved from.")
    seed: int = _f(0, "Seed of every random generator in the run.")
    data: DataConfig = field(default_factory=DataConfig, metadata={"help": "Sequence reading."})
    frontend: FrontendConfig = field(default_factory=FrontendConfig, metadata={"help": "Front-end."})
    backend: BackendConfig = field(default_factory=BackendConfig, metadata={"help": "Back-end."})
    learning: LearningConfig = field(default_factory=LearningConfig, metadata={"help": "Learning."})
    loop: LoopConfig = field(default_factory=LoopConfig, metadata={"help": "Loop closure."})
    eval: EvalConfig = field(default_factory=EvalConfig, metadata={"help": "Evaluation."})
    sim: SimConfig = field(default_factory=SimConfig, metadata={"help": "Simulator (islam-gtsam synth)."})


PRESETS = ("euroc", "kitti", "tartanair", "synthetic", "smoke")


def presets_dir() -> Path:
    """The folder of the YAML presets: the package's configs/ (package data; in a checkout a link to the
    top-level configs/), else the checkout's configs/ (a source tree whose link was not kept)."""
    packaged = Path(__file__).resolve().parent / "configs"
    if (packaged / "smoke.yaml").is_file():
        return packaged
    return repo_root() / "configs"


def load_config(source: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> Config:
    """Resolve a config from defaults, a preset name or YAML path, and dotted overrides.

    Args:
        source: a preset name ('euroc', ...), a path to a YAML file, or None for the defaults.
        overrides: {"backend.solver": "isam2", ...}; values may be strings (parsed as YAML scalars).
    """
    cfg = Config()
    if source:
        path = _resolve_source(source)
        data = _read_yaml(path)
        cfg = merge(cfg, data, origin=str(path))
        cfg = dataclasses.replace(cfg, preset=data.get("preset", Path(path).stem))
    if overrides:
        nested: dict[str, Any] = {}
        for key, value in overrides.items():
            if isinstance(value, str):
                value = _parse_scalar(value)
            _set_dotted(nested, key, value)
        cfg = merge(cfg, nested, origin="command line")
    where = [str(source)] if source else []
    validate(cfg, origin=" + ".join(where + (["command line"] if overrides else [])) or "defaults")
    return cfg


# ---------------------------------------------------------------------------------------------- ranges
# The allowed range of every numeric field, checked when a config is resolved (before any work):
# ('>', 0) strictly positive, ('>=', 0) non-negative, ('in', lo, hi) closed interval, ('oi', lo, hi)
# open interval, ('finite',) any finite number. tests/test_config.py checks that every int / float field has a rule.
_POS, _NONNEG = (">", 0), (">=", 0)
RANGES: dict[str, tuple] = {
    "seed": _NONNEG,
    "data.image_width_px": (">=", 8),
    "data.image_height_px": (">=", 8),
    "data.start_frame": _NONNEG,
    "data.max_frames": _NONNEG,
    "data.stride": (">=", 1),
    "data.max_imu_gap_s": _NONNEG,
    "data.start_s": _NONNEG,
    "data.duration_s": _NONNEG,
    "frontend.vo.pose_refine_iterations": (">=", -1),
    "frontend.scale.min_disparity_px": _NONNEG,
    "frontend.scale.canny_low": ("in", 0, 1000),
    "frontend.scale.canny_high": ("in", 0, 1000),
    "frontend.imu.window": (">=", 1),
    "frontend.scale.refine_iterations": _NONNEG,
    "frontend.scale.robust_px": _POS,
    "frontend.scale.min_pixels": (">=", 1),
    "frontend.vo.max_speed_m_s": _POS,
    "frontend.vo.max_rotation_rad": _POS,
    "frontend.imu.context": _NONNEG,
    "frontend.imu.rest_max_vo_speed_m_s": _POS,
    "frontend.stereo.sgbm_max_disparity_px": (">=", 16),
    "frontend.vo.threads": (">=", 1),
    "frontend.imu.gyro_noise_density": _POS,
    "frontend.imu.accel_noise_density": _POS,
    "backend.init_velocity_window_s": _POS,
    "backend.w_vo": _POS,
    "backend.w_vo_rot": _POS,
    "backend.w_vo_trans": _POS,
    "backend.w_dv": _POS,
    "backend.w_imu_rot": _POS,
    "backend.w_tv": _POS,
    "backend.bias_prior_sigma_gyro": _POS,
    "backend.bias_prior_sigma_acc": _POS,
    "backend.bias_random_walk_gyro": _POS,
    "backend.bias_random_walk_acc": _POS,
    "backend.vo_robust_k": _POS,
    "backend.loop_robust_k": _POS,
    "backend.prior_sigma_rot": _POS,
    "backend.prior_sigma_pos_m": _POS,
    "backend.prior_sigma_vel_m_s": _POS,
    "backend.window_size": (">=", 2),
    "backend.max_iterations": (">=", 1),
    "backend.relative_tolerance": _NONNEG,
    "backend.lm_lambda_initial": _POS,
    "backend.lm_lambda_factor": (">", 1),
    "backend.isam2_relinearize_threshold": _NONNEG,
    "backend.isam2_relinearize_threshold_linear": _NONNEG,
    "backend.isam2_relinearize_skip": (">=", 1),
    "backend.isam2_final_updates": _NONNEG,
    "backend.isam2_tolerance": _NONNEG,
    "backend.pypose_max_jacobian_mb": _POS,
    "backend.pypose_time_limit_s": _NONNEG,
    "learning.iterations": _NONNEG,
    "learning.lr_vo": _NONNEG,
    "learning.lr_imu": _NONNEG,
    "learning.unrolled_iterations": (">=", 1),
    "learning.epoch_iterations": (">=", 1),
    "learning.unrolled_damping": _NONNEG,
    "learning.max_grad_norm": _NONNEG,
    "learning.safe_step_backtracks": _NONNEG,
    "learning.input_cache_memory_mb": _NONNEG,
    "learning.validation_fraction": ("in", 0, 0.5),
    "learning.validation_block": (">=", 1),
    "learning.pair_grad_clip": _NONNEG,
    "learning.bias_prior_sigma_gyro": _POS,
    "learning.bias_prior_sigma_acc": _POS,
    "learning.upper_kernel_width": _POS,
    "loop.min_frame_gap": (">=", 1),
    "loop.min_inliers": (">=", 3),
    "loop.keyframe_stride": _NONNEG,
    "loop.keyframe_rate_hz": _POS,
    "loop.orb_features": (">=", 1),
    "loop.vocabulary_words": (">=", 2),
    "loop.vocabulary_iterations": (">=", 1),
    "loop.vocabulary_samples": (">=", 1),
    "loop.top_k": (">=", 1),
    "loop.min_score": ("in", 0, 1),
    "loop.ratio_test": ("oc", 0, 1),
    "loop.max_hamming": ("in", 0, 256),
    "loop.stereo_max_row_px": _NONNEG,
    "loop.stereo_min_disparity_px": _NONNEG,
    "loop.pnp_threshold_px": _POS,
    "loop.pnp_iterations": (">=", 1),
    "loop.min_inlier_ratio": ("in", 0, 1),
    "loop.max_rms_px": _POS,
    "loop.max_translation_m": _NONNEG,
    "loop.max_translation_baselines": _NONNEG,
    "loop.edges_per_query": (">=", 1),
    "loop.pixel_sigma_px": _POS,
    "loop.disparity_sigma_px": _POS,
    "loop.covariance_scale": _POS,
    "loop.bidirectional_probability": ("oi", 0, 1),
    "loop.bidirectional_min_rot_deg": _NONNEG,
    "loop.bidirectional_min_trans_m": _NONNEG,
    "loop.temporal_window": _NONNEG,
    "loop.temporal_min_support": _NONNEG,
    "loop.consistency_probability": ("oi", 0, 1),
    "loop.pcm_max_candidates": (">=", 1),
    "loop.evidence_probability": ("oi", 0, 1),
    "loop.evidence_window": (">=", 1),
    "loop.evidence_conflict_window": _NONNEG,
    "loop.evidence_ratio": _NONNEG,
    "loop.odometry_trans_drift": _NONNEG,
    "loop.odometry_rot_drift_deg_per_m": _NONNEG,
    "loop.odometry_rot_drift_frac": _NONNEG,
    "loop.odometry_trans_bias_per_m": _NONNEG,
    "loop.odometry_rot_bias_rad_per_s": _NONNEG,
    "loop.odometry_sigma_rot_deg": _POS,
    "loop.odometry_sigma_trans_m": _POS,
    "loop.robust_probability": ("oi", 0, 1),
    "loop.gnc_max_iterations": (">=", 1),
    "loop.gnc_mu_step": (">", 1),
    "loop.eval_max_rot_deg": _POS,
    "loop.eval_max_trans_m": _NONNEG,
    "loop.eval_revisit_radius_m": _NONNEG,
    "loop.eval_revisit_angle_deg": ("oc", 0, 180),
    "eval.rpe_delta_frames": (">=", 1),
    "eval.max_time_diff_s": _NONNEG,
    "sim.width_px": _NONNEG,
    "sim.height_px": _NONNEG,
    "sim.intrinsics": _POS,
    "sim.baseline_m": _NONNEG,
    "sim.camera_rate_hz": _NONNEG,
    "sim.imu_rate_hz": _POS,
    "sim.duration_s": _NONNEG,
    "sim.start_s": _NONNEG,
    "sim.imu_noise_scale": _NONNEG,
    "sim.bias0_gyro_sigma": _NONNEG,
    "sim.bias0_acc_sigma": _NONNEG,
    "sim.knot_spacing_s": _NONNEG,
    "sim.spline_smoothing": _NONNEG,
    "sim.clutter": _NONNEG,
    "sim.exposure_change": _NONNEG,
    "sim.image_noise_dn": _NONNEG,
    "sim.motion_blur_samples": (">=", 1),
    "sim.exposure_time_s": _NONNEG,
    "sim.supersample": (">=", 1),
    "sim.aliasing_period_m": _NONNEG,
    "loop.threads": (">=", 1),
    "loop.beside_vo_nice": ("in", 0, 19),
    "loop.max_error_probability": ("oi", 0, 1),
    "loop.max_error_rot_deg": _POS,
    "loop.max_error_trans_m": _NONNEG,
    "loop.network_probability": ("oi", 0, 1),
    "loop.network_motion_factor": _POS,
    "loop.network_max_rms_px": _POS,
    "sim.gap.exposure_walk": _NONNEG,
    "sim.gap.exposure_walk_tau_s": _POS,
    "sim.gap.exposure_jump_hz": _NONNEG,
    "sim.gap.exposure_jump_sigma": _NONNEG,
    "sim.gap.exposure_lag_s": _NONNEG,
    "sim.gap.stereo_gain_mismatch": (">", -1),
    "sim.gap.vignetting": ("in", 0, 1),
    "sim.gap.vignetting_centre_px": _NONNEG,
    "sim.gap.gamma": _POS,
    "sim.gap.response_s_curve": _NONNEG,
    "sim.gap.black_level_dn": ("finite",),
    "sim.gap.shot_noise_dn": _NONNEG,
    "sim.gap.read_noise_dn": _NONNEG,
    "sim.gap.prnu": _NONNEG,
    "sim.gap.blur_exposure_s": _NONNEG,
    "sim.gap.blur_max_samples": (">=", 1),
    "sim.gap.distortion_k1": ("finite",),
    "sim.gap.distortion_k2": ("finite",),
    "sim.gap.distortion_p1": ("finite",),
    "sim.gap.distortion_p2": ("finite",),
    "sim.gap.focal_error": (">", -1),
    "sim.gap.principal_point_error_px": _NONNEG,
    "sim.gap.rectification_error_deg": _NONNEG,
    "sim.gap.texture_mix": ("in", 0, 1),
    "sim.gap.texture_beta": _NONNEG,
    "sim.gap.texture_contrast": _NONNEG,
    "sim.gap.texture_scale": _POS,
    "sim.gap.light_ambient": ("in", 0, 1),
    "sim.gap.light_tilt_deg": ("finite",),
    "sim.gap.gyro_scale_sigma": _NONNEG,
    "sim.gap.acc_scale_sigma": _NONNEG,
    "sim.gap.gyro_misalignment_rad": _NONNEG,
    "sim.gap.acc_misalignment_rad": _NONNEG,
    "sim.gap.imu_bias0_scale": _NONNEG,
    "sim.gap.imu_bias_walk_scale": _NONNEG,
    "sim.gap.imu_time_offset_s": ("finite",),
}
_RULE_TEXT = {
    ">": "> {0:g}",
    ">=": ">= {0:g}",
    "in": "in [{0:g}, {1:g}]",
    "oi": "in ({0:g}, {1:g})",
    "oc": "in ({0:g}, {1:g}]",
    "finite": "a finite number",
}


def _in_range(x: float, rule: tuple) -> bool:
    op, *b = rule
    return {
        ">": lambda: x > b[0],
        ">=": lambda: x >= b[0],
        "in": lambda: b[0] <= x <= b[1],
        "oi": lambda: b[0] < x < b[1],
        "oc": lambda: b[0] < x <= b[1],
        "finite": lambda: math.isfinite(x),
    }[op]()


def validate(cfg: "Config", origin: str = "the config") -> "Config":
    """Check every numeric value against RANGES and the cross-field rules; one IslamError line naming
    the key, its value and the allowed range. Called by load_config, so before any work."""
    import math

    flat = {k: v for k, v in _flatten(to_dict(cfg)).items()}
    for key, rule in RANGES.items():
        if key not in flat:
            continue
        values = flat[key] if isinstance(flat[key], list) else [flat[key]]
        for value in values:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            if not math.isfinite(value) or not _in_range(value, rule):
                raise IslamError(f"{origin}: '{key}' must be {_RULE_TEXT[rule[0]].format(*rule[1:])}, got {value!r}")
    sc = cfg.frontend.scale
    if sc.canny_low > sc.canny_high:
        raise IslamError(
            f"{origin}: 'frontend.scale.canny_low' ({sc.canny_low}) must not exceed "
            f"'frontend.scale.canny_high' ({sc.canny_high})"
        )
    if cfg.sim.intrinsics and len(cfg.sim.intrinsics) != 4:
        raise IslamError(
            f"{origin}: 'sim.intrinsics' must be [fx, fy, cx, cy] (4 numbers), got {list(cfg.sim.intrinsics)}"
        )
    if cfg.sim.supersample % 2 == 0:
        raise IslamError(f"{origin}: 'sim.supersample' must be odd (1, 3, 5, ...), got {cfg.sim.supersample}")
    if cfg.data.duration_s and cfg.data.max_frames:
        raise IslamError(f"{origin}: give 'data.duration_s' or 'data.max_frames', not both")
    return cfg


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _resolve_source(source: str | Path) -> Path:
    path = Path(source)
    if path.suffix in (".yaml", ".yml") or path.exists():
        if not path.is_file():
            raise IslamError(f"config file {path} does not exist; give a preset ({', '.join(PRESETS)}) or a YAML path")
        return path
    preset = presets_dir() / f"{source}.yaml"
    if not preset.is_file():
        raise IslamError(f"unknown config preset '{source}'; choose one of {', '.join(PRESETS)} or give a YAML path")
    return preset


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        where = f" line {line + 1}" if line is not None else ""
        raise IslamError(f"{path}{where}: not valid YAML; fix the syntax") from None
    if not isinstance(data, dict):
        raise IslamError(f"{path}: a config must be a mapping of sections, got {type(data).__name__}")
    return data


def _parse_scalar(text: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def _set_dotted(target: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    for part in parts[:-1]:
        target = target.setdefault(part, {})
    target[parts[-1]] = value


def merge(cfg: Any, data: Mapping[str, Any], origin: str, prefix: str = "") -> Any:
    """Return a copy of dataclass `cfg` with `data` applied; strict about keys and types."""
    if not isinstance(data, Mapping):
        raise IslamError(f"{origin}: '{prefix.rstrip('.')}' must be a mapping")
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    hints = typing.get_type_hints(type(cfg))
    changes: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if key not in fields:
            if name in MOVED_KEYS:
                raise IslamError(f"{origin}: config key '{name}' is now '{MOVED_KEYS[name]}'; rename it there")
            close = ", ".join(sorted(fields))
            raise IslamError(f"{origin}: unknown config key '{name}'; valid keys here: {close}")
        current = getattr(cfg, key)
        if dataclasses.is_dataclass(current):
            changes[key] = merge(current, value, origin, prefix=f"{name}.")
        else:
            changes[key] = _coerce(value, hints[key], name, origin)
    return dataclasses.replace(cfg, **changes)


def _coerce(value: Any, hint: Any, name: str, origin: str) -> Any:
    """Check `value` against the field type; ints are accepted for floats, nothing else is cast."""
    origin_type = typing.get_origin(hint)
    if origin_type is Literal:
        choices = typing.get_args(hint)
        if value not in choices:
            raise IslamError(f"{origin}: '{name}' must be one of {', '.join(map(str, choices))}, got {value!r}")
        return value
    if origin_type in (tuple,):
        if not isinstance(value, (list, tuple)):
            raise IslamError(f"{origin}: '{name}' must be a list, got {value!r}")
        args = typing.get_args(hint)
        item = args[0] if args else Any
        return tuple(_coerce(v, item, name, origin) for v in value)
    if origin_type in (typing.Union, types.UnionType):
        for arg in typing.get_args(hint):
            try:
                return _coerce(value, arg, name, origin)
            except IslamError:
                continue
        raise IslamError(f"{origin}: '{name}' has the wrong type: {value!r}")
    if hint is Any:
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise IslamError(f"{origin}: '{name}' must be true or false, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, str):
            # YAML 1.1 reads '3e-4' (no dot) as a string; accept what Python reads as a number
            try:
                return float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise IslamError(f"{origin}: '{name}' must be a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise IslamError(f"{origin}: '{name}' must be an integer, got {value!r}")
        return value
    if hint is str:
        if value is None:
            return ""
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise IslamError(f"{origin}: '{name}' must be a string, got {value!r}")
        return str(value)
    if type(hint) is type and isinstance(value, hint):
        return value
    raise IslamError(f"{origin}: '{name}' has the wrong type: {value!r}")


def to_dict(cfg: Any) -> dict[str, Any]:
    """The config as plain nested dicts (tuples become lists)."""

    def convert(v: Any) -> Any:
        if isinstance(v, tuple):
            return [convert(x) for x in v]
        return v

    return {
        k: (to_dict(v) if dataclasses.is_dataclass(v) else convert(v))
        for k, v in ((f.name, getattr(cfg, f.name)) for f in dataclasses.fields(cfg))
    }


def to_yaml(cfg: Config) -> str:
    """The resolved config as YAML, loadable by `load_config`."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def write_config(cfg: Config, out_dir: str | Path) -> Path:
    """Write the resolved config to OUT/config.yaml atomically."""
    from islam_gtsam.io_utils import write_text_atomic

    return write_text_atomic(Path(out_dir) / "config.yaml", to_yaml(cfg))


def field_help(cfg_type: type = Config, prefix: str = "") -> list[tuple[str, str, str]]:
    """(dotted key, default, help) for every leaf field, for `islam-gtsam config`."""
    rows: list[tuple[str, str, str]] = []
    instance = cfg_type()
    for f in dataclasses.fields(cfg_type):
        value = getattr(instance, f.name)
        if dataclasses.is_dataclass(value):
            rows += field_help(type(value), prefix=f"{prefix}{f.name}.")
        else:
            rows.append((f"{prefix}{f.name}", repr(value), f.metadata.get("help", "")))
    return rows
