# TartanAir: weights from the authors' TartanAir scripts (VO, dv, IMU-rot, txv).
data:
  format: tartanair
backend:
  w_vo: 1.5
  w_dv: 0.125
  w_imu_rot: 1.6875
  w_tv: 0.025
