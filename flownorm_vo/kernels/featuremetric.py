"""Feature-metric alignment kernels: the frame tracker's LM on C-channel feature maps.

Model (BA-Net-style direct alignment in feature space; the geometry is the photometric
kernel's, :mod:`flownorm_vo.kernels.photometric`):

    p', ρ', x_n, y_n = project_inverse_depth(R·K_l⁻¹, t, u, v, ρ)      as the photometric kernel
    r_c    = F_t,c(p') − F_h,c(p)        c = 0..C−1; no affine brightness in feature space
    ∂r_c/∂δ = pose_jacobian(∇F_t,c(p'), x_n, y_n, ρ')                  δ = (v, ω), left increment

One residual vector per point and level (no 8-pixel pattern: the features already pool a
neighbourhood, and the pattern costs 8× per point; docs/featuremetric.md has the timing).

Robust weight on the residual *norm*: w = min(1, k/|r|), energy w·|r|²·(2 − w) (DSO's Huber
form with |r| for r), so a point is an inlier or an outlier as a whole and the weighting does not
depend on how the channels are mixed (a learned extractor's channels are an arbitrary basis).
|r| > cutoff saturates as in the photometric kernel.

The C channels enter the normal equations only through the per-point sums

    G = Σ_c ∇F_c ∇F_cᵀ (2×2 structure tensor)   and   b = Σ_c r_c ∇F_c (2,)

because ∂r_c/∂δ = Aᵀ∇F_c with the 2×6 projection Jacobian A (rows: ``pose_jacobian`` of the
unit gradients): Σ_c J_cᵀJ_c = AᵀGA and Σ_c J_cᵀ r_c = Aᵀb. The warp stores G and b per point, so
accumulation costs the same for any C. FlowNorm's descent direction generalises to
x = −Σ_c r_c ∇F_c = −b (the steepest-descent direction of ½|r|² in the image plane; for C = 1 it
is the photometric −e·∇I), and the cone test is :func:`flownorm_vo.kernels.flownorm.flownorm_factor`
with e = 1 and g = b.

Buffers (N, NBUF) float64 share the photometric column layout for the columns both have
(B_KU, B_KV, B_IDN, B_XN, B_YN, B_RHO, B_STATE), so ``photometric.weighted_energy`` applies; B_R
holds |r|, B_BX/B_BY hold b, B_GXX/B_GXY/B_GYY hold G.

Convention:
    poses are 4×4 float64 ``T_target_host``; ``cam = (fx, fy, cx, cy)`` of the level; points are
    (N, ≥3) float64 rows ``(u, v, idepth, ...)`` in level pixels; host features (N, C) float64;
    a feature level is (H, W, C, 3) float32 ``[F_c, dF_c/dx, dF_c/dy]``, C-contiguous.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from flownorm_vo.kernels import photometric as ph
from flownorm_vo.kernels.flownorm import flownorm_factor, flownorm_factor_literal
from flownorm_vo.kernels.photometric import (
    camera_pieces,
    huber_energy,
    huber_weight,
    pose_jacobian,
    project_inverse_depth,
)

# Buffer columns (shared indices with kernels/photometric.py where the meaning is shared).
B_R = ph.B_R  # residual norm |r|
B_HW = ph.B_HW  # Huber weight on |r|
B_KU = ph.B_KU  # projected u'
B_KV = ph.B_KV  # projected v'
B_BX = ph.B_DX  # b_x = Σ_c r_c dF_c/dx at p'
B_BY = ph.B_DY  # b_y = Σ_c r_c dF_c/dy
B_IDN = ph.B_IDN  # target inverse depth ρ'
B_XN = ph.B_XN
B_YN = ph.B_YN
B_RHO = ph.B_RHO  # robust energy (saturated: the maximal energy), 0 when not counted
B_STATE = ph.B_STATE
B_GXX = 11  # G = Σ_c ∇F_c ∇F_cᵀ
B_GXY = 12
B_GYY = 13
NBUF = 14

# Statistics: the photometric layout (S_FLOW_* stay 0 here; the tracker fills them).
S_ENERGY = ph.S_ENERGY
S_COUNT = ph.S_COUNT
S_SATURATED = ph.S_SATURATED
NSTATS = ph.NSTATS

FLOW_NONE = ph.FLOW_NONE
FLOW_NORM = ph.FLOW_NORM
FLOW_LITERAL = ph.FLOW_LITERAL


@njit(cache=True, nogil=True, error_model="numpy")
def feature_level(feat: np.ndarray) -> np.ndarray:
    """Interleaved (H, W, C, 3) float32 ``[F_c, dF_c/dx, dF_c/dy]`` of a (H, W, C) feature map.

    Central differences as the image pyramid's ``level_image``; the one-pixel border gets zero
    gradient (no tracked sample reads it).
    """
    h, w, c = feat.shape
    out = np.zeros((h, w, c, 3), dtype=np.float32)
    half = np.float32(0.5)
    for y in range(h):
        for x in range(w):
            for k in range(c):
                out[y, x, k, 0] = feat[y, x, k]
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            for k in range(c):
                out[y, x, k, 1] = half * (feat[y, x + 1, k] - feat[y, x - 1, k])
                out[y, x, k, 2] = half * (feat[y + 1, x, k] - feat[y - 1, x, k])
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def bilinear_features(fimg: np.ndarray, x: float, y: float, out: np.ndarray) -> None:
    """Bilinear sample of all C×3 values of ``fimg`` at (x, y) into ``out`` (C, 3) float64.

    Requires ``0 ≤ x < W−1`` and ``0 ≤ y < H−1`` (the caller checks bounds).
    """
    ix = math.floor(x)
    iy = math.floor(y)
    fx = x - ix
    fy = y - iy
    w00 = (1.0 - fx) * (1.0 - fy)
    w10 = fx * (1.0 - fy)
    w01 = (1.0 - fx) * fy
    w11 = fx * fy
    c = fimg.shape[2]
    for k in range(c):
        for j in range(3):
            out[k, j] = (
                w00 * fimg[iy, ix, k, j]
                + w10 * fimg[iy, ix + 1, k, j]
                + w01 * fimg[iy + 1, ix, k, j]
                + w11 * fimg[iy + 1, ix + 1, k, j]
            )


@njit(cache=True, nogil=True, error_model="numpy")
def sample_features(fimg: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, C, 3) float64 at (N,) positions; outside ``[0, W−1)×[0, H−1)``: NaN."""
    n = xs.shape[0]
    h, w, c = fimg.shape[0], fimg.shape[1], fimg.shape[2]
    out = np.empty((n, c, 3))
    for i in range(n):
        if xs[i] >= 0.0 and ys[i] >= 0.0 and xs[i] < w - 1 and ys[i] < h - 1:
            bilinear_features(fimg, xs[i], ys[i], out[i])
        else:
            out[i, :, :] = np.nan
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def warp_residuals(
    points: np.ndarray,
    host_feat: np.ndarray,
    fimg: np.ndarray,
    cam: np.ndarray,
    T: np.ndarray,
    cutoff: float,
    huber: float,
    buf: np.ndarray,
) -> np.ndarray:
    """Residual vectors of all points at pose T; fills ``buf`` and returns stats (NSTATS,).

    A point counts if its projection lies in ``(2, W−3) × (2, H−3)``, ρ' > 0 and the sample is
    finite (the photometric kernel's bounds). |r| > cutoff saturates: the maximal energy
    2k·cutoff − k², left out of the normal equations.
    """
    n = points.shape[0]
    h = fimg.shape[0]
    w = fimg.shape[1]
    c = fimg.shape[2]
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    RKi, t = camera_pieces(cam, T)
    max_energy = 2.0 * huber * cutoff - huber * huber
    sample = np.empty((c, 3))
    energy = 0.0
    count = 0
    n_sat = 0
    for i in range(n):
        ku, kv, idn, xn, yn = project_inverse_depth(
            RKi, t, points[i, 0], points[i, 1], points[i, 2], fx, fy, cx, cy
        )
        buf[i, B_STATE] = ph.STATE_OUT
        buf[i, B_RHO] = 0.0
        if not (ku > 2.0 and kv > 2.0 and ku < w - 3 and kv < h - 3 and idn > 0.0):
            continue
        bilinear_features(fimg, ku, kv, sample)
        r2 = 0.0
        bx = 0.0
        by = 0.0
        gxx = 0.0
        gxy = 0.0
        gyy = 0.0
        for k in range(c):
            r = sample[k, 0] - host_feat[i, k]
            gx = sample[k, 1]
            gy = sample[k, 2]
            r2 += r * r
            bx += r * gx
            by += r * gy
            gxx += gx * gx
            gxy += gx * gy
            gyy += gy * gy
        if not math.isfinite(r2 + gxx + gyy):
            continue
        rn = math.sqrt(r2)
        hw = huber_weight(rn, huber)
        count += 1
        buf[i, B_R] = rn
        buf[i, B_HW] = hw
        buf[i, B_KU] = ku
        buf[i, B_KV] = kv
        buf[i, B_BX] = bx
        buf[i, B_BY] = by
        buf[i, B_IDN] = idn
        buf[i, B_XN] = xn
        buf[i, B_YN] = yn
        buf[i, B_GXX] = gxx
        buf[i, B_GXY] = gxy
        buf[i, B_GYY] = gyy
        if rn > cutoff:
            energy += max_energy
            n_sat += 1
            buf[i, B_RHO] = max_energy
            buf[i, B_STATE] = ph.STATE_SATURATED
        else:
            rho = huber_energy(rn, hw)
            energy += rho
            buf[i, B_RHO] = rho
            buf[i, B_STATE] = ph.STATE_ACTIVE
    stats = np.zeros(NSTATS)
    stats[S_ENERGY] = energy
    stats[S_COUNT] = count
    stats[S_SATURATED] = n_sat / count if count > 0 else 1.0
    return stats


@njit(cache=True, nogil=True, error_model="numpy")
def flownorm_factors_from_buffer(
    buf: np.ndarray, flow_uv: np.ndarray, sigma: float, literal: bool
) -> np.ndarray:
    """FlowNorm factors (N,) of the active points (others 1), descent direction x = −b.

    flownorm_factor(e, g, ...) uses x = −e·g, so e = 1 and g = b = Σ_c r_c ∇F_c give the
    feature-metric x; the cone geometry (v = p° − p', θ0 from σ) is the photometric one.
    ``literal`` selects the paper's printed cases (TEST/BENCHMARK ONLY).
    """
    n = buf.shape[0]
    s = np.ones(n)
    for i in range(n):
        if buf[i, B_STATE] != ph.STATE_ACTIVE:
            continue
        if literal:
            s[i] = flownorm_factor_literal(
                1.0, buf[i, B_BX], buf[i, B_BY], buf[i, B_KU], buf[i, B_KV],
                flow_uv[i, 0], flow_uv[i, 1], sigma,
            )
        else:
            s[i] = flownorm_factor(
                1.0, buf[i, B_BX], buf[i, B_BY], buf[i, B_KU], buf[i, B_KV],
                flow_uv[i, 0], flow_uv[i, 1], sigma,
            )
    return s


@njit(cache=True, nogil=True, error_model="numpy")
def accumulate_normal_equations(
    buf: np.ndarray, s: np.ndarray, cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``H = Σ s·w·Σ_c J_cᵀJ_c`` (6,6) and ``g = Σ s·w·Σ_c J_cᵀ r_c`` (6,) over active points.

    Parameter order (v, ω). Uses J_c = gx_c·a_x + gy_c·a_y with a_x, a_y the pose Jacobians of the
    unit gradients, so the channel sums are H_i = G_xx a_x a_xᵀ + G_xy (a_x a_yᵀ + a_y a_xᵀ) +
    G_yy a_y a_yᵀ and g_i = b_x a_x + b_y a_y.
    """
    fx = cam[0]
    fy = cam[1]
    H = np.zeros((6, 6))
    g = np.zeros(6)
    ax = np.empty(6)
    ay = np.empty(6)
    for i in range(buf.shape[0]):
        if buf[i, B_STATE] != ph.STATE_ACTIVE:
            continue
        xn = buf[i, B_XN]
        yn = buf[i, B_YN]
        idn = buf[i, B_IDN]
        a0, a1, a2, a3, a4, a5 = pose_jacobian(1.0, 0.0, xn, yn, idn, fx, fy)
        ax[0], ax[1], ax[2], ax[3], ax[4], ax[5] = a0, a1, a2, a3, a4, a5
        a0, a1, a2, a3, a4, a5 = pose_jacobian(0.0, 1.0, xn, yn, idn, fx, fy)
        ay[0], ay[1], ay[2], ay[3], ay[4], ay[5] = a0, a1, a2, a3, a4, a5
        wt = s[i] * buf[i, B_HW]
        gxx = wt * buf[i, B_GXX]
        gxy = wt * buf[i, B_GXY]
        gyy = wt * buf[i, B_GYY]
        bx = wt * buf[i, B_BX]
        by = wt * buf[i, B_BY]
        for p in range(6):
            g[p] += bx * ax[p] + by * ay[p]
            for q in range(p, 6):
                H[p, q] += (gxx * ax[p] * ax[q] + gxy * (ax[p] * ay[q] + ay[p] * ax[q])
                            + gyy * ay[p] * ay[q])
    for p in range(6):
        for q in range(p):
            H[p, q] = H[q, p]
    return H, g


@njit(cache=True, nogil=True, error_model="numpy")
def lm_step(
    H: np.ndarray, g: np.ndarray, lam: float, scales: np.ndarray, lambda_extrapolation_limit: float
) -> tuple[np.ndarray, np.ndarray]:
    """One damped pose step: the photometric :func:`~flownorm_vo.kernels.photometric.lm_step`
    with the affine parameters held fixed. Returns ``(inc, inc_scaled)`` (6,) each.

    scales (6,): DSO's parameter scaling of (v, ω).
    """
    H8 = np.zeros((8, 8))
    g8 = np.zeros(8)
    s8 = np.ones(8)
    for p in range(6):
        g8[p] = g[p]
        s8[p] = scales[p]
        for q in range(6):
            H8[p, q] = H[p, q]
    fixed = np.zeros(2, dtype=np.bool_)
    inc, inc_scaled = ph.lm_step(H8, g8, lam, s8, fixed, lambda_extrapolation_limit)
    return inc[:6].copy(), inc_scaled[:6].copy()


@njit(cache=True, nogil=True, error_model="numpy")
def lm_level(
    points: np.ndarray,
    host_feat: np.ndarray,
    fimg: np.ndarray,
    cam: np.ndarray,
    T: np.ndarray,
    params: np.ndarray,
    scales: np.ndarray,
    flow_uv: np.ndarray,
    flow_mode: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg–Marquardt on one feature level (the photometric ``lm_level`` without affine).

    params (12,): the photometric layout ``(cutoff, huber, max_iterations, lambda_init,
    lambda_accept, lambda_reject, lambda_extrapolation_limit, inc_break, sigma, flow_stats,
    saturation_fraction, max_cutoff_repeat)`` in feature units (flow_stats is ignored: the
    keyframe indicators are geometric and the tracker takes them from the photometric kernel).
    scales (6,). flow_uv (N, 2) flow positions p° (ignored with FLOW_NONE).

    Returns ``(T, stats (NSTATS,) at the result, info (4,) = (iterations, accepted,
    cutoff_repeat, weighted rmse))``. Same cutoff doubling and IRLS FlowNorm (factors fixed
    within a trial step, recomputed at each accepted point) as the photometric kernel.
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
    sat_fraction = params[10]
    max_repeat = params[11]
    n = points.shape[0]
    buf = np.empty((n, NBUF))
    buf_new = np.empty((n, NBUF))
    repeat = 1.0
    stats = warp_residuals(points, host_feat, fimg, cam, T, cutoff, huber, buf)
    while stats[S_SATURATED] > sat_fraction and repeat < max_repeat:
        repeat *= 2.0
        stats = warp_residuals(points, host_feat, fimg, cam, T, cutoff * repeat, huber, buf)
    level_cutoff = cutoff * repeat
    literal = flow_mode == FLOW_LITERAL
    # IRLS as the photometric lm_level (flownorm.md §1): s fixed within a trial step.
    if flow_mode == FLOW_NONE:
        s = np.ones(n)
    else:
        s = flownorm_factors_from_buffer(buf, flow_uv, sigma, literal)
    e_old, n_old = ph.weighted_energy(buf, s)
    H, g = accumulate_normal_equations(buf, s, cam)
    zero_aff = np.zeros(2)
    iterations = 0
    accepted = 0
    for _ in range(max_iterations):
        iterations += 1
        inc, inc_scaled = lm_step(H, g, lam, scales, lam_limit)
        inc8 = np.zeros(8)
        inc8[:6] = inc_scaled
        T_new, _ = ph.apply_increment(T, zero_aff, inc8)
        stats_new = warp_residuals(points, host_feat, fimg, cam, T_new, level_cutoff, huber,
                                   buf_new)
        e_new, n_new = ph.weighted_energy(buf_new, s)
        if ph._normalised(e_new, n_new) < ph._normalised(e_old, n_old):
            tmp = buf
            buf = buf_new
            buf_new = tmp
            T = T_new
            stats = stats_new
            if flow_mode != FLOW_NONE:
                s = flownorm_factors_from_buffer(buf, flow_uv, sigma, literal)
            e_old, n_old = ph.weighted_energy(buf, s)
            H, g = accumulate_normal_equations(buf, s, cam)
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
    return T, stats, info
