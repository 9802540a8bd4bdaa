"""Front-end f_theta in torch (paper section III-B): stereo VO and the IMU module.

- flow.py, disparity.py: pluggable estimators (`estimate(img0, img1)`), OpenCV DIS and SGBM defaults.
- posenet.py: TartanVO-style pose network (flow + intrinsics layer -> so3, unit translation) and
  the camera -> body conjugation T_bk_bk+1 = T_body_cam0 T_c T_body_cam0^-1.
- scale.py: the closed-form stereo scale s* (eqs. 3-9) with an optional robust refinement.
- imu_denoiser.py: AirIMU-style denoiser (conv, GRU, MLP): corrections and noise PSDs.
- preintegration.py: batched differentiable preintegration per camera interval (gtsam-exact Euler).
- vo.py, imu.py: the glue producing PVGOProblem's per-pair arrays, with validity flags.

Conventions, choices and measured numbers: README.md in this folder. Never imports gtsam.
"""
