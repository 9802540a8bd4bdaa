import numpy as np, sys
import islam_gtsam.loop.verify as V
from islam_gtsam.loop import detect_loops
from islam_gtsam.loop.synthetic import revisit_sequence, rotation_error_deg
from islam_gtsam.config import LoopConfig
CFG = LoopConfig(min_frame_gap=16, vocabulary_words=200, vocabulary_samples=8000)
rs = revisit_sequence(laps=1.45, period_s=8.0, rate_hz=4.0)
for name in ["analytic", "numeric"]:
    if name == "numeric":
        V._residuals_and_jacobian = V._numerical_jacobian
    det = detect_loops(rs.sequence, CFG)
    errs = sorted([(rotation_error_deg(rs.relative_pose(e.i, e.j), e.T_bi_bj), e.i, e.j) for e in det.edges], reverse=True)[:4]
    print(name, len(det.edges), [(round(a,2),i,j) for a,i,j in errs])
