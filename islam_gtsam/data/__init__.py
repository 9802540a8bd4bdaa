"""Sequence readers (EuRoC ASL, KITTI odometry and raw, TartanAir) -> `Sequence`; writers."""

from islam_gtsam.data.sequence import GroundTruth, ImuSamples, PinholeCamera, Sequence

__all__ = ["GroundTruth", "ImuSamples", "PinholeCamera", "Sequence"]
