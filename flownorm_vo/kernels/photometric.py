"""Direct photometric alignment kernels of the frame tracker (one residual per point and level).

Model (DSO's coarse tracker, our parameterisation):

    q      = R·K_l⁻¹·(u, v, 1)ᵀ + t·ρ          ρ: host inverse depth, (R, t) = T_target_host
    p'     = (f_x q_x/q_z + c_x, f_y q_y/q_z + c_y),   ρ' = ρ/q_z (target inverse depth)
    r      = I_t(p') − (exp(α)·I_h + β)          relative affine brightness (α, β)
    update T ← exp(δ)·T (left increment), δ = (v, ω) translation first; α += δ_α, β += δ_β

    ∂r/∂v  = ρ'·(g_x f_x, g_y f_y, −(x_n g_x f_x + y_n g_y f_y))
    ∂r/∂ω  = (−x_n y_n g_x f_x − (1+y_n²) g_y f_y, (1+x_n²) g_x f_x + x_n y_n g_y f_y,
              −y_n g_x f_x + x_n g_y f_y)
    ∂r/∂α  = −exp(α)·I_h,   ∂r/∂β = −1

with (x_n, y_n) = (q_x/q_z, q_y/q_z) and g = ∇I_t(p') in level pixels. The small pieces
(:func:`project_inverse_depth`, :func:`pose_jacobian`, :func:`huber_weight`, :func:`huber_energy`)
are separate numba functions so the window BA's 8-pixel pattern can call them.

Per-point buffers (``buf``, (N, NBUF) float64, one row per point) carry the state of the last
evaluation between the kernels; column indices are the ``B_*`` constants.

Convention:
    poses are 4×4 float64 ``T_target_host``; ``cam = (fx, fy, cx, cy)`` of the level; points are
    (N, 4) float64 rows ``(u, v, idepth, I_h)`` in level pixels.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from flownorm_vo.geometry.lie import se3_exp
from flownorm_vo.kernels.flownorm import flownorm_factor, flownorm_factor_literal
from flownorm_vo.kernels.image import bilinear3

# Buffer columns.
B_R = 0  # residual r
B_HW = 1  # Huber weight
B_KU = 2  # projected u' (level pixels)
B_KV = 3  # projected v'
B_DX = 4  # target gradient dI/dx at p'
B_DY = 5  # target gradient dI/dy at p'
B_IDN = 6  # target inverse depth ρ'
B_XN = 7  # normalised x_n = q_x/q_z
B_YN = 8  # normalised y_n
B_RHO = 9  # robust energy ρ(r) (saturated: the maximal energy), 0 when not counted
B_STATE = 10  # 0: not counted (outside/behind/non-finite), 1: saturated, 2: active
NBUF = 11

STATE_OUT = 0.0
STATE_SATURATED = 1.0
STATE_ACTIVE = 2.0

# Statistics returned by warp_residuals.
S_ENERGY = 0  # Σ ρ(r) over counted points (plain, no FlowNorm)
S_COUNT = 1  # number of counted points (active + saturated)
S_FLOW_T = 2  # mean squared pixel shift, translation only (level 0 only)
S_FLOW_R = 3  # always 0 (as DSO)
S_FLOW_RT = 4  # mean squared pixel shift, rotation + translation
S_SATURATED = 5  # fraction of counted points that are saturated
NSTATS = 6

# flow_mode of lm_level
FLOW_NONE = 0
FLOW_NORM = 1
FLOW_LITERAL = 2  # test/benchmark only: the paper's printed cases


@njit(cache=True, nogil=True, error_model="numpy")
def project_inverse_depth(
    RKi: np.ndarray,
    t: np.ndarray,
    u: float,
    v: float,
    idepth: float,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
) -> tuple[float, float, float, float, float]:
    """Project host pixel (u, v) with inverse depth ``idepth`` into the target.

    RKi: (3,3) ``R·K⁻¹``; t: (3,) translation of T_target_host. Returns
    ``(u', v', ρ', x_n, y_n)``; ρ' ≤ 0 means the point is behind the target camera.
    """
    qx = RKi[0, 0] * u + RKi[0, 1] * v + RKi[0, 2] + t[0] * idepth
    qy = RKi[1, 0] * u + RKi[1, 1] * v + RKi[1, 2] + t[1] * idepth
    qz = RKi[2, 0] * u + RKi[2, 1] * v + RKi[2, 2] + t[2] * idepth
    xn = qx / qz
    yn = qy / qz
    return fx * xn + cx, fy * yn + cy, idepth / qz, xn, yn


@njit(cache=True, nogil=True, error_model="numpy")
def pose_jacobian(
    gx: float, gy: float, xn: float, yn: float, idn: float, fx: float, fy: float
) -> tuple[float, float, float, float, float, float]:
    """∂r/∂δ (6 values, δ = (v, ω), left increment) of a residual with target gradient (gx, gy)."""
    dxf = gx * fx
    dyf = gy * fy
    return (
        idn * dxf,
        idn * dyf,
        -idn * (xn * dxf + yn * dyf),
        -(xn * yn * dxf + (1.0 + yn * yn) * dyf),
        (1.0 + xn * xn) * dxf + xn * yn * dyf,
        xn * dyf - yn * dxf,
    )


@njit(cache=True, nogil=True, error_model="numpy")
def huber_weight(r: float, k: float) -> float:
    """Huber weight ``min(1, k/|r|)``."""
    a = abs(r)
    return 1.0 if a <= k else k / a


@njit(cache=True, nogil=True, error_model="numpy")
def huber_energy(r: float, hw: float) -> float:
    """DSO's Huber energy ``hw·r²·(2 − hw)`` (= r² inside k, 2k|r| − k² outside)."""
    return hw * r * r * (2.0 - hw)


@njit(cache=True, nogil=True, error_model="numpy")
def camera_pieces(cam: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R·K⁻¹ (3,3), t (3,)) of pose T for intrinsics cam = (fx, fy, cx, cy)."""
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    RKi = np.empty((3, 3))
    t = np.empty(3)
    for i in range(3):
        RKi[i, 0] = T[i, 0] / fx
        RKi[i, 1] = T[i, 1] / fy
        RKi[i, 2] = T[i, 2] - T[i, 0] * cx / fx - T[i, 1] * cy / fy
        t[i] = T[i, 3]
    return RKi, t


@njit(cache=True, nogil=True, error_model="numpy")
def warp_residuals(
    points: np.ndarray,
    img3: np.ndarray,
    cam: np.ndarray,
    T: np.ndarray,
    affine: np.ndarray,
    cutoff: float,
    huber: float,
    flow_stats: bool,
    buf: np.ndarray,
) -> np.ndarray:
    """Residuals of all points at pose T, affine (α, β); fills ``buf`` and returns stats (NSTATS,).

    A point counts if its projection lies in ``(2, W−3) × (2, H−3)``, ρ' > 0 and the sample is
    finite (DSO's bounds). |r| > cutoff saturates: it adds the maximal energy 2k·cutoff − k² and
    is left out of the normal equations. With ``flow_stats`` every 32nd counted point adds its
    squared pixel shift under ±translation only and under the full motion (± translation), as
    DSO's keyframe indicators.
    """
    n = points.shape[0]
    h = img3.shape[0]
    w = img3.shape[1]
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    RKi, t = camera_pieces(cam, T)
    a = math.exp(affine[0])
    b = affine[1]
    max_energy = 2.0 * huber * cutoff - huber * huber
    energy = 0.0
    count = 0
    n_sat = 0
    shift_t = 0.0
    shift_rt = 0.0
    n_shift = 0
    for i in range(n):
        u = points[i, 0]
        v = points[i, 1]
        idepth = points[i, 2]
        ku, kv, idn, xn, yn = project_inverse_depth(RKi, t, u, v, idepth, fx, fy, cx, cy)
        buf[i, B_STATE] = STATE_OUT
        buf[i, B_RHO] = 0.0
        if not (ku > 2.0 and kv > 2.0 and ku < w - 3 and kv < h - 3 and idn > 0.0):
            continue
        c0, c1, c2 = bilinear3(img3, ku, kv)
        if not math.isfinite(c0):
            continue
        if flow_stats and i % 32 == 0:
            # translation only: ray K⁻¹(u, v, 1) ± t·ρ
            rx = (u - cx) / fx
            ry = (v - cy) / fy
            for sgn in (1.0, -1.0):
                qx = rx + sgn * t[0] * idepth
                qy = ry + sgn * t[1] * idepth
                qz = 1.0 + sgn * t[2] * idepth
                du = fx * qx / qz + cx - u
                dv = fy * qy / qz + cy - v
                shift_t += du * du + dv * dv
            qx = RKi[0, 0] * u + RKi[0, 1] * v + RKi[0, 2] - t[0] * idepth
            qy = RKi[1, 0] * u + RKi[1, 1] * v + RKi[1, 2] - t[1] * idepth
            qz = RKi[2, 0] * u + RKi[2, 1] * v + RKi[2, 2] - t[2] * idepth
            du = fx * qx / qz + cx - u
            dv = fy * qy / qz + cy - v
            shift_rt += (ku - u) * (ku - u) + (kv - v) * (kv - v) + du * du + dv * dv
            n_shift += 2
        r = c0 - (a * points[i, 3] + b)
        hw = huber_weight(r, huber)
        count += 1
        buf[i, B_R] = r
        buf[i, B_HW] = hw
        buf[i, B_KU] = ku
        buf[i, B_KV] = kv
        buf[i, B_DX] = c1
        buf[i, B_DY] = c2
        buf[i, B_IDN] = idn
        buf[i, B_XN] = xn
        buf[i, B_YN] = yn
        if abs(r) > cutoff:
            energy += max_energy
            n_sat += 1
            buf[i, B_RHO] = max_energy
            buf[i, B_STATE] = STATE_SATURATED
        else:
            rho = huber_energy(r, hw)
            energy += rho
            buf[i, B_RHO] = rho
            buf[i, B_STATE] = STATE_ACTIVE
    stats = np.zeros(NSTATS)
    stats[S_ENERGY] = energy
    stats[S_COUNT] = count
    stats[S_FLOW_T] = shift_t / (n_shift + 0.1)
    stats[S_FLOW_R] = 0.0
    stats[S_FLOW_RT] = shift_rt / (n_shift + 0.1)
    stats[S_SATURATED] = n_sat / count if count > 0 else 1.0
    return stats


@njit(cache=True, nogil=True, error_model="numpy")
def flownorm_factors_from_buffer(
    buf: np.ndarray, flow_uv: np.ndarray, sigma: float, literal: bool
) -> np.ndarray:
    """FlowNorm factors (N,) of the active points of ``buf`` (others 1); flow_uv: (N, 2) p°."""
    n = buf.shape[0]
    s = np.ones(n)
    for i in range(n):
        if buf[i, B_STATE] != STATE_ACTIVE:
            continue
        if literal:
            s[i] = flownorm_factor_literal(
                buf[i, B_R], buf[i, B_DX], buf[i, B_DY], buf[i, B_KU], buf[i, B_KV],
                flow_uv[i, 0], flow_uv[i, 1], sigma,
            )
        else:
            s[i] = flownorm_factor(
                buf[i, B_R], buf[i, B_DX], buf[i, B_DY], buf[i, B_KU], buf[i, B_KV],
                flow_uv[i, 0], flow_uv[i, 1], sigma,
            )
    return s


@njit(cache=True, nogil=True, error_model="numpy")
def weighted_energy(buf: np.ndarray, s: np.ndarray) -> tuple[float, float]:
    """``(Σ s_i ρ_i, Σ s_i)`` over counted points (active and saturated) of ``buf``."""
    e = 0.0
    n = 0.0
    for i in range(buf.shape[0]):
        if buf[i, B_STATE] != STATE_OUT:
            e += s[i] * buf[i, B_RHO]
            n += s[i]
    return e, n


@njit(cache=True, nogil=True, error_model="numpy")
def accumulate_normal_equations(
    points: np.ndarray, buf: np.ndarray, s: np.ndarray, cam: np.ndarray, affine: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``H = Σ s·w·JᵀJ`` (8,8) and ``g = Σ s·w·Jᵀr`` (8,) over the active points (unscaled).

    Parameter order (v, ω, α, β); w is the Huber weight stored in ``buf``.
    """
    fx = cam[0]
    fy = cam[1]
    a = math.exp(affine[0])
    H = np.zeros((8, 8))
    g = np.zeros(8)
    J = np.empty(8)
    for i in range(buf.shape[0]):
        if buf[i, B_STATE] != STATE_ACTIVE:
            continue
        j0, j1, j2, j3, j4, j5 = pose_jacobian(
            buf[i, B_DX], buf[i, B_DY], buf[i, B_XN], buf[i, B_YN], buf[i, B_IDN], fx, fy
        )
        J[0] = j0
        J[1] = j1
        J[2] = j2
        J[3] = j3
        J[4] = j4
        J[5] = j5
        J[6] = -a * points[i, 3]
        J[7] = -1.0
        wt = s[i] * buf[i, B_HW]
        r = buf[i, B_R]
        for p in range(8):
            wj = wt * J[p]
            g[p] += wj * r
            for q in range(p, 8):
                H[p, q] += wj * J[q]
    for p in range(8):
        for q in range(p):
            H[p, q] = H[q, p]
    return H, g


@njit(cache=True, nogil=True, error_model="numpy")
def solve_spd(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve the small system A x = b by Gaussian elimination with partial pivoting.

    A singular A gives non-finite entries (the caller treats them as a zero step, as DSO).
    """
    n = A.shape[0]
    M = A.copy()
    x = b.copy()
    for k in range(n):
        piv = k
        best = abs(M[k, k])
        for i in range(k + 1, n):
            if abs(M[i, k]) > best:
                best = abs(M[i, k])
                piv = i
        if piv != k:
            for j in range(n):
                tmp = M[k, j]
                M[k, j] = M[piv, j]
                M[piv, j] = tmp
            tmp = x[k]
            x[k] = x[piv]
            x[piv] = tmp
        d = M[k, k]
        for i in range(k + 1, n):
            f = M[i, k] / d
            for j in range(k, n):
                M[i, j] -= f * M[k, j]
            x[i] -= f * x[k]
    for k in range(n - 1, -1, -1):
        acc = x[k]
        for j in range(k + 1, n):
            acc -= M[k, j] * x[j]
        x[k] = acc / M[k, k]
    return x


@njit(cache=True, nogil=True, error_model="numpy")
def lm_step(
    H: np.ndarray,
    g: np.ndarray,
    lam: float,
    scales: np.ndarray,
    optimize_affine: np.ndarray,
    lambda_extrapolation_limit: float,
) -> tuple[np.ndarray, np.ndarray]:
    """One damped step in DSO's scaled parameters: returns ``(inc, inc_scaled)`` (8,) each.

    ``H' = S H S`` and ``g' = S g`` with ``S = diag(scales)``; ``(H' + λ diag H') inc = −g'``;
    a fixed affine parameter gets a zero increment; below the λ limit the step is stretched by
    ``(limit/λ)^¼``; ``inc_scaled = S·inc`` is what is applied (zero if non-finite).
    """
    Hs = np.empty((8, 8))
    gs = np.empty(8)
    for p in range(8):
        gs[p] = -g[p] * scales[p]
        for q in range(8):
            Hs[p, q] = H[p, q] * scales[p] * scales[q]
    for p in range(8):
        Hs[p, p] *= 1.0 + lam
    for k in range(2):
        if not optimize_affine[k]:
            idx = 6 + k
            for q in range(8):
                Hs[idx, q] = 0.0
                Hs[q, idx] = 0.0
            Hs[idx, idx] = 1.0
            gs[idx] = 0.0
    inc = solve_spd(Hs, gs)
    if lam < lambda_extrapolation_limit:
        inc *= math.sqrt(math.sqrt(lambda_extrapolation_limit / lam))
    inc_scaled = inc * scales
    if not math.isfinite(inc_scaled.sum()):
        inc_scaled[:] = 0.0
    return inc, inc_scaled


@njit(cache=True, nogil=True, error_model="numpy")
def apply_increment(
    T: np.ndarray, affine: np.ndarray, inc_scaled: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(exp(δ)·T, affine + δ_aff)`` for the scaled increment (8,) = (v, ω, α, β)."""
    xi = np.empty(6)
    for k in range(6):
        xi[k] = inc_scaled[k]
    T_new = se3_exp(xi) @ T
    aff_new = np.empty(2)
    aff_new[0] = affine[0] + inc_scaled[6]
    aff_new[1] = affine[1] + inc_scaled[7]
    return T_new, aff_new


@njit(cache=True, nogil=True, error_model="numpy")
def _normalised(e: float, n: float) -> float:
    """E/N, +inf when nothing was counted (so any step with counted points is better)."""
    return e / n if n > 0.0 else np.inf


@njit(cache=True, nogil=True, error_model="numpy")
def lm_level(
    points: np.ndarray,
    img3: np.ndarray,
    cam: np.ndarray,
    T: np.ndarray,
    affine: np.ndarray,
    params: np.ndarray,
    scales: np.ndarray,
    optimize_affine: np.ndarray,
    flow_uv: np.ndarray,
    flow_mode: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg–Marquardt on one pyramid level (DSO ``trackNewestCoarse`` inner loop).

    params (12,) float64: ``(cutoff, huber, max_iterations, lambda_init, lambda_accept,
    lambda_reject, lambda_extrapolation_limit, inc_break, sigma, flow_stats,
    saturation_fraction, max_cutoff_repeat)``; sigma is the flow
    uncertainty in level pixels (used when ``flow_mode != FLOW_NONE``), flow_stats (0/1) asks
    for the keyframe flow indicators (level 0). flow_uv: (N, 2) flow positions p° (ignored
    with FLOW_NONE). scales (8,): DSO's parameter scaling; optimize_affine (2,) bool: (α, β).

    Returns ``(T, affine, stats (NSTATS,) at the result, info (4,) = (iterations, accepted,
    cutoff_repeat, weighted rmse))``. The cutoff is doubled while more than 60 % of the counted
    points saturate (up to ×50), as DSO; the caller repeats the level once when that happened.
    """
    cutoff = params[0]
    huber = params[1]
    max_iterations = int(params[2])
    lam = params[3]
    lam_accept = params[4]
    lam_reject = params[5]
    lam_limit = params[6]
    inc_break = params[7]
    sigma = params[8]
    flow_stats = params[9] != 0.0
    sat_fraction = params[10]
    max_repeat = params[11]
    n = points.shape[0]
    buf = np.empty((n, NBUF))
    buf_new = np.empty((n, NBUF))
    repeat = 1.0
    stats = warp_residuals(points, img3, cam, T, affine, cutoff, huber, flow_stats, buf)
    while stats[S_SATURATED] > sat_fraction and repeat < max_repeat:
        repeat *= 2.0
        stats = warp_residuals(
            points, img3, cam, T, affine, cutoff * repeat, huber, flow_stats, buf
        )
    level_cutoff = cutoff * repeat

    # IRLS (flownorm.md §1): the FlowNorm factors s are computed once at the linearisation
    # point and held fixed for the trial step: the accept test compares Σ s·ρ(r) before and
    # after the step with the *same* s. The unweighted energy would reject exactly the steps
    # FlowNorm exists to make (moving towards the flow while down-weighted residuals still
    # grow), and recomputing s at the trial point would reward steps that merely turn the
    # residuals' descent directions away from the flow. s is recomputed after each accepted
    # step (the next linearisation point).
    if flow_mode == FLOW_NONE:
        s = np.ones(n)
    else:
        s = flownorm_factors_from_buffer(buf, flow_uv, sigma, flow_mode == FLOW_LITERAL)
    e_old, n_old = weighted_energy(buf, s)
    H, g = accumulate_normal_equations(points, buf, s, cam, affine)
    iterations = 0
    accepted = 0
    for _ in range(max_iterations):
        iterations += 1
        inc, inc_scaled = lm_step(H, g, lam, scales, optimize_affine, lam_limit)
        T_new, aff_new = apply_increment(T, affine, inc_scaled)
        stats_new = warp_residuals(
            points, img3, cam, T_new, aff_new, level_cutoff, huber, flow_stats, buf_new
        )
        e_new, n_new = weighted_energy(buf_new, s)
        if _normalised(e_new, n_new) < _normalised(e_old, n_old):
            tmp = buf
            buf = buf_new
            buf_new = tmp
            T = T_new
            affine = aff_new
            stats = stats_new
            if flow_mode != FLOW_NONE:
                s = flownorm_factors_from_buffer(buf, flow_uv, sigma, flow_mode == FLOW_LITERAL)
            e_old, n_old = weighted_energy(buf, s)
            H, g = accumulate_normal_equations(points, buf, s, cam, affine)
            lam *= lam_accept
            accepted += 1
        else:
            lam *= lam_reject
            if lam < lam_limit:
                lam = lam_limit
        if not (math.sqrt((inc * inc).sum()) > inc_break):
            break
    info = np.empty(4)
    info[0] = iterations
    info[1] = accepted
    info[2] = repeat
    info[3] = math.sqrt(e_old / n_old) if n_old > 0 else np.nan
    return T, affine, stats, info
