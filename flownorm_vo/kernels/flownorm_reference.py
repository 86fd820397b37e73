"""Numpy twin of :mod:`flownorm_vo.kernels.flownorm`'s vectorised factors."""

from __future__ import annotations

import numpy as np


def flownorm_factors(
    e: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    pu: np.ndarray,
    pv: np.ndarray,
    fu: np.ndarray,
    fv: np.ndarray,
    sigma: float,
    literal: bool = False,
) -> np.ndarray:
    """Twin of :func:`flownorm_vo.kernels.flownorm.flownorm_factors` (and of the literal variant,
    TEST/BENCHMARK ONLY, with ``literal=True``)."""
    vx = fu - pu
    vy = fv - pv
    r = np.hypot(vx, vy)
    xx = -e * gx
    xy = -e * gy
    xn = np.hypot(xx, xy)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos_t = (vx * xx + vy * xy) / (r * xn)
        cos_t0 = np.sqrt(np.maximum(r * r - sigma * sigma, 0.0)) / r
        ratio = (cos_t + 1.0) / (cos_t0 + 1.0)
    s = np.ones_like(e, dtype=np.float64)
    consider = (r > 2.0 * sigma) & (xn != 0.0)
    if literal:
        down = consider & (cos_t > cos_t0)
        s[down] = ratio[down]
    else:
        down = consider & (cos_t < cos_t0)
        s[down] = np.maximum(ratio[down], 0.0)
    return s
