"""Numpy twin of :func:`flownorm_vo.frontend.pattern.host_pattern` (DSO's 8-pixel pattern
colours and weights)."""

from __future__ import annotations

import numpy as np

from flownorm_vo.frontend.pattern import GRADIENT_WEIGHT_C, PATTERN


def host_pattern(
    image: np.ndarray, dx: np.ndarray, dy: np.ndarray, u: np.ndarray, v: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Twin of :func:`flownorm_vo.frontend.pattern.host_pattern` (vectorised numpy)."""
    h, w = image.shape
    ui = np.rint(u).astype(np.int64)[:, None] + PATTERN[None, :, 0]
    vi = np.rint(v).astype(np.int64)[:, None] + PATTERN[None, :, 1]
    inside = (ui >= 0) & (vi >= 0) & (ui < w) & (vi < h)
    uc = np.clip(ui, 0, w - 1)
    vc = np.clip(vi, 0, h - 1)
    val = image[vc, uc].astype(np.float64)
    gx = dx[vc, uc].astype(np.float64)
    gy = dy[vc, uc].astype(np.float64)
    finite = np.isfinite(val) & np.isfinite(gx) & np.isfinite(gy)
    valid = np.all(inside & finite, axis=1)
    gx = np.where(inside, gx, 0.0)
    gy = np.where(inside, gy, 0.0)
    color = np.where(inside, val, np.nan).astype(np.float32)
    weights = np.where(
        inside, np.sqrt(GRADIENT_WEIGHT_C / (GRADIENT_WEIGHT_C + gx * gx + gy * gy)), np.nan
    ).astype(np.float32)
    grad_h = np.stack(
        [(gx * gx).sum(1), (gx * gy).sum(1), (gy * gy).sum(1)], axis=1
    ).astype(np.float32)
    return color, weights, grad_h, valid
