"""Loop closure: ORB place recognition (bag of binary words) and stereo PnP verification.

Entry point: `detect_loops(sequence, cfg.loop, frame_ids=None) -> LoopDetection` with `.edges`
(list of backend.problem.LoopEdge, body frame, gtsam-order covariances) and `.stats`.
See docs/loop.md.
"""

from islam_gtsam.loop.detector import LoopDetection, LoopStats, detect_loops
from islam_gtsam.loop.verify import Verification

__all__ = ["detect_loops", "LoopDetection", "LoopStats", "Verification"]
