"""Numpy twins of :mod:`flownorm_vo.kernels.image` (readable, vectorised, slow)."""

from __future__ import annotations

import numpy as np


def downsample_mean2x2(img: np.ndarray) -> np.ndarray:
    """Twin of :func:`flownorm_vo.kernels.image.downsample_mean2x2`."""
    h, w = img.shape[0] // 2, img.shape[1] // 2
    a = img[: 2 * h, : 2 * w].astype(np.float32)
    acc = a[0::2, 0::2] + a[0::2, 1::2] + a[1::2, 0::2] + a[1::2, 1::2]
    return (np.float32(0.25) * acc).astype(np.float32)


def level_image(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Twin of :func:`flownorm_vo.kernels.image.level_image`."""
    h, w = img.shape
    img = img.astype(np.float32)
    img3 = np.zeros((h, w, 3), np.float32)
    img3[..., 0] = img
    img3[1:-1, 1:-1, 1] = np.float32(0.5) * (img[1:-1, 2:] - img[1:-1, :-2])
    img3[1:-1, 1:-1, 2] = np.float32(0.5) * (img[2:, 1:-1] - img[:-2, 1:-1])
    grad_sq = img3[..., 1] * img3[..., 1] + img3[..., 2] * img3[..., 2]
    return img3, grad_sq.astype(np.float32)


def sample_bilinear(img: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, K) float64 of an (H, W, K) array; NaN outside
    ``[0, W−1) × [0, H−1)`` (the kernels' inside test)."""
    h, w = img.shape[:2]
    ok = (xs >= 0) & (ys >= 0) & (xs < w - 1) & (ys < h - 1)
    x = np.where(ok, xs, 0.0)
    y = np.where(ok, ys, 0.0)
    ix = np.floor(x).astype(np.int64)
    iy = np.floor(y).astype(np.int64)
    fx = (x - ix)[:, None]
    fy = (y - iy)[:, None]
    im = img.astype(np.float64)
    out = (
        (1 - fx) * (1 - fy) * im[iy, ix]
        + fx * (1 - fy) * im[iy, ix + 1]
        + (1 - fx) * fy * im[iy + 1, ix]
        + fx * fy * im[iy + 1, ix + 1]
    )
    out[~ok] = np.nan
    return out


def sample_bilinear3(img3: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Twin of :func:`flownorm_vo.kernels.image.sample_bilinear3`."""
    return sample_bilinear(img3, xs, ys)
