# KITTI odometry / raw. PVGO weights = 1/sigma in SI units, derived in docs/fusion.md
# (benchmarks/fusion_weights.py --derive kitti): each sigma = white noise + a systematic error per frame pair
# accumulated over a 30 s horizon. VO: rotation and translation sigmas each fitted to the VO's residuals on a
# KITTI 00 render (frames 2330-3430: in neither the quick nor the held-out tier); IMU: the OXTS densities below
# at 10 Hz and the simulator's bias prior (no real KITTI bias is at hand), kept for imu_bias estimate as well
# (docs/fusion.md: why not the tighter estimate-mode derivation). The authors' values: configs/kitti_paper.yaml.
data:
  format: auto
  # KITTI's 1241 x 376 (aspect 3.3) shrunk by 0.516 on both sides; frames smaller than this are never upsampled
  image_width_px: 640
  image_height_px: 192
backend:
  w_vo: 42.9  # pooled VO sigma 0.0233 (rad and m per frame pair; used only where the next two are unset)
  w_vo_rot: 735.0  # VO rotation sigma 1.36e-3 rad per pair: white 1.23e-3, systematic 3.4e-5
  w_vo_trans: 30.4  # VO translation sigma 0.0329 m per pair: white 0.0236, systematic 1.3e-3
  w_dv: 11.5  # dv sigma 0.087 m/s
  w_imu_rot: 115.0  # gyro sigma 8.7e-3 rad
  w_tv: 231.0  # txv sigma 4.3e-3 m
frontend:
  # KITTI frames resized to 640 x 192 have 43 % of 640 x 448's pixels: flow at the full working size
  # (measured on KITTI 06 12->13 with the shipped pose net: step -0.6 %, against -5.2 % at half size)
  flow_compute_scale: 1
  # KITTI's OXTS noise as gtsam ships it (KittiEquivBiasedImu_metadata.txt)
  gyro_noise_density: 1.75e-4
  accel_noise_density: 1.0e-2
loop:
  min_frame_gap: 100
