"""islam-gtsam: iSLAM (Imperative SLAM, RA-L 2024) with a GTSAM factor-graph back-end."""

__version__ = "0.1.0"

from islam_gtsam.errors import IslamError

__all__ = ["IslamError", "__version__"]
