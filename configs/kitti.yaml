# KITTI odometry / raw. PVGO weights = 1/sigma in SI units, derived in docs/fusion.md
# (benchmarks/fusion_weights.py --derive kitti, for backend.imu_bias estimate): each sigma = the white part of a
# constraint's residuals at the ground truth + their systematic part per frame pair accumulated over a 30 s
# horizon, measured on a KITTI 00 render (frames 2330-3430: in neither the quick nor the held-out tier); the IMU
# terms after the graph's own bias states took what they can. The authors' values: configs/kitti_paper.yaml.
data:
  format: auto
  # KITTI's 1241 x 376 (aspect 3.3) shrunk by 0.516 on both sides; frames smaller than this are never upsampled
  image_width_px: 640
  image_height_px: 192
backend:
  w_vo: 42.9  # pooled VO sigma 0.0233 (rad and m per frame pair; used only where the next two are unset)
  w_vo_rot: 735.0  # VO rotation sigma 1.36e-3 rad per pair: white 1.23e-3, systematic 3.4e-5
  w_vo_trans: 30.4  # VO translation sigma 0.0329 m per pair: white 0.0236, systematic 1.3e-3
  # a VO outlier pair (KITTI 03: 36 pairs > 0.2 deg off carry 11.6 of its 16.1 deg heading error, which the gyro
  # bias state would spread over the run) is bridged by the IMU; Huber's 95 %-efficiency width (docs/fusion.md)
  vo_robust: huber
  vo_robust_k: 1.345
  # a VO outlier pair (KITTI 03: 36 pairs > 0.2 deg off carry 11.6 of its 16.1 deg heading error, which the gyro
  # bias state would spread over the run) is bridged by the IMU; Huber's 95 %-efficiency width (docs/fusion.md)
  vo_robust: huber
  vo_robust_k: 1.345
  # IMU terms with frontend.imu.preintegration_scheme midpoint (below), after the bias states; fit_biases with
  # these weights re-derives them within 3 % (a fixed point; the first iterate from the euler-era weights was
  # w_dv 1016, w_imu_rot 19110, w_tv 17590)
  w_dv: 1587.0  # dv sigma 6.3e-4 m/s: white 6.3e-4 (= the accelerometer's 2e-3 m/s^2/sqrt(Hz) over 0.1 s)
  w_imu_rot: 19190.0  # gyro sigma 5.2e-5 rad
  w_tv: 24690.0  # txv sigma 4.0e-5 m
frontend:
  vo:
    # KITTI frames resized to 640 x 192 have 43 % of 640 x 448's pixels: flow at the full working size
    # (measured on KITTI 06 12->13 with the shipped pose net: step -0.6 %, against -5.2 % at half size)
    flow_compute_scale: 1
  imu:
    # second-order (trapezoid) integration: the zero-order hold ('euler') leaves a dv error of 7.5e-3 m/s per
    # 0.1 s on a car's jerky specific force, 12x the accelerometer's noise (docs/fusion.md, branch kscale)
    preintegration_scheme: midpoint
    # KITTI's OXTS noise as gtsam ships it (KittiEquivBiasedImu_metadata.txt)
    gyro_noise_density: 1.75e-4
    accel_noise_density: 1.0e-2
loop:
  min_frame_gap: 100
