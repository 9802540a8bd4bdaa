"""Pretraining of the front-end networks on simulated data (`islam-gtsam pretrain`): the pose network
on rendered pairs (posenet.py, with the pair generators of data.py) and the IMU denoiser on simulated
logs (imu.py); run.py runs both, resumably, and writes the shipped checkpoints and their report.
Its own package because it renders with islam_gtsam.sim, which imperative learning never needs."""
