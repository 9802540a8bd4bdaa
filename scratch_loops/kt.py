import numpy as np, dataclasses, sys
sys.path.insert(0, "tests/loop")
import test_consistency as tc
from islam_gtsam.loop.odometry import Odometry
from islam_gtsam.loop.detector import LoopStats, check_candidates
from islam_gtsam.geometry.lie import invert_se3, make_se3, se3_exp
from islam_gtsam.backend.synthetic import read_kitti_groundtruth
T = read_kitti_groundtruth("/work/shared/data/kitti/poses/00.txt", "/work/shared/data/kitti/poses/00_times.txt").T_world_body[:1700]
rng = np.random.default_rng(12345)
odo = Odometry(tc._drifting_odometry(T, rng), None, tc.CFG)
print("odo drift at 1600 vs truth", np.linalg.norm(odo.T_world[1600,:3,3]-T[1600,:3,3]), odo.segment(100,1600).var_trans**.5)
pairs = tc._revisits(T); cands=[]
for m,q in pairs:
    cands.append(tc._candidate(m,q, invert_se3(T[m])@T[q]))
n=len(cands)
for m,q in pairs[5:15]:
    cands.append(tc._candidate(m+1,q+1, make_se3(np.eye(3),[12.,0,0])@invert_se3(T[m])@T[q], inliers=150))
check_candidates(cands, np.arange(len(T)), dataclasses.replace(tc.CFG, temporal_min_support=0), odo, LoopStats())
for c in cands: print(c.match, c.query, c.rejected_by, "%.1f"%c.odometry_d2, c.pcm_consistent)
