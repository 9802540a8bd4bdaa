# EuRoC MAV (ASL layout): weights from the authors' EuRoC scripts (VO, dv, IMU-rot, txv).
data:
  format: euroc
backend:
  w_vo: 4.0
  w_dv: 0.1
  w_imu_rot: 2.0
  w_tv: 0.1
