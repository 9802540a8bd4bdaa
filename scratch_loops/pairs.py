import sys, numpy as np
from islam_gtsam.data.detect import open_sequence
from islam_gtsam.demo import demo_config
from islam_gtsam.loop.detector import extract_features, LoopStats
from islam_gtsam.loop.verify import verify_pair, camera_relative_pose
from islam_gtsam.geometry.lie import invert_se3
cfg = demo_config(None, {"loop.enabled": True})
seq = open_sequence(sys.argv[1], cfg.data)
gt = seq.groundtruth_at_frames()
pairs = [(0,1),(0,3),(0,6),(10,12),(10,16),(30,33),(7,60)]
ids = sorted({a for p in pairs for a in p})
feats = dict(zip(ids, extract_features(seq, np.array(ids), cfg.loop, LoopStats())))
for m,q in pairs:
    v = verify_pair(m,q,feats[m],feats[q],seq.camera.K,seq.T_body_cam0,cfg.loop,seq.baseline_m)
    Tc_true = invert_se3(gt.T_world_body[q] @ seq.T_body_cam0) @ (gt.T_world_body[m] @ seq.T_body_cam0)
    if v.accepted:
        Tc = camera_relative_pose(v.T_bm_bq, seq.T_body_cam0)
        print(m,q,v.inliers,"true",Tc_true[:3,3].round(3),"est",Tc[:3,3].round(3))
    else: print(m,q,v.reason)
