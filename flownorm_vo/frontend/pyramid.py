"""Image pyramid of one frame, built once and shared by the tracker and the window BA.

Convention:
    Level l has size (W0 >> l, H0 >> l) and intrinsics ``f_l = f/2^l``,
    ``c_l = (c_0 + 0.5)/2^l − 0.5`` (DSO's pixel convention: pixel (0, 0) is the sample at
    integer coordinate (0, 0), so a coarse pixel sits at the centre of its 2^l block).
"""

from __future__ import annotations

import numpy as np

from flownorm_vo.geometry.camera import scale_intrinsics
from flownorm_vo.kernels import image as kimage
from flownorm_vo.kernels import image_reference as kimage_ref

MAX_PYRAMID_LEVELS = 6  # DSO's PYR_LEVELS


def pyramid_level_count(width: int, height: int, max_levels: int = MAX_PYRAMID_LEVELS) -> int:
    """DSO's level count: halve while w and h are even and w·h > 5000 (640×480 -> 4)."""
    w, h, n = int(width), int(height), 1
    while w % 2 == 0 and h % 2 == 0 and w * h > 5000 and n < max_levels:
        w //= 2
        h //= 2
        n += 1
    return n


def level_intrinsics(K: np.ndarray, level: int) -> np.ndarray:
    """Intrinsics (3,3) float64 of pyramid level ``level`` from the level-0 K: the image
    scaled by 2^-level, pixel centres kept (:func:`.camera.scale_intrinsics`)."""
    return scale_intrinsics(np.asarray(K, np.float64), (2**level, 2**level), (1, 1))


class Pyramid:
    """Per-level images of one frame: interleaved [I, dx, dy], |∇I|² and intrinsics.

    Attributes:
        images: list of (H_l, W_l) float32 intensities.
        img3: list of (H_l, W_l, 3) float32 ``[I, dI/dx, dI/dy]`` (C-contiguous).
        grad_sq: list of (H_l, W_l) float32 squared gradient magnitudes.
        K: list of (3,3) float64 intrinsics ``K_l``.
    """

    def __init__(
        self,
        image: np.ndarray,
        K: np.ndarray,
        n_levels: int | None = None,
        impl: str = "numba",
    ) -> None:
        """Build from a (H, W) float32 irradiance image and its (3,3) pinhole K.

        ``n_levels=None`` uses :func:`pyramid_level_count`; ``impl="numpy"`` runs the
        reference twins (for tests and benchmarks).
        """
        img = np.asarray(image)
        if img.ndim != 2 or img.shape[0] < 8 or img.shape[1] < 8:
            raise ValueError(f"Pyramid needs a (H, W) image of at least 8×8, got {img.shape}")
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must be (3, 3), got {K.shape}")
        if impl not in ("numba", "numpy"):
            raise ValueError(f"impl must be 'numba' or 'numpy', got {impl!r}")
        h, w = img.shape
        max_levels = pyramid_level_count(w, h)
        if n_levels is None:
            n_levels = max_levels
        if not 1 <= n_levels <= max_levels:
            raise ValueError(f"n_levels must be in 1..{max_levels} for {w}×{h}, got {n_levels}")
        down = kimage.downsample_mean2x2 if impl == "numba" else kimage_ref.downsample_mean2x2
        make = kimage.level_image if impl == "numba" else kimage_ref.level_image
        self.width = w
        self.height = h
        self.n_levels = n_levels
        self.images: list[np.ndarray] = [np.ascontiguousarray(img, dtype=np.float32)]
        for _ in range(1, n_levels):
            self.images.append(down(self.images[-1]))
        self.img3: list[np.ndarray] = []
        self.grad_sq: list[np.ndarray] = []
        for im in self.images:
            i3, g2 = make(im)
            self.img3.append(i3)
            self.grad_sq.append(g2)
        self.K: list[np.ndarray] = [level_intrinsics(K, lvl) for lvl in range(n_levels)]

    def size(self, level: int) -> tuple[int, int]:
        """(W_l, H_l) of a level."""
        h, w = self.images[level].shape
        return w, h

    def cam(self, level: int) -> np.ndarray:
        """(4,) float64 ``(fx, fy, cx, cy)`` of a level, the form the kernels take."""
        K = self.K[level]
        return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
