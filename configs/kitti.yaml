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
  w_dv: 102.0  # dv sigma 9.8e-3 m/s (after the bias states)
  w_imu_rot: 10570.0  # gyro sigma 9.5e-5 rad (after the bias states)
  w_tv: 2108.0  # txv sigma 4.7e-4 m (after the bias states)
frontend:
  vo:
    # KITTI frames resized to 640 x 192 have 43 % of 640 x 448's pixels: flow at the full working size
    # (measured on KITTI 06 12->13 with the shipped pose net: step -0.6 %, against -5.2 % at half size)
    flow_compute_scale: 1
  imu:
    # KITTI's OXTS noise as gtsam ships it (KittiEquivBiasedImu_metadata.txt)
    gyro_noise_density: 1.75e-4
    accel_noise_density: 1.0e-2
loop:
  min_frame_gap: 100
