"""Image kernels of the frame pyramid: 2×2 mean downsampling, DSO gradients, bilinear sampling.

All kernels are ``@njit(cache=True, nogil=True, error_model="numpy")`` (division by zero gives
inf/NaN as in numpy instead of raising; never fastmath) over C-contiguous float32 images; the
numpy twins live in :mod:`flownorm_vo.kernels.image_reference`.

Convention:
    DSO's pixel convention: pixel (x, y) is the point sample at integer coordinate (x, y); images
    are indexed ``img[y, x]``. A level image is interleaved ``(H, W, 3)`` float32 holding
    ``[I, dI/dx, dI/dy]`` per pixel, as DSO's ``dIp`` buffers (one cache line per sample).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def downsample_mean2x2(img: np.ndarray) -> np.ndarray:
    """Mean of each 2×2 block: (H, W) float32 -> (H//2, W//2) float32.

    Coarse pixel (x, y) is the mean of fine pixels (2x..2x+1, 2y..2y+1); with DSO's per-level
    intrinsics ``c_l = (c_0 + 0.5)/2^l − 0.5`` it sits at the centre of that block.
    """
    h = img.shape[0] // 2
    w = img.shape[1] // 2
    out = np.empty((h, w), dtype=np.float32)
    for y in range(h):
        for x in range(w):
            acc = (
                np.float32(img[2 * y, 2 * x])
                + img[2 * y, 2 * x + 1]
                + img[2 * y + 1, 2 * x]
                + img[2 * y + 1, 2 * x + 1]
            )
            out[y, x] = np.float32(0.25) * acc
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def level_image(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interleaved level image and squared gradient magnitude of a (H, W) float32 image.

    Returns ``(img3 (H, W, 3) float32 = [I, dx, dy], grad_sq (H, W) float32 = dx² + dy²)``.
    Gradients are central differences ``dx = ½(I[y, x+1] − I[y, x−1])`` (likewise dy) as DSO's
    ``makeImages``; the one-pixel border gets zero gradient (DSO leaves its first/last rows
    unset and wraps columns across rows; no tracked sample ever reads the border).
    """
    h, w = img.shape
    img3 = np.zeros((h, w, 3), dtype=np.float32)
    grad_sq = np.zeros((h, w), dtype=np.float32)
    for y in range(h):
        for x in range(w):
            img3[y, x, 0] = img[y, x]
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            dx = np.float32(0.5) * (img[y, x + 1] - img[y, x - 1])
            dy = np.float32(0.5) * (img[y + 1, x] - img[y - 1, x])
            img3[y, x, 1] = dx
            img3[y, x, 2] = dy
            grad_sq[y, x] = dx * dx + dy * dy
    return img3, grad_sq


@njit(cache=True, nogil=True, error_model="numpy")
def bilinear3(img3: np.ndarray, x: float, y: float) -> tuple[float, float, float]:
    """Bilinear sample of the 3 channels [I, dx, dy] of ``img3`` at (x, y).

    Requires ``0 ≤ x < W−1`` and ``0 ≤ y < H−1`` (the caller checks bounds, as DSO's tracker
    does with its 2-3 pixel margin). Returns float64 values.
    """
    ix = math.floor(x)
    iy = math.floor(y)
    fx = x - ix
    fy = y - iy
    w00 = (1.0 - fx) * (1.0 - fy)
    w10 = fx * (1.0 - fy)
    w01 = (1.0 - fx) * fy
    w11 = fx * fy
    i0 = (
        w00 * img3[iy, ix, 0]
        + w10 * img3[iy, ix + 1, 0]
        + w01 * img3[iy + 1, ix, 0]
        + w11 * img3[iy + 1, ix + 1, 0]
    )
    i1 = (
        w00 * img3[iy, ix, 1]
        + w10 * img3[iy, ix + 1, 1]
        + w01 * img3[iy + 1, ix, 1]
        + w11 * img3[iy + 1, ix + 1, 1]
    )
    i2 = (
        w00 * img3[iy, ix, 2]
        + w10 * img3[iy, ix + 1, 2]
        + w01 * img3[iy + 1, ix, 2]
        + w11 * img3[iy + 1, ix + 1, 2]
    )
    return i0, i1, i2


@njit(cache=True, nogil=True, error_model="numpy")
def sample_bilinear3(img3: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, 3) float64 of ``img3`` at the (N,) float64 positions (xs, ys).

    Positions outside ``[0, W−1) × [0, H−1)`` give NaN rows.
    """
    n = xs.shape[0]
    h = img3.shape[0]
    w = img3.shape[1]
    out = np.empty((n, 3))
    for i in range(n):
        x = xs[i]
        y = ys[i]
        if x >= 0.0 and y >= 0.0 and x < w - 1 and y < h - 1:
            a, b, c = bilinear3(img3, x, y)
            out[i, 0] = a
            out[i, 1] = b
            out[i, 2] = c
        else:
            out[i, 0] = np.nan
            out[i, 1] = np.nan
            out[i, 2] = np.nan
    return out
