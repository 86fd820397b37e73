"""Numpy twins of :mod:`flownorm_vo.kernels.photometric` (readable, vectorised, slow).

Each function mirrors the kernel of the same name and is compared against it in the tests;
the tracker runs on them with ``impl="numpy"`` (the speed comparison of
``scripts/bench_tracker.py``).
"""

from __future__ import annotations

import math

import numpy as np

from flownorm_vo.geometry.lie import se3_exp
from flownorm_vo.kernels import photometric as ph
from flownorm_vo.kernels.flownorm_reference import flownorm_factors
from flownorm_vo.kernels.image_reference import sample_bilinear3


def _camera_pieces(cam: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    fx, fy, cx, cy = cam
    K_inv = np.array([[1 / fx, 0, -cx / fx], [0, 1 / fy, -cy / fy], [0, 0, 1.0]])
    return T[:3, :3] @ K_inv, T[:3, 3].copy()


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
    """Twin of :func:`flownorm_vo.kernels.photometric.warp_residuals`."""
    h, w = img3.shape[:2]
    fx, fy, cx, cy = cam
    RKi, t = _camera_pieces(cam, T)
    u, v, idepth, ref = points.T
    q = RKi @ np.stack([u, v, np.ones_like(u)]) + t[:, None] * idepth
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = q[0] / q[2]
        yn = q[1] / q[2]
        idn = idepth / q[2]
    ku = fx * xn + cx
    kv = fy * yn + cy
    inside = (ku > 2) & (kv > 2) & (ku < w - 3) & (kv < h - 3) & (idn > 0)
    c = np.full((len(u), 3), np.nan)
    c[inside] = sample_bilinear3(img3, ku[inside], kv[inside])
    counted = inside & np.isfinite(c[:, 0])
    r = c[:, 0] - (math.exp(affine[0]) * ref + affine[1])
    a = np.abs(r)
    with np.errstate(divide="ignore", invalid="ignore"):
        hw = np.where(a <= huber, 1.0, huber / a)
    max_energy = 2 * huber * cutoff - huber * huber
    sat = counted & (a > cutoff)
    act = counted & ~sat
    rho = np.where(sat, max_energy, np.where(act, hw * r * r * (2 - hw), 0.0))
    buf[:, ph.B_STATE] = np.where(act, ph.STATE_ACTIVE, np.where(sat, ph.STATE_SATURATED, 0.0))
    buf[:, ph.B_RHO] = rho
    for col, val in (
        (ph.B_R, r), (ph.B_HW, hw), (ph.B_KU, ku), (ph.B_KV, kv), (ph.B_DX, c[:, 1]),
        (ph.B_DY, c[:, 2]), (ph.B_IDN, idn), (ph.B_XN, xn), (ph.B_YN, yn),
    ):
        buf[counted, col] = val[counted]
    stats = np.zeros(ph.NSTATS)
    count = int(counted.sum())
    stats[ph.S_ENERGY] = rho.sum()
    stats[ph.S_COUNT] = count
    stats[ph.S_SATURATED] = sat.sum() / count if count > 0 else 1.0
    if flow_stats:
        sel = counted & (np.arange(len(u)) % 32 == 0)
        us, vs, ids = u[sel], v[sel], idepth[sel]
        rx, ry = (us - cx) / fx, (vs - cy) / fy
        st = 0.0
        for sgn in (1.0, -1.0):
            qz = 1 + sgn * t[2] * ids
            st += np.sum((fx * (rx + sgn * t[0] * ids) / qz + cx - us) ** 2)
            st += np.sum((fy * (ry + sgn * t[1] * ids) / qz + cy - vs) ** 2)
        q3 = RKi @ np.stack([us, vs, np.ones_like(us)]) - t[:, None] * ids
        srt = np.sum((ku[sel] - us) ** 2 + (kv[sel] - vs) ** 2)
        srt += np.sum((fx * q3[0] / q3[2] + cx - us) ** 2 + (fy * q3[1] / q3[2] + cy - vs) ** 2)
        n_shift = 2 * int(sel.sum())
        stats[ph.S_FLOW_T] = st / (n_shift + 0.1)
        stats[ph.S_FLOW_RT] = srt / (n_shift + 0.1)
    return stats


def residual_jacobians(
    points: np.ndarray, buf: np.ndarray, cam: np.ndarray, affine: np.ndarray
) -> np.ndarray:
    """Jacobians (N, 8) ∂r/∂(v, ω, α, β) of every point from its buffer row (dense form)."""
    fx, fy = cam[0], cam[1]
    dxf = buf[:, ph.B_DX] * fx
    dyf = buf[:, ph.B_DY] * fy
    xn, yn, idn = buf[:, ph.B_XN], buf[:, ph.B_YN], buf[:, ph.B_IDN]
    J = np.empty((len(points), 8))
    J[:, 0] = idn * dxf
    J[:, 1] = idn * dyf
    J[:, 2] = -idn * (xn * dxf + yn * dyf)
    J[:, 3] = -(xn * yn * dxf + (1 + yn * yn) * dyf)
    J[:, 4] = (1 + xn * xn) * dxf + xn * yn * dyf
    J[:, 5] = xn * dyf - yn * dxf
    J[:, 6] = -math.exp(affine[0]) * points[:, 3]
    J[:, 7] = -1.0
    return J


def accumulate_normal_equations(
    points: np.ndarray, buf: np.ndarray, s: np.ndarray, cam: np.ndarray, affine: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Twin of :func:`flownorm_vo.kernels.photometric.accumulate_normal_equations`: dense JᵀWJ."""
    act = buf[:, ph.B_STATE] == ph.STATE_ACTIVE
    J = residual_jacobians(points[act], buf[act], cam, affine)
    wt = s[act] * buf[act, ph.B_HW]
    H = J.T @ (wt[:, None] * J)
    g = J.T @ (wt * buf[act, ph.B_R])
    return H, g


def flownorm_factors_from_buffer(
    buf: np.ndarray, flow_uv: np.ndarray, sigma: float, literal: bool
) -> np.ndarray:
    """Twin of :func:`flownorm_vo.kernels.photometric.flownorm_factors_from_buffer`."""
    s = np.ones(len(buf))
    act = buf[:, ph.B_STATE] == ph.STATE_ACTIVE
    b = buf[act]
    s[act] = flownorm_factors(
        b[:, ph.B_R], b[:, ph.B_DX], b[:, ph.B_DY], b[:, ph.B_KU], b[:, ph.B_KV],
        flow_uv[act, 0], flow_uv[act, 1], sigma, literal,
    )
    return s


def weighted_energy(buf: np.ndarray, s: np.ndarray) -> tuple[float, float]:
    """Twin of :func:`flownorm_vo.kernels.photometric.weighted_energy`."""
    counted = buf[:, ph.B_STATE] != ph.STATE_OUT
    return float(np.sum(s[counted] * buf[counted, ph.B_RHO])), float(np.sum(s[counted]))


def lm_step(
    H: np.ndarray,
    g: np.ndarray,
    lam: float,
    scales: np.ndarray,
    optimize_affine: np.ndarray,
    lambda_extrapolation_limit: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Twin of :func:`flownorm_vo.kernels.photometric.lm_step`."""
    S = np.diag(scales)
    Hs = S @ H @ S
    gs = -(scales * g)
    Hs[np.diag_indices(8)] *= 1 + lam
    for k in range(2):
        if not optimize_affine[k]:
            Hs[6 + k, :] = 0
            Hs[:, 6 + k] = 0
            Hs[6 + k, 6 + k] = 1
            gs[6 + k] = 0
    with np.errstate(all="ignore"):
        try:
            inc = np.linalg.solve(Hs, gs)
        except np.linalg.LinAlgError:
            inc = np.full(8, np.nan)
    if lam < lambda_extrapolation_limit:
        inc = inc * math.sqrt(math.sqrt(lambda_extrapolation_limit / lam))
    inc_scaled = inc * scales
    if not np.isfinite(inc_scaled.sum()):
        inc_scaled[:] = 0
    return inc, inc_scaled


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
    """Twin of :func:`flownorm_vo.kernels.photometric.lm_level` (same IRLS reasoning)."""
    (cutoff, huber, max_it, lam, lam_acc, lam_rej, lam_lim, inc_break, sigma, fstats, sat_frac,
     max_repeat) = params
    n = len(points)
    buf = np.zeros((n, ph.NBUF))
    buf_new = np.zeros((n, ph.NBUF))
    repeat = 1.0
    stats = warp_residuals(points, img3, cam, T, affine, cutoff, huber, bool(fstats), buf)
    while stats[ph.S_SATURATED] > sat_frac and repeat < max_repeat:
        repeat *= 2
        stats = warp_residuals(points, img3, cam, T, affine, cutoff * repeat, huber,
                               bool(fstats), buf)
    cut = cutoff * repeat
    literal = flow_mode == ph.FLOW_LITERAL

    def factors(b: np.ndarray) -> np.ndarray:
        if flow_mode == ph.FLOW_NONE:
            return np.ones(n)
        return flownorm_factors_from_buffer(b, flow_uv, sigma, literal)

    s = factors(buf)
    e_old, n_old = weighted_energy(buf, s)
    H, g = accumulate_normal_equations(points, buf, s, cam, affine)
    iterations = accepted = 0
    for _ in range(int(max_it)):
        iterations += 1
        inc, inc_scaled = lm_step(H, g, lam, scales, optimize_affine, lam_lim)
        T_new = se3_exp(np.ascontiguousarray(inc_scaled[:6])) @ T
        aff_new = affine + inc_scaled[6:]
        stats_new = warp_residuals(points, img3, cam, T_new, aff_new, cut, huber, bool(fstats),
                                   buf_new)
        e_new, n_new = weighted_energy(buf_new, s)  # s held fixed: IRLS
        accept = (e_new / n_new if n_new > 0 else np.inf) < (
            e_old / n_old if n_old > 0 else np.inf)
        if accept:
            buf, buf_new = buf_new, buf
            T, affine, stats = T_new, aff_new, stats_new
            s = factors(buf)
            e_old, n_old = weighted_energy(buf, s)
            H, g = accumulate_normal_equations(points, buf, s, cam, affine)
            lam *= lam_acc
            accepted += 1
        else:
            lam = max(lam * lam_rej, lam_lim)
        if not (np.linalg.norm(inc) > inc_break):
            break
    rmse = math.sqrt(e_old / n_old) if n_old > 0 else math.nan
    return T, affine, stats, np.array([iterations, accepted, repeat, rmse], float)
