# EuRoC MAV (ASL layout). PVGO weights = 1/sigma in SI units, derived in docs/fusion.md
# (benchmarks/fusion_weights.py --derive euroc): each sigma = white noise + a systematic error per frame pair
# accumulated over a 30 s horizon. VO: rotation and translation sigmas each fitted to the VO's residuals on the
# quick-tier EuRoC renders MH_01 and V1_02; IMU: the ADIS16448 densities at 20 Hz and the real EuRoC biases
# (ground-truth csvs), kept for imu_bias estimate as well (docs/fusion.md).
# The authors' values: configs/euroc_paper.yaml.
data:
  format: euroc
backend:
  w_vo: 63.7  # pooled VO sigma 0.0157 (rad and m per frame pair; used only where the next two are unset)
  w_vo_rot: 156.5  # VO rotation sigma 6.4e-3 rad per pair
  w_vo_trans: 47.1  # VO translation sigma 0.0212 m per pair
  w_dv: 8.75  # dv sigma 0.114 m/s
  w_imu_rot: 17.8  # gyro sigma 0.056 rad
  w_tv: 350.0  # txv sigma 2.9e-3 m
