# KITTI odometry / raw with the authors' PVGO weights (VO, dv, IMU-rot, txv) from their KITTI scripts: the
# paper's setting, kept for comparison. configs/kitti.yaml is the same preset with the project's default weights.
data:
  format: auto
  # KITTI's 1241 x 376 (aspect 3.3) shrunk by 0.516 on both sides; frames smaller than this are never upsampled
  image_width_px: 640
  image_height_px: 192
backend:
  w_vo: 1.0
  w_dv: 0.1
  w_imu_rot: 10.0
  w_tv: 0.1
frontend:
  vo:
    # KITTI frames resized to 640 x 192 have 43 % of 640 x 448's pixels: flow at the full working size
    # (measured on KITTI 06 12->13 with the shipped pose net: step -0.6 %, against -5.2 % at half size)
    flow_compute_scale: 1
  imu:
    # the front-end of configs/kitti.yaml (second-order integration; the authors' weights are far too loose for it to matter)
    preintegration_scheme: midpoint
    # KITTI's OXTS noise as gtsam ships it (KittiEquivBiasedImu_metadata.txt)
    gyro_noise_density: 1.75e-4
    accel_noise_density: 1.0e-2
loop:
  min_frame_gap: 100
