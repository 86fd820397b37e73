"""Front end: frame pyramid, coarse two-frame tracker (and, from other modules, initialisation,
point selection and keyframe logic)."""

from flownorm_vo.frontend.pyramid import Pyramid, level_intrinsics, pyramid_level_count
from flownorm_vo.frontend.tracker import CoarseTracker, TrackerConfig, TrackResult

__all__ = [
    "CoarseTracker",
    "Pyramid",
    "TrackResult",
    "TrackerConfig",
    "level_intrinsics",
    "pyramid_level_count",
]
