import numpy as np, dataclasses
from islam_gtsam.loop import detect_loops
from islam_gtsam.loop.synthetic import revisit_sequence
from islam_gtsam.config import LoopConfig
CFG = LoopConfig(min_frame_gap=16, vocabulary_words=200, vocabulary_samples=8000)
rs = revisit_sequence(laps=1.45, period_s=8.0, rate_hz=4.0)
cfg = dataclasses.replace(CFG, min_frame_gap=36, vocabulary_words=100, vocabulary_samples=3000)
for sup in [2, 0]:
    det = detect_loops(rs.sequence, dataclasses.replace(cfg, temporal_min_support=sup), frame_ids=np.arange(0, len(rs.sequence), 2))
    print(sup, [(e.i,e.j) for e in det.edges], det.stats.rejected_by, [(c.match,c.query,c.temporal_support) for c in det.candidates if c.verification is not None and c.verification.accepted])
