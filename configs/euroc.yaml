# EuRoC MAV (ASL layout). PVGO weights = 1/sigma in SI units, derived in docs/fusion.md
# (benchmarks/fusion_weights.py --derive euroc): VO sigma fitted to the VO's residuals on the quick-tier
# EuRoC renders; IMU sigmas from the ADIS16448 densities at 20 Hz plus the real EuRoC biases
# (ground-truth csvs) as a constant error over a 30 s horizon. The authors' values: configs/euroc_paper.yaml.
data:
  format: euroc
backend:
  w_vo: 241.0  # VO sigma 4.15e-3 (rad and m per frame pair)
  w_dv: 8.75  # dv sigma 0.114 m/s
  w_imu_rot: 17.8  # gyro sigma 0.056 rad
  w_tv: 350.0  # txv sigma 2.9e-3 m
