# EuRoC MAV (ASL layout). PVGO weights = 1/sigma in SI units, derived in docs/fusion.md
# (benchmarks/fusion_weights.py --derive euroc, for backend.imu_bias estimate): each sigma = the white part of a
# constraint's residuals at the ground truth + their systematic part per frame pair accumulated over a 30 s
# horizon, measured on the quick-tier EuRoC renders MH_01 and V1_02 (real IMU); the IMU terms after the graph's
# own bias states took what they can. The authors' values: configs/euroc_paper.yaml.
data:
  format: euroc
backend:
  w_vo: 63.7  # pooled VO sigma 0.0157 (rad and m per frame pair; used only where the next two are unset)
  w_vo_rot: 156.5  # VO rotation sigma 6.4e-3 rad per pair: white 1.95e-3, systematic 2.5e-4
  w_vo_trans: 47.1  # VO translation sigma 0.0212 m per pair: white 5.5e-3, systematic 8.4e-4
  w_dv: 65.0  # dv sigma 0.0154 m/s (after the bias states)
  w_imu_rot: 2895.0  # gyro sigma 3.5e-4 rad (after the bias states)
  w_tv: 2837.0  # txv sigma 3.5e-4 m (after the bias states)
