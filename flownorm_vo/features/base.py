"""The interface every feature extractor of the feature-metric aligner implements.

A feature extractor turns one frame into a pyramid of C-channel feature maps with the
geometry of the image :class:`~flownorm_vo.frontend.pyramid.Pyramid`: level l has size
(H0 >> l, W0 >> l) and the intrinsics ``level_intrinsics(K, l)`` (DSO's pixel convention),
so a point's projection is the same on the image and on the feature pyramid.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


class FeatureExtractor(ABC):
    """Image (H, W) float32 irradiance 0..255 -> per-level (H_l, W_l, C) float32 features."""

    #: number of channels C of every level
    channels: int
    #: short name written into run summaries and benchmark rows
    name: str

    @abstractmethod
    def extract(self, image: np.ndarray, n_levels: int) -> list[np.ndarray]:
        """Feature maps of ``image`` for levels 0..n_levels-1.

        ``image`` is (H, W) float32 with H and W divisible by 2^(n_levels-1). Level l is a
        C-contiguous (H >> l, W >> l, C) float32 array. Features should be of order one per
        channel (the aligner's Huber threshold is given in feature units).
        """


def check_levels(levels: list[np.ndarray], image_shape: tuple[int, int], channels: int) -> None:
    """Raise ValueError unless ``levels`` has the shapes ``FeatureExtractor.extract`` promises."""
    h, w = image_shape
    for lvl, f in enumerate(levels):
        want = (h >> lvl, w >> lvl, channels)
        if f.shape != want or f.dtype != np.float32 or not f.flags.c_contiguous:
            raise ValueError(f"feature level {lvl}: expected C-contiguous float32 {want}, "
                             f"got {f.dtype} {f.shape}")
