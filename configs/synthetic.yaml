# Sequences made by `islam-gtsam synth` (EuRoC ASL layout, EuRoC-like IMU); `islam-gtsam run`
# picks this preset for them (metadata.json names the generator). `islam-gtsam demo` uses it
# with the small-image overrides of islam_gtsam/demo.py.
data:
  format: euroc
backend:
  w_vo: 4.0
  w_dv: 0.1
  w_imu_rot: 2.0
  w_tv: 0.1
learning:
  iterations: 4
