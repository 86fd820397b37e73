"""Numpy twins of :mod:`flownorm_vo.kernels.coarse_depth` (the tracker's per-level point sets)."""

from __future__ import annotations

import numpy as np


def splat_idepth(
    u: np.ndarray, v: np.ndarray, idepth: np.ndarray, weight: np.ndarray, w: int, h: int
) -> tuple[np.ndarray, np.ndarray]:
    """Twin of :func:`flownorm_vo.kernels.coarse_depth.splat_idepth`."""
    ok = np.isfinite(idepth) & (idepth > 0) & (weight > 0) & np.isfinite(u) & np.isfinite(v)
    x = np.floor(np.where(ok, u, -10) + 0.5).astype(np.int64)
    y = np.floor(np.where(ok, v, -10) + 0.5).astype(np.int64)
    ok &= (x >= 0) & (y >= 0) & (x < w) & (y < h)
    sum_id = np.zeros((h, w))
    sum_w = np.zeros((h, w))
    np.add.at(sum_id, (y[ok], x[ok]), weight[ok] * idepth[ok])
    np.add.at(sum_w, (y[ok], x[ok]), weight[ok])
    return sum_id, sum_w


def sum2x2(a: np.ndarray) -> np.ndarray:
    """Twin of :func:`flownorm_vo.kernels.coarse_depth.sum2x2`."""
    h, w = a.shape[0] // 2, a.shape[1] // 2
    b = a[: 2 * h, : 2 * w]
    return b[0::2, 0::2] + b[0::2, 1::2] + b[1::2, 0::2] + b[1::2, 1::2]


def dilate_idepth(
    sum_id: np.ndarray, sum_w: np.ndarray, diagonal: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Twin of :func:`flownorm_vo.kernels.coarse_depth.dilate_idepth`."""
    h, w = sum_id.shape
    offs = ((1, 1), (-1, -1), (1, -1), (-1, 1)) if diagonal else ((0, 1), (0, -1), (1, 0), (-1, 0))
    filled = sum_w > 0
    acc_id = np.zeros((h - 6, w - 6))
    acc_w = np.zeros((h - 6, w - 6))
    for dy, dx in offs:
        sl = (slice(3 + dy, h - 3 + dy), slice(3 + dx, w - 3 + dx))
        m = filled[sl]
        acc_id += np.where(m, sum_id[sl], 0.0)
        acc_w += np.where(m, sum_w[sl], 0.0)
    out_id, out_w = sum_id.copy(), sum_w.copy()
    inner = (slice(3, h - 3), slice(3, w - 3))
    empty = ~filled[inner]
    out_id[inner] = np.where(empty, acc_id, sum_id[inner])
    out_w[inner] = np.where(empty, acc_w, sum_w[inner])
    return out_id, out_w


def extract_points(
    sum_id: np.ndarray, sum_w: np.ndarray, image: np.ndarray, margin: int
) -> np.ndarray:
    """Twin of :func:`flownorm_vo.kernels.coarse_depth.extract_points`."""
    h, w = sum_id.shape
    mask = np.zeros((h, w), bool)
    mask[margin : h - margin, margin : w - margin] = True
    mask &= (sum_w > 0) & (sum_id > 0)
    y, x = np.nonzero(mask)
    return np.stack(
        [x.astype(float), y.astype(float), sum_id[y, x] / sum_w[y, x], image[y, x].astype(float)],
        axis=1,
    )
