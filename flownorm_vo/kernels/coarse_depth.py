"""Per-level inverse-depth point sets of the tracking reference (DSO ``makeCoarseDepthL0``).

Points are splatted as weighted sums into a level-0 map (``Σ w·ρ`` and ``Σ w``), the maps are
summed 2×2 to coarser levels, dilated once (diagonal neighbours on levels 0–1, 4-neighbours
from level 2), and every pixel with weight > 0 inside the margin becomes one tracking point
with the weighted-mean inverse depth.

Convention: maps are (H, W) float64 indexed ``[y, x]``; level pixel (x, y) is the centre of its
2^l × 2^l block of level-0 pixels (DSO's per-level intrinsics).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def splat_idepth(
    u: np.ndarray, v: np.ndarray, idepth: np.ndarray, weight: np.ndarray, w: int, h: int
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted sums (Σ w·ρ, Σ w), each (h, w) float64, of points at rounded (u, v).

    Points outside the image or with non-finite / non-positive inverse depth or weight are
    skipped.
    """
    sum_id = np.zeros((h, w))
    sum_w = np.zeros((h, w))
    for i in range(u.shape[0]):
        if not (np.isfinite(idepth[i]) and idepth[i] > 0.0 and weight[i] > 0.0):
            continue
        if not (np.isfinite(u[i]) and np.isfinite(v[i])):
            continue
        x = int(np.floor(u[i] + 0.5))
        y = int(np.floor(v[i] + 0.5))
        if x < 0 or y < 0 or x >= w or y >= h:
            continue
        sum_id[y, x] += weight[i] * idepth[i]
        sum_w[y, x] += weight[i]
    return sum_id, sum_w


@njit(cache=True, nogil=True, error_model="numpy")
def sum2x2(a: np.ndarray) -> np.ndarray:
    """Sum of each 2×2 block: (H, W) -> (H//2, W//2) float64."""
    h = a.shape[0] // 2
    w = a.shape[1] // 2
    out = np.empty((h, w))
    for y in range(h):
        for x in range(w):
            top = a[2 * y, 2 * x] + a[2 * y, 2 * x + 1]
            out[y, x] = top + a[2 * y + 1, 2 * x] + a[2 * y + 1, 2 * x + 1]
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def dilate_idepth(
    sum_id: np.ndarray, sum_w: np.ndarray, diagonal: bool
) -> tuple[np.ndarray, np.ndarray]:
    """One dilation: every empty pixel (Σw = 0) takes the sums of its filled neighbours.

    Neighbours are the 4 diagonal ones when ``diagonal`` (DSO's levels 0–1), else the 4 direct
    ones; only neighbours filled before this pass count. Pixels within 3 of the border are
    left as they are. Returns new arrays.
    """
    h, w = sum_id.shape
    out_id = sum_id.copy()
    out_w = sum_w.copy()
    if diagonal:
        dys = (1, -1, 1, -1)
        dxs = (1, -1, -1, 1)
    else:
        dys = (0, 0, 1, -1)
        dxs = (1, -1, 0, 0)
    for y in range(3, h - 3):
        for x in range(3, w - 3):
            if sum_w[y, x] > 0.0:
                continue
            acc_id = 0.0
            acc_w = 0.0
            for k in range(4):
                yy = y + dys[k]
                xx = x + dxs[k]
                if sum_w[yy, xx] > 0.0:
                    acc_id += sum_id[yy, xx]
                    acc_w += sum_w[yy, xx]
            out_id[y, x] = acc_id
            out_w[y, x] = acc_w
    return out_id, out_w


@njit(cache=True, nogil=True, error_model="numpy")
def extract_points(
    sum_id: np.ndarray, sum_w: np.ndarray, image: np.ndarray, margin: int
) -> np.ndarray:
    """Tracking points (N, 4) float64 rows ``(x, y, ρ = Σwρ/Σw, I_h(x, y))`` of one level.

    Pixels with Σw > 0 and ρ > 0 and ``margin ≤ x < W − margin`` (likewise y), in row-major
    order. image: (H, W) float32 host intensity of the level.
    """
    h, w = sum_id.shape
    n = 0
    for y in range(margin, h - margin):
        for x in range(margin, w - margin):
            if sum_w[y, x] > 0.0 and sum_id[y, x] > 0.0:
                n += 1
    out = np.empty((n, 4))
    k = 0
    for y in range(margin, h - margin):
        for x in range(margin, w - margin):
            if sum_w[y, x] > 0.0 and sum_id[y, x] > 0.0:
                out[k, 0] = x
                out[k, 1] = y
                out[k, 2] = sum_id[y, x] / sum_w[y, x]
                out[k, 3] = image[y, x]
                k += 1
    return out
