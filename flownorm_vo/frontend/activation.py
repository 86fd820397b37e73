"""Point-activation spacing as DSO's ``CoarseDistanceMap`` does it.

Candidates are tested at half resolution against the distance to the nearest active
point; a candidate of selection type ``t`` (1, 2, 4) is activated only when that
distance is at least ``min_dist·t``, and every activated point immediately counts for
the candidates after it (DSO adds it to the distance map in the same pass).
"""

from __future__ import annotations

import numpy as np
from numba import njit

_RADIUS = 4


@njit(cache=True, nogil=True)
def spacing_select(
    dist: np.ndarray, xs: np.ndarray, ys: np.ndarray, types: np.ndarray, min_dist: float
) -> np.ndarray:
    """(N,) bool take-mask; ``dist`` (H, W) float32 is updated with the taken points.

    xs, ys: (N,) int64 half-resolution pixels of the candidates, in priority order.
    """
    h, w = dist.shape
    n = xs.shape[0]
    take = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        x, y = xs[i], ys[i]
        if x < 0 or y < 0 or x >= w or y >= h:
            continue
        if dist[y, x] < min_dist * types[i]:
            continue
        take[i] = True
        for yy in range(max(0, y - _RADIUS), min(h, y + _RADIUS + 1)):
            for xx in range(max(0, x - _RADIUS), min(w, x + _RADIUS + 1)):
                d = np.sqrt(float((yy - y) * (yy - y) + (xx - x) * (xx - x)))
                if d < dist[yy, xx]:
                    dist[yy, xx] = d
    return take


def distance_map(occupied: np.ndarray) -> np.ndarray:
    """(H, W) float32 distance to the nearest occupied pixel (large when none is)."""
    import cv2

    if not occupied.any():
        return np.full(occupied.shape, 1e6, np.float32)
    free = np.where(occupied, 0, 255).astype(np.uint8)
    return cv2.distanceTransform(free, cv2.DIST_L2, 3).astype(np.float32)
