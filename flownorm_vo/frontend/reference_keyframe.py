"""The tracking reference: what the tracking thread uses of the newest keyframe.

The mapping side builds one per keyframe (a tracker holding the window's active points
projected into the keyframe, copies of its pose and brightness) and publishes it
atomically, as DSO swaps its ``coarseTracker_forNewKF``; the tracking thread reads only
this snapshot, never the window itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from flownorm_vo.frontend.tracker import CoarseTracker, TrackerConfig
from flownorm_vo.state import Keyframe

if TYPE_CHECKING:
    from flownorm_vo.features.pyramid import FeaturePyramidCache


@dataclass
class TrackingReference:
    """A consistent snapshot of the newest keyframe for tracking against it."""

    keyframe: Keyframe
    T_world_ref: np.ndarray
    affine: np.ndarray
    tracker: CoarseTracker
    frame_index: int

    @classmethod
    def build(cls, kf: Keyframe, u: np.ndarray, v: np.ndarray, idepth: np.ndarray,
              cfg: TrackerConfig, features: FeaturePyramidCache | None = None
              ) -> TrackingReference:
        """The reference of keyframe ``kf`` with the points ``(u, v, idepth)`` (level-0
        pixels of ``kf``); with ``features`` the tracker aligns feature maps instead of
        intensities."""
        if features is not None:
            from flownorm_vo.frontend.feature_tracker import FeatureTracker

            tracker: CoarseTracker = FeatureTracker(cfg)
            tracker.set_reference(features.get(kf.frame_index, kf.pyramid), u, v, idepth)
        else:
            tracker = CoarseTracker(cfg)
            tracker.set_reference(kf.pyramid, u, v, idepth)
        return cls(kf, kf.T_world_cam.copy(), kf.affine.copy(), tracker, kf.frame_index)
