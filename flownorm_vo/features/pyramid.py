"""Feature pyramid of one frame: per-level interleaved [F_c, dF_c/dx, dF_c/dy] for the aligner.

Built from any :class:`~flownorm_vo.features.base.FeatureExtractor` on top of the frame's image
:class:`~flownorm_vo.frontend.pyramid.Pyramid`, whose geometry it shares (level sizes and the
intrinsics ``level_intrinsics(K, l)``); the image pyramid stays reachable as ``image`` for
point selection and the geometric keyframe indicators.

Convention:
    DSO's pixel convention; a level is a C-contiguous (H_l, W_l, C, 3) float32 array indexed
    ``[y, x, c, j]`` with j = 0 the feature, 1 its x-gradient, 2 its y-gradient (central
    differences, zero on the one-pixel border, as the image pyramid).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from flownorm_vo.features.base import FeatureExtractor, check_levels
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.kernels import featuremetric as kfm
from flownorm_vo.kernels import featuremetric_reference as kfm_ref


class FeaturePyramid:
    """Per-level feature maps of one frame with their gradients and intrinsics.

    Attributes:
        image: the frame's image :class:`Pyramid` (same levels).
        features: list of (H_l, W_l, C) float32 feature maps.
        fimg: list of (H_l, W_l, C, 3) float32 ``[F, dF/dx, dF/dy]`` (C-contiguous).
        K: list of (3,3) float64 level intrinsics (those of ``image``).
        channels: C; extractor_name: the extractor's ``name``.
    """

    def __init__(self, image: Pyramid, extractor: FeatureExtractor,
                 impl: str = "numba") -> None:
        """Extract features for every level of ``image`` (``impl="numpy"``: the twins)."""
        if impl not in ("numba", "numpy"):
            raise ValueError(f"impl must be 'numba' or 'numpy', got {impl!r}")
        feats = extractor.extract(image.images[0], image.n_levels)
        if len(feats) != image.n_levels:
            raise ValueError(f"extractor {extractor.name!r} returned {len(feats)} levels, "
                             f"expected {image.n_levels}")
        check_levels(feats, (image.height, image.width), extractor.channels)
        make = kfm.feature_level if impl == "numba" else kfm_ref.feature_level
        self.image = image
        self.features: list[np.ndarray] = feats
        self.fimg: list[np.ndarray] = [np.ascontiguousarray(make(f)) for f in feats]
        self.K: list[np.ndarray] = image.K
        self.channels = int(extractor.channels)
        self.extractor_name = str(extractor.name)

    @classmethod
    def from_image(cls, image: np.ndarray, K: np.ndarray, extractor: FeatureExtractor,
                   n_levels: int | None = None, impl: str = "numba") -> FeaturePyramid:
        """Build the image pyramid of a (H, W) float32 image with (3,3) K, then its features."""
        return cls(Pyramid(image, K, n_levels, impl=impl), extractor, impl=impl)

    @property
    def n_levels(self) -> int:
        """Number of levels (those of the image pyramid)."""
        return self.image.n_levels

    @property
    def width(self) -> int:
        """Level-0 width W0."""
        return self.image.width

    @property
    def height(self) -> int:
        """Level-0 height H0."""
        return self.image.height

    def size(self, level: int) -> tuple[int, int]:
        """(W_l, H_l) of a level."""
        return self.image.size(level)

    def cam(self, level: int) -> np.ndarray:
        """(4,) float64 ``(fx, fy, cx, cy)`` of a level, the form the kernels take."""
        return self.image.cam(level)


class FeaturePyramidCache:
    """Feature pyramids by frame index, each computed once; the newest ``keep`` are kept so
    the keyframe a tracked frame becomes finds its features (thread-safe: the tracking and
    the mapping thread both ask)."""

    def __init__(self, extractor: FeatureExtractor, keep: int = 2) -> None:
        self.extractor = extractor
        self.keep = int(keep)
        self._pyramids: dict[int, FeaturePyramid] = {}
        self._lock = threading.Lock()

    def get(self, index: int, pyr: Pyramid,
            timings: dict[str, float] | None = None) -> FeaturePyramid:
        """The feature pyramid of frame ``index`` (image pyramid ``pyr``); a new one's
        extraction time goes to ``timings["features"]`` (ms)."""
        with self._lock:
            fp = self._pyramids.get(index)
        if fp is None:
            t0 = time.perf_counter()
            fp = FeaturePyramid(pyr, self.extractor)
            if timings is not None:
                timings["features"] = (time.perf_counter() - t0) * 1e3
            with self._lock:
                self._pyramids[index] = fp
                for old in sorted(self._pyramids)[:-self.keep]:
                    del self._pyramids[old]
        return fp
