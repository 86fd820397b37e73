"""The FlowNorm factor s_i (docs/tracker.md, *FlowNorm*) as numba kernels.

Convention:
    All positions and σ are in the pixel units of the pyramid level being optimised.
    ``x = −e·∇I_t(p')`` is the descent direction of e² at the projection p'; ``v = p° − p'``
    points from the projection to the flow position p°. The factor multiplies the Huber weight
    of residual i in the normal equations (and, held fixed, its energy in the LM step test).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, error_model="numpy")
def _cone(
    e: float, gx: float, gy: float, pu: float, pv: float, fu: float, fv: float, sigma: float
) -> tuple[bool, float, float]:
    """Shared geometry of both readings: ``(acts, cos θ, cos θ0)``.

    ``acts`` is False (s = 1) within 2σ of p° and when the descent direction x = −e·g is 0.
    """
    vx = fu - pu
    vy = fv - pv
    r = math.sqrt(vx * vx + vy * vy)
    if not (r > 2.0 * sigma):
        return False, 0.0, 0.0
    xx = -e * gx
    xy = -e * gy
    xn = math.sqrt(xx * xx + xy * xy)
    if xn == 0.0:
        return False, 0.0, 0.0
    cos_t = (vx * xx + vy * xy) / (r * xn)
    cos_t0 = math.sqrt(r * r - sigma * sigma) / r
    return True, cos_t, cos_t0


@njit(cache=True, nogil=True, error_model="numpy")
def flownorm_factor(
    e: float, gx: float, gy: float, pu: float, pv: float, fu: float, fv: float, sigma: float
) -> float:
    """FlowNorm factor s ∈ [0, 1] of one residual (docs/tracker.md; the cases the text implies).

    e: photometric residual; (gx, gy): target gradient at the projection p' = (pu, pv);
    (fu, fv): flow position p°; sigma: flow uncertainty (level pixels).
    s = 1 within 2σ of p°, when x = 0, or when x points into the cone from p' tangent to the
    σ-circle around p°; otherwise (cos θ + 1)/(cos θ0 + 1), falling to 0 at θ = π.
    """
    acts, cos_t, cos_t0 = _cone(e, gx, gy, pu, pv, fu, fv, sigma)
    if not acts or cos_t >= cos_t0:
        return 1.0
    s = (cos_t + 1.0) / (cos_t0 + 1.0)
    # Rounding can push cos θ a hair below −1.
    return s if s > 0.0 else 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def flownorm_factor_literal(
    e: float, gx: float, gy: float, pu: float, pv: float, fu: float, fv: float, sigma: float
) -> float:
    """TEST/BENCHMARK ONLY: the paper's cases as printed (docs/tracker.md, *Why not the printed
    cases*).

    Same x, v and θ0 as :func:`flownorm_factor`, but s = 1 for cos θ ≤ cos θ0 and
    (cos θ + 1)/(cos θ0 + 1) ≥ 1 for cos θ > cos θ0. Kept only to show in tests and on the pair
    benchmark that this reading does not widen the convergence basin; never used by the VO.
    """
    acts, cos_t, cos_t0 = _cone(e, gx, gy, pu, pv, fu, fv, sigma)
    if not acts or cos_t <= cos_t0:
        return 1.0
    return (cos_t + 1.0) / (cos_t0 + 1.0)


@njit(cache=True, nogil=True, error_model="numpy")
def flownorm_factors(
    e: np.ndarray,
    gx: np.ndarray,
    gy: np.ndarray,
    pu: np.ndarray,
    pv: np.ndarray,
    fu: np.ndarray,
    fv: np.ndarray,
    sigma: float,
) -> np.ndarray:
    """Vectorised :func:`flownorm_factor` over (N,) float64 arrays -> (N,) float64."""
    n = e.shape[0]
    out = np.empty(n)
    for i in range(n):
        out[i] = flownorm_factor(e[i], gx[i], gy[i], pu[i], pv[i], fu[i], fv[i], sigma)
    return out
