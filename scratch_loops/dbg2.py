import numpy as np, dataclasses
from islam_gtsam.loop import detect_loops
from islam_gtsam.loop.synthetic import revisit_sequence, rotation_error_deg
from islam_gtsam.loop.odometry import Odometry
from islam_gtsam.geometry.lie import invert_se3, se3_exp
from islam_gtsam.config import LoopConfig
CFG = LoopConfig(min_frame_gap=16, vocabulary_words=200, vocabulary_samples=8000)
rs = revisit_sequence(laps=1.45, period_s=8.0, rate_hz=4.0)
T = rs.T_world_body; rng = np.random.default_rng(0)
for drift in [0.0, 1.0]:
    bias = se3_exp(np.array([0.0, 0.0, np.radians(drift), 0.0, 0.0, 0.0]))
    mot = np.stack([invert_se3(T[k]) @ T[k+1] @ se3_exp(np.r_[rng.normal(0,0.003,3), rng.normal(0,0.01,3)]) @ bias for k in range(len(T)-1)])
    det = detect_loops(rs.sequence, CFG, odometry=Odometry(mot, None, CFG))
    errs = sorted([(rotation_error_deg(rs.relative_pose(e.i, e.j), e.T_bi_bj), e.i, e.j) for e in det.edges], reverse=True)[:3]
    print(drift, len(det.edges), [(round(a,2),i,j) for a,i,j in errs], det.stats.rejected_by)
    for c in det.candidates:
        if (c.match, c.query) in [(0,29),(0,30)]: print(c.match, c.query, c.rejected_by, c.odometry_d2, c.pcm_consistent)
for e in det.edges:
    s = np.sqrt(np.diag(e.covariance)); err = rotation_error_deg(rs.relative_pose(e.i, e.j), e.T_bi_bj)
    tr = np.linalg.norm(rs.relative_pose(e.i, e.j)[:3,3]-e.T_bi_bj[:3,3])
    print(e.i, e.j, "err %.2f deg %.3f m" % (err, tr), "sigma rot deg", np.degrees(s[:3]).round(2), "trans", s[3:].round(3))
