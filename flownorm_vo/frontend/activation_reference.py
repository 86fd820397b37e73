"""Numpy twin of :mod:`flownorm_vo.frontend.activation`'s spacing selection."""

from __future__ import annotations

import numpy as np

from flownorm_vo.frontend.activation import _RADIUS


def spacing_select(
    dist: np.ndarray, xs: np.ndarray, ys: np.ndarray, types: np.ndarray, min_dist: float
) -> np.ndarray:
    """numpy twin of :func:`flownorm_vo.frontend.activation.spacing_select` (tests)."""
    h, w = dist.shape
    take = np.zeros(xs.shape[0], bool)
    yy, xx = np.mgrid[0:h, 0:w]
    for i, (x, y, t) in enumerate(zip(xs, ys, types)):
        if not (0 <= x < w and 0 <= y < h) or dist[y, x] < min_dist * t:
            continue
        take[i] = True
        near = (np.abs(yy - y) <= _RADIUS) & (np.abs(xx - x) <= _RADIUS)
        d = np.hypot(yy - y, xx - x)
        dist[near] = np.minimum(dist[near], d[near])
    return take
