import sys, numpy as np, logging
from islam_gtsam.config import load_config
from islam_gtsam.data.detect import open_sequence
from islam_gtsam.loop import detect_loops
from islam_gtsam.geometry.lie import invert_se3
from islam_gtsam.demo import demo_config
path = sys.argv[1]
cfg = demo_config(None, {"loop.enabled": True})
seq = open_sequence(path, cfg.data)
print(len(seq), seq.camera, seq.baseline_m)
gt = seq.groundtruth_at_frames()
det = detect_loops(seq, cfg.loop)
for e in det.edges:
    T = invert_se3(gt.T_world_body[e.i]) @ gt.T_world_body[e.j]
    E = invert_se3(T) @ e.T_bi_bj
    ang = np.degrees(np.arccos(np.clip((np.trace(E[:3,:3])-1)/2,-1,1)))
    print(e.i, e.j, "|t| est %.3f true %.3f  err t %.3f m rot %.2f deg" % (np.linalg.norm(e.T_bi_bj[:3,3]), np.linalg.norm(T[:3,3]), np.linalg.norm(E[:3,3]), ang))
print("T_body_cam0", seq.T_body_cam0)
from islam_gtsam.loop.verify import camera_relative_pose
for e in det.edges[:4]:
    Tc_true = invert_se3(gt.T_world_body[e.j] @ seq.T_body_cam0) @ (gt.T_world_body[e.i] @ seq.T_body_cam0)  # T_cq_cm
    Tc_est = camera_relative_pose(e.T_bi_bj, seq.T_body_cam0)
    print(e.i, e.j, "t_true", Tc_true[:3,3].round(3), "t_est", Tc_est[:3,3].round(3))
