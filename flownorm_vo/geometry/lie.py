"""Lie groups SO(3), SE(3) and Sim(3) as numba kernels on float64 arrays.

Every function is ``@njit(cache=True, nogil=True)`` so it can be called from other numba
kernels as well as from Python. Inputs are float64 arrays; outputs are new arrays.

Convention:
    se(3) tangent ``xi = (v, ω)`` — translation part first, then rotation (Sophus order);
    ``exp(xi) = [[exp(ω^), J_l(ω) v], [0, 1]]``.
    sim(3) tangent ``zeta = (v, ω, σ)`` with scale ``s = exp(σ)``;
    ``exp(zeta) = [[s·exp(ω^), W(ω, σ) v], [0, 1]]`` where ``W = ∫₀¹ exp(τ(σI + ω^)) dτ``
    (Sophus' ``calcW``). Adjoints satisfy ``T·exp(xi)·T⁻¹ = exp(Ad_T xi)``.

Closed forms lose precision where their denominators vanish (θ → 0, σ → 0); those regions
use Taylor series, and ``so3_log`` switches to the symmetric part of R near θ = π.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Below this angle (rad) the Taylor series replace the closed forms. Series are kept to
# θ⁴, so the truncation error is O(θ⁶) ≈ 1e-12 · (small coefficient) ≪ 1e-16.
_SMALL_ANGLE = 1e-2
# |σ| below this uses the series of expm1(σ)/σ.
_SMALL_SIGMA = 1e-8
# cos θ below this (θ ≳ 134°) makes so3_log read the axis from the symmetric part of R.
_NEAR_PI_COS = -0.7


@njit(cache=True, nogil=True)
def so3_hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``w^`` (3,3) of w (3,), so that ``w^ @ x == cross(w, x)``."""
    W = np.zeros((3, 3))
    W[0, 1] = -w[2]
    W[0, 2] = w[1]
    W[1, 0] = w[2]
    W[1, 2] = -w[0]
    W[2, 0] = -w[1]
    W[2, 1] = w[0]
    return W


@njit(cache=True, nogil=True)
def _mat3_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += a[i, k] * b[k, j]
            out[i, j] = acc
    return out


@njit(cache=True, nogil=True)
def _mat3_vec(a: np.ndarray, x: np.ndarray) -> np.ndarray:
    out = np.zeros(3)
    for i in range(3):
        out[i] = a[i, 0] * x[0] + a[i, 1] * x[1] + a[i, 2] * x[2]
    return out


@njit(cache=True, nogil=True)
def _poly_i_w_ww(c0: float, c1: float, c2: float, w: np.ndarray) -> np.ndarray:
    """``c0·I + c1·w^ + c2·(w^)²`` without forming products of matrices."""
    W = so3_hat(w)
    WW = _mat3_mul(W, W)
    out = c1 * W + c2 * WW
    for i in range(3):
        out[i, i] += c0
    return out


@njit(cache=True, nogil=True)
def _solve3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve the 3×3 system ``a x = b`` by the adjugate (a is well conditioned here)."""
    c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    c01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    c02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    det = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
    inv = np.empty((3, 3))
    inv[0, 0] = c00
    inv[1, 0] = c01
    inv[2, 0] = c02
    inv[0, 1] = a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2]
    inv[1, 1] = a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]
    inv[2, 1] = a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1]
    inv[0, 2] = a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]
    inv[1, 2] = a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]
    inv[2, 2] = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    return _mat3_vec(inv, b) / det


@njit(cache=True, nogil=True)
def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix (3,3) of the rotation vector w (3,) (Rodrigues).

    ``R = I + sin θ/θ · w^ + (1 − cos θ)/θ² · (w^)²`` with θ = |w|; (1 − cos θ) is
    evaluated as 2 sin²(θ/2) to avoid cancellation, and a Taylor series is used for small θ.
    """
    theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    theta = math.sqrt(theta2)
    if theta < _SMALL_ANGLE:
        a = 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0
        b = 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0
    else:
        a = math.sin(theta) / theta
        h = math.sin(0.5 * theta)
        b = 2.0 * h * h / theta2
    return _poly_i_w_ww(1.0, a, b, w)


@njit(cache=True, nogil=True)
def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector w (3,) with ``so3_exp(w) == R``, |w| ∈ [0, π].

    θ = atan2(|vee(R − Rᵀ)|/2, (tr R − 1)/2) is accurate over the whole range. For θ near
    π the axis comes from the symmetric part ``(R + Rᵀ)/2 = cos θ·I + (1 − cos θ)·n nᵀ``
    (its sign from the skew part), since the skew part vanishes there.
    """
    sx = 0.5 * (R[2, 1] - R[1, 2])
    sy = 0.5 * (R[0, 2] - R[2, 0])
    sz = 0.5 * (R[1, 0] - R[0, 1])
    sin_theta = math.sqrt(sx * sx + sy * sy + sz * sz)
    cos_theta = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    cos_theta = min(1.0, max(-1.0, cos_theta))
    theta = math.atan2(sin_theta, cos_theta)
    w = np.empty(3)
    if cos_theta > _NEAR_PI_COS:
        if theta < _SMALL_ANGLE:
            t2 = theta * theta
            f = 1.0 + t2 / 6.0 + 7.0 * t2 * t2 / 360.0  # θ / sin θ
        else:
            f = theta / sin_theta
        w[0] = f * sx
        w[1] = f * sy
        w[2] = f * sz
        return w
    # Near π: n nᵀ = (sym(R) − cos θ I) / (1 − cos θ); take the best-conditioned column.
    one_minus_c = 1.0 - cos_theta
    k = 0
    best = -1.0
    for i in range(3):
        d = (R[i, i] - cos_theta) / one_minus_c
        if d > best:
            best = d
            k = i
    nk = math.sqrt(max(best, 0.0))
    n = np.empty(3)
    for i in range(3):
        if i == k:
            n[i] = nk
        else:
            n[i] = 0.5 * (R[i, k] + R[k, i]) / one_minus_c / nk
    norm = math.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    if n[0] * sx + n[1] * sy + n[2] * sz < 0.0:
        norm = -norm
    for i in range(3):
        w[i] = theta * n[i] / norm
    return w


@njit(cache=True, nogil=True)
def so3_left_jacobian(w: np.ndarray) -> np.ndarray:
    """Left Jacobian J_l(w) (3,3) of SO(3): ``exp(w + δ) ≈ exp(J_l(w) δ) · exp(w)``.

    ``J_l = I + (1 − cos θ)/θ² · w^ + (θ − sin θ)/θ³ · (w^)²``; it also maps v to the
    translation of ``se3_exp((v, w))``.
    """
    theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    theta = math.sqrt(theta2)
    if theta < _SMALL_ANGLE:
        b = 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0
        c = 1.0 / 6.0 - theta2 / 120.0 + theta2 * theta2 / 5040.0
    else:
        h = math.sin(0.5 * theta)
        b = 2.0 * h * h / theta2
        c = (theta - math.sin(theta)) / (theta2 * theta)
    return _poly_i_w_ww(1.0, b, c, w)


@njit(cache=True, nogil=True)
def so3_left_jacobian_inverse(w: np.ndarray) -> np.ndarray:
    """Inverse of the SO(3) left Jacobian (3,3): ``log(exp(δ) R) ≈ log R + J_l⁻¹(log R) δ``.

    ``J_l⁻¹ = I − ½ w^ + (1/θ² − cot(θ/2)/(2θ)) (w^)²``, finite for θ < 2π.
    """
    theta2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    theta = math.sqrt(theta2)
    if theta < _SMALL_ANGLE:
        c = 1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0
    else:
        half = 0.5 * theta
        c = 1.0 / theta2 - math.cos(half) / (2.0 * theta * math.sin(half))
    return _poly_i_w_ww(1.0, -0.5, c, w)


@njit(cache=True, nogil=True)
def se3_exp(xi: np.ndarray) -> np.ndarray:
    """SE(3) matrix (4,4) of xi = (v, ω) (6,): ``[[exp(ω^), J_l(ω) v], [0, 1]]``."""
    w = np.empty(3)
    v = np.empty(3)
    for i in range(3):
        v[i] = xi[i]
        w[i] = xi[3 + i]
    T = np.eye(4)
    T[:3, :3] = so3_exp(w)
    T[:3, 3] = _mat3_vec(so3_left_jacobian(w), v)
    return T


@njit(cache=True, nogil=True)
def se3_log(T: np.ndarray) -> np.ndarray:
    """Tangent xi = (v, ω) (6,) of the SE(3) matrix T (4,4); inverse of ``se3_exp``."""
    R = np.ascontiguousarray(T[:3, :3])
    t = np.empty(3)
    for i in range(3):
        t[i] = T[i, 3]
    w = so3_log(R)
    v = _mat3_vec(so3_left_jacobian_inverse(w), t)
    xi = np.empty(6)
    for i in range(3):
        xi[i] = v[i]
        xi[3 + i] = w[i]
    return xi


@njit(cache=True, nogil=True)
def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse (4,4) of the SE(3) matrix T: ``[[Rᵀ, −Rᵀ t], [0, 1]]``."""
    out = np.eye(4)
    for i in range(3):
        acc = 0.0
        for j in range(3):
            out[i, j] = T[j, i]
            acc += T[j, i] * T[j, 3]
        out[i, 3] = -acc
    return out


@njit(cache=True, nogil=True)
def se3_compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Product ``a @ b`` (4,4) of two SE(3) (or Sim(3)) matrices, assuming last rows [0,0,0,1]."""
    out = np.eye(4)
    for i in range(3):
        for j in range(4):
            acc = 0.0
            for k in range(3):
                acc += a[i, k] * b[k, j]
            out[i, j] = acc
        out[i, 3] += a[i, 3]
    return out


@njit(cache=True, nogil=True)
def se3_adjoint(T: np.ndarray) -> np.ndarray:
    """Adjoint (6,6) of T for xi = (v, ω): ``[[R, t^ R], [0, R]]``.

    Convention: ``T · exp(xi) · T⁻¹ == exp(Ad_T xi)``.
    """
    R = np.ascontiguousarray(T[:3, :3])
    t = np.empty(3)
    for i in range(3):
        t[i] = T[i, 3]
    tR = _mat3_mul(so3_hat(t), R)
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, 3:] = R
    Ad[:3, 3:] = tR
    return Ad


@njit(cache=True, nogil=True)
def se3_transform_points(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Apply T (4,4) to points P (N,3): ``R p + t`` for each row (works for Sim(3) too)."""
    n = P.shape[0]
    out = np.empty((n, 3))
    for k in range(n):
        for i in range(3):
            out[k, i] = T[i, 0] * P[k, 0] + T[i, 1] * P[k, 1] + T[i, 2] * P[k, 2] + T[i, 3]
    return out


@njit(cache=True, nogil=True)
def _exp_moment(sigma: float, k: int) -> float:
    """``M_k(σ) = ∫₀¹ τᵏ e^{στ} dτ`` (series for |σ| ≤ 2, stable recurrence beyond)."""
    if abs(sigma) <= 2.0:
        acc = 0.0
        term = 1.0  # σʲ / j!
        for j in range(40):
            acc += term / (k + j + 1)
            term *= sigma / (j + 1)
        return acc
    s = math.exp(sigma)
    m = math.expm1(sigma) / sigma
    for i in range(1, k + 1):
        m = (s - i * m) / sigma
    return m


@njit(cache=True, nogil=True)
def sim3_w_coefficients(theta: float, sigma: float) -> tuple[float, float, float]:
    """Coefficients (a0, c1, c2) of ``W = a0·I + c1·Ω + c2·Ω²`` with Ω = ω^, θ = |ω|.

    ``W = ∫₀¹ e^{στ} R(τω) dτ``, so ``a0 = ∫ e^{στ}``, ``c1 = ∫ e^{στ} sin(θτ)/θ``,
    ``c2 = ∫ e^{στ} (1 − cos θτ)/θ²``. Closed forms for θ ≥ 1e-2, a θ-series with
    exact σ-moments below.
    """
    if abs(sigma) < _SMALL_SIGMA:
        a0 = 1.0 + 0.5 * sigma + sigma * sigma / 6.0
    else:
        a0 = math.expm1(sigma) / sigma
    if theta < _SMALL_ANGLE:
        t2 = theta * theta
        m1 = _exp_moment(sigma, 1)
        m2 = _exp_moment(sigma, 2)
        m3 = _exp_moment(sigma, 3)
        m4 = _exp_moment(sigma, 4)
        m5 = _exp_moment(sigma, 5)
        m6 = _exp_moment(sigma, 6)
        c1 = m1 - t2 * m3 / 6.0 + t2 * t2 * m5 / 120.0
        c2 = m2 / 2.0 - t2 * m4 / 24.0 + t2 * t2 * m6 / 720.0
        return a0, c1, c2
    s = math.exp(sigma)
    sin_t = math.sin(theta)
    h = math.sin(0.5 * theta)
    # 1 − s cos θ without cancellation for small σ and θ.
    one_minus_scos = -math.expm1(sigma) + 2.0 * s * h * h
    den = sigma * sigma + theta * theta
    int_sin = (sigma * s * sin_t + theta * one_minus_scos) / den
    int_cos = (theta * s * sin_t - sigma * one_minus_scos) / den
    c1 = int_sin / theta
    c2 = (a0 - int_cos) / (theta * theta)
    return a0, c1, c2


@njit(cache=True, nogil=True)
def _sim3_w(w: np.ndarray, sigma: float) -> np.ndarray:
    theta = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    a0, c1, c2 = sim3_w_coefficients(theta, sigma)
    return _poly_i_w_ww(a0, c1, c2, w)


@njit(cache=True, nogil=True)
def sim3_exp(zeta: np.ndarray) -> np.ndarray:
    """Sim(3) matrix (4,4) of zeta = (v, ω, σ) (7,): ``[[e^σ exp(ω^), W(ω, σ) v], [0, 1]]``."""
    w = np.empty(3)
    v = np.empty(3)
    for i in range(3):
        v[i] = zeta[i]
        w[i] = zeta[3 + i]
    sigma = zeta[6]
    S = np.eye(4)
    S[:3, :3] = math.exp(sigma) * so3_exp(w)
    S[:3, 3] = _mat3_vec(_sim3_w(w, sigma), v)
    return S


@njit(cache=True, nogil=True)
def sim3_scale(S: np.ndarray) -> float:
    """Scale s > 0 of a Sim(3) matrix: the cube root of det(sR)."""
    A = S
    det = (
        A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
        - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
        + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0])
    )
    return math.copysign(abs(det) ** (1.0 / 3.0), det)


@njit(cache=True, nogil=True)
def sim3_log(S: np.ndarray) -> np.ndarray:
    """Tangent zeta = (v, ω, σ) (7,) of the Sim(3) matrix S (4,4); inverse of ``sim3_exp``."""
    s = sim3_scale(S)
    R = np.ascontiguousarray(S[:3, :3]) / s
    t = np.empty(3)
    for i in range(3):
        t[i] = S[i, 3]
    w = so3_log(R)
    sigma = math.log(s)
    v = _solve3(_sim3_w(w, sigma), t)
    zeta = np.empty(7)
    for i in range(3):
        zeta[i] = v[i]
        zeta[3 + i] = w[i]
    zeta[6] = sigma
    return zeta


@njit(cache=True, nogil=True)
def sim3_inverse(S: np.ndarray) -> np.ndarray:
    """Inverse (4,4) of the Sim(3) matrix S = [[sR, t]]: ``[[Rᵀ/s, −Rᵀ t/s], [0, 1]]``."""
    s = sim3_scale(S)
    s2 = s * s
    out = np.eye(4)
    for i in range(3):
        acc = 0.0
        for j in range(3):
            out[i, j] = S[j, i] / s2
            acc += S[j, i] * S[j, 3]
        out[i, 3] = -acc / s2
    return out


@njit(cache=True, nogil=True)
def sim3_adjoint(S: np.ndarray) -> np.ndarray:
    """Adjoint (7,7) of S for zeta = (v, ω, σ): ``[[sR, t^ R, −t], [0, R, 0], [0, 0, 1]]``.

    Convention: ``S · exp(zeta) · S⁻¹ == exp(Ad_S zeta)``.
    """
    s = sim3_scale(S)
    sR = np.ascontiguousarray(S[:3, :3])
    R = sR / s
    t = np.empty(3)
    for i in range(3):
        t[i] = S[i, 3]
    tR = _mat3_mul(so3_hat(t), R)
    Ad = np.zeros((7, 7))
    Ad[:3, :3] = sR
    Ad[:3, 3:6] = tR
    for i in range(3):
        Ad[i, 6] = -t[i]
    Ad[3:6, 3:6] = R
    Ad[6, 6] = 1.0
    return Ad
