# TartanAir: weights from the authors' TartanAir scripts (VO, dv, IMU-rot, txv).
data:
  format: tartanair
  # the authors' TartanAir layout has one IMU sample per frame (10 Hz)
  max_imu_gap_s: 0.11
backend:
  w_vo: 1.5
  w_dv: 0.125
  w_imu_rot: 1.6875
  w_tv: 0.025
