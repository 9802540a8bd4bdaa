# EuRoC MAV (ASL layout). PVGO weights = 1/sigma in SI units, derived in docs/fusion.md
# (benchmarks/fusion_weights.py --derive euroc, for backend.imu_bias estimate): each sigma = the white part of a
# constraint's residuals at the ground truth + their systematic part per frame pair accumulated over a 30 s
# horizon, measured on the quick-tier EuRoC renders MH_01 and V1_02 (real IMU); the IMU terms after the graph's
# own bias states took what they can. C_VO sits in a Cauchy kernel (the VO's per-pair errors are heavy-tailed),
# so its sigmas are the inliers' (--vo-statistics robust: MAD white part, median systematic part).
# The authors' values: configs/euroc_paper.yaml.
data:
  format: euroc
backend:
  w_vo: 139.4  # pooled VO sigma 7.2e-3 (rad and m per frame pair; used only where the next two are unset)
  w_vo_rot: 332.8  # VO rotation sigma 3.0e-3 rad per pair: MAD white 4.6e-4, median systematic 1.2e-4
  w_vo_trans: 103.2  # VO translation sigma 9.7e-3 m per pair: MAD white 1.3e-3, median systematic 3.9e-4
  vo_robust: cauchy  # a VO outlier pair (flow / pose failure) is bridged by the IMU (docs/fusion.md)
  vo_robust_k: 1.0
  w_dv: 65.0  # dv sigma 0.0154 m/s (after the bias states)
  w_imu_rot: 2895.0  # gyro sigma 3.5e-4 rad (after the bias states)
  w_tv: 2837.0  # txv sigma 3.5e-4 m (after the bias states)
