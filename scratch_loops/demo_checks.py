import sys, numpy as np, logging, time
logging.basicConfig(level=logging.INFO)
from islam_gtsam.data.detect import open_sequence
from islam_gtsam.demo import demo_config
from islam_gtsam.loop import detect_loops
from islam_gtsam.loop.odometry import Odometry
from islam_gtsam.geometry.lie import invert_se3, se3_exp
cfg = demo_config(None, {"loop.enabled": True})
seq = open_sequence(sys.argv[1], cfg.data)
gt = seq.groundtruth_at_frames()
T = gt.T_world_body
rng = np.random.default_rng(0)
mot = np.stack([invert_se3(T[k]) @ T[k+1] @ se3_exp(np.r_[rng.normal(0,0.003,3), rng.normal(0,0.005,3)]) for k in range(len(T)-1)])
odo = Odometry(mot, None, cfg.loop)
t=time.time(); det = detect_loops(seq, cfg.loop, odometry=odo); print("s", time.time()-t)
for c in det.candidates:
    if c.verification is None or c.verification.T_bm_bq is None: continue
    Tt = invert_se3(T[c.match]) @ T[c.query]; E = invert_se3(Tt) @ c.verification.T_bm_bq
    print(c.match, c.query, c.rejected_by or "ACCEPTED", "d2=%s"%c.odometry_d2, "err t %.3f"%np.linalg.norm(E[:3,3]), c.temporal_support)
print(det.stats)
