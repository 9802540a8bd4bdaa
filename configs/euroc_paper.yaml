# EuRoC MAV with the authors' PVGO weights (VO, dv, IMU-rot, txv) from their EuRoC scripts: the paper's
# setting, kept for comparison. configs/euroc.yaml is the same preset with the project's default weights.
data:
  format: euroc
backend:
  w_vo: 4.0
  w_dv: 0.1
  w_imu_rot: 2.0
  w_tv: 0.1
