"""Numpy reference twins of :mod:`flownorm_vo.kernels.featuremetric` (readable, vectorised, slow).

The twins compute the normal equations densely, one row per (point, channel) residual, instead
of the kernels' per-point structure tensor, so comparing them also checks that reduction. The
feature tracker runs on them with ``impl="numpy"``.
"""

from __future__ import annotations

import math

import numpy as np

from flownorm_vo.geometry.lie import se3_exp
from flownorm_vo.kernels import featuremetric as fm
from flownorm_vo.kernels import flownorm_reference as fn_ref
from flownorm_vo.kernels import image_reference as kimage_ref
from flownorm_vo.kernels import photometric as ph
from flownorm_vo.kernels import photometric_reference as ph_ref


def feature_level(feat: np.ndarray) -> np.ndarray:
    """Twin of :func:`flownorm_vo.kernels.featuremetric.feature_level`."""
    f = feat.astype(np.float32)
    out = np.zeros((*f.shape, 3), np.float32)
    out[..., 0] = f
    out[1:-1, 1:-1, :, 1] = np.float32(0.5) * (f[1:-1, 2:] - f[1:-1, :-2])
    out[1:-1, 1:-1, :, 2] = np.float32(0.5) * (f[2:, 1:-1] - f[:-2, 1:-1])
    return out


def sample_features(fimg: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Twin of :func:`flownorm_vo.kernels.featuremetric.sample_features`: (N, C, 3)."""
    h, w, c, _ = fimg.shape
    flat = fimg.reshape(h, w, 3 * c)
    out = kimage_ref.sample_bilinear(flat, xs, ys)
    return out.reshape(len(xs), c, 3)


def project(points: np.ndarray, cam: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, ...]:
    """(u', v', ρ', x_n, y_n) (N,) each of the host points under T (dense form)."""
    fx, fy, cx, cy = cam
    K_inv = np.array([[1 / fx, 0, -cx / fx], [0, 1 / fy, -cy / fy], [0, 0, 1.0]])
    u, v, idepth = points[:, 0], points[:, 1], points[:, 2]
    q = T[:3, :3] @ K_inv @ np.stack([u, v, np.ones_like(u)]) + T[:3, 3:4] * idepth
    with np.errstate(divide="ignore", invalid="ignore"):
        xn, yn, idn = q[0] / q[2], q[1] / q[2], idepth / q[2]
    return fx * xn + cx, fy * yn + cy, idn, xn, yn


def residuals(points: np.ndarray, host_feat: np.ndarray, fimg: np.ndarray, cam: np.ndarray,
              T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inside (N,) bool, r (N, C), samples (N, C, 3)) at pose T; r is NaN where not inside."""
    h, w = fimg.shape[:2]
    ku, kv, idn, _, _ = project(points, cam, T)
    inside = (ku > 2) & (kv > 2) & (ku < w - 3) & (kv < h - 3) & (idn > 0)
    smp = np.full((len(points), fimg.shape[2], 3), np.nan)
    smp[inside] = sample_features(fimg, ku[inside], kv[inside])
    return inside, smp[..., 0] - host_feat, smp


def warp_residuals(points: np.ndarray, host_feat: np.ndarray, fimg: np.ndarray, cam: np.ndarray,
                   T: np.ndarray, cutoff: float, huber: float, buf: np.ndarray) -> np.ndarray:
    """Twin of :func:`flownorm_vo.kernels.featuremetric.warp_residuals`."""
    ku, kv, idn, xn, yn = project(points, cam, T)
    inside, r, smp = residuals(points, host_feat, fimg, cam, T)
    gx, gy = smp[..., 1], smp[..., 2]
    with np.errstate(invalid="ignore"):
        rn = np.sqrt(np.sum(r * r, axis=1))
        gxx, gxy, gyy = (gx * gx).sum(1), (gx * gy).sum(1), (gy * gy).sum(1)
        bx, by = (r * gx).sum(1), (r * gy).sum(1)
    counted = inside & np.isfinite(rn + gxx + gyy)
    with np.errstate(divide="ignore", invalid="ignore"):
        hw = np.where(rn <= huber, 1.0, huber / rn)
    sat = counted & (rn > cutoff)
    act = counted & ~sat
    max_energy = 2 * huber * cutoff - huber * huber
    rho = np.where(sat, max_energy, np.where(act, hw * rn * rn * (2 - hw), 0.0))
    buf[:, fm.B_STATE] = np.where(act, ph.STATE_ACTIVE, np.where(sat, ph.STATE_SATURATED, 0.0))
    buf[:, fm.B_RHO] = rho
    for col, val in ((fm.B_R, rn), (fm.B_HW, hw), (fm.B_KU, ku), (fm.B_KV, kv), (fm.B_BX, bx),
                     (fm.B_BY, by), (fm.B_IDN, idn), (fm.B_XN, xn), (fm.B_YN, yn),
                     (fm.B_GXX, gxx), (fm.B_GXY, gxy), (fm.B_GYY, gyy)):
        buf[counted, col] = val[counted]
    stats = np.zeros(fm.NSTATS)
    count = int(counted.sum())
    stats[fm.S_ENERGY] = rho.sum()
    stats[fm.S_COUNT] = count
    stats[fm.S_SATURATED] = sat.sum() / count if count > 0 else 1.0
    return stats


def residual_jacobians(points: np.ndarray, host_feat: np.ndarray, fimg: np.ndarray,
                       cam: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Dense Jacobians (N, C, 6) ∂r_c/∂(v, ω) from the sampled feature gradients at T."""
    fx, fy = cam[0], cam[1]
    _, _, idn, xn, yn = project(points, cam, T)
    _, _, smp = residuals(points, host_feat, fimg, cam, T)
    dxf = smp[..., 1] * fx
    dyf = smp[..., 2] * fy
    xn, yn, idn = xn[:, None], yn[:, None], idn[:, None]
    J = np.empty((*dxf.shape, 6))
    J[..., 0] = idn * dxf
    J[..., 1] = idn * dyf
    J[..., 2] = -idn * (xn * dxf + yn * dyf)
    J[..., 3] = -(xn * yn * dxf + (1 + yn * yn) * dyf)
    J[..., 4] = (1 + xn * xn) * dxf + xn * yn * dyf
    J[..., 5] = xn * dyf - yn * dxf
    return J


def accumulate_normal_equations(points: np.ndarray, host_feat: np.ndarray, fimg: np.ndarray,
                                cam: np.ndarray, T: np.ndarray, buf: np.ndarray, s: np.ndarray
                                ) -> tuple[np.ndarray, np.ndarray]:
    """Twin of :func:`flownorm_vo.kernels.featuremetric.accumulate_normal_equations`: dense
    ``JᵀWJ`` over every (active point, channel) row, J and r re-sampled at T (buf gives the
    Huber weights and the active set)."""
    act = buf[:, fm.B_STATE] == ph.STATE_ACTIVE
    J = residual_jacobians(points[act], host_feat[act], fimg, cam, T)
    _, r, _ = residuals(points[act], host_feat[act], fimg, cam, T)
    c = J.shape[1]
    wt = np.repeat(s[act] * buf[act, fm.B_HW], c)
    Jd = J.reshape(-1, 6)
    H = Jd.T @ (wt[:, None] * Jd)
    g = Jd.T @ (wt * r.reshape(-1))
    return H, g


def flownorm_factors_from_buffer(points: np.ndarray, host_feat: np.ndarray, fimg: np.ndarray,
                                 cam: np.ndarray, T: np.ndarray, buf: np.ndarray,
                                 flow_uv: np.ndarray, sigma: float, literal: bool) -> np.ndarray:
    """Twin of :func:`flownorm_vo.kernels.featuremetric.flownorm_factors_from_buffer`.

    Computes x = −Σ_c r_c ∇F_c from fresh samples at T and applies the photometric twin's cone
    test with e = 1, g = −x.
    """
    s = np.ones(len(buf))
    act = buf[:, fm.B_STATE] == ph.STATE_ACTIVE
    ku, kv, _, _, _ = project(points[act], cam, T)
    _, r, smp = residuals(points[act], host_feat[act], fimg, cam, T)
    x_desc = -np.stack([(r * smp[..., 1]).sum(1), (r * smp[..., 2]).sum(1)], axis=1)
    s[act] = fn_ref.flownorm_factors(np.ones(len(ku)), -x_desc[:, 0], -x_desc[:, 1], ku, kv,
                                   flow_uv[act, 0], flow_uv[act, 1], sigma, literal)
    return s


def lm_level(points: np.ndarray, host_feat: np.ndarray, fimg: np.ndarray, cam: np.ndarray,
             T: np.ndarray, params: np.ndarray, scales: np.ndarray, flow_uv: np.ndarray,
             flow_mode: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Twin of :func:`flownorm_vo.kernels.featuremetric.lm_level` (same IRLS reasoning)."""
    (cutoff, huber, max_it, lam, lam_acc, lam_rej, lam_lim, inc_break, sigma, _, sat_frac,
     max_repeat) = params
    n = len(points)
    buf = np.zeros((n, fm.NBUF))
    buf_new = np.zeros((n, fm.NBUF))
    repeat = 1.0
    stats = warp_residuals(points, host_feat, fimg, cam, T, cutoff, huber, buf)
    while stats[fm.S_SATURATED] > sat_frac and repeat < max_repeat:
        repeat *= 2
        stats = warp_residuals(points, host_feat, fimg, cam, T, cutoff * repeat, huber, buf)
    cut = cutoff * repeat
    literal = flow_mode == fm.FLOW_LITERAL
    s8 = np.concatenate([scales, [1.0, 1.0]])
    fixed = np.zeros(2, bool)

    def factors(b: np.ndarray, T_at: np.ndarray) -> np.ndarray:
        if flow_mode == fm.FLOW_NONE:
            return np.ones(n)
        return flownorm_factors_from_buffer(points, host_feat, fimg, cam, T_at, b, flow_uv,
                                            sigma, literal)

    def energy(b: np.ndarray, s: np.ndarray) -> tuple[float, float]:
        counted = b[:, fm.B_STATE] != ph.STATE_OUT
        return float(np.sum(s[counted] * b[counted, fm.B_RHO])), float(np.sum(s[counted]))

    s = factors(buf, T)
    e_old, n_old = energy(buf, s)
    H, g = accumulate_normal_equations(points, host_feat, fimg, cam, T, buf, s)
    iterations = accepted = 0
    for _ in range(int(max_it)):
        iterations += 1
        H8 = np.zeros((8, 8))
        H8[:6, :6] = H
        inc, inc_scaled = ph_ref.lm_step(H8, np.concatenate([g, [0.0, 0.0]]), lam, s8, fixed,
                                       lam_lim)
        T_new = se3_exp(np.ascontiguousarray(inc_scaled[:6])) @ T
        stats_new = warp_residuals(points, host_feat, fimg, cam, T_new, cut, huber, buf_new)
        e_new, n_new = energy(buf_new, s)  # s held fixed: IRLS
        if (e_new / n_new if n_new > 0 else np.inf) < (e_old / n_old if n_old > 0 else np.inf):
            buf, buf_new = buf_new, buf
            T, stats = T_new, stats_new
            s = factors(buf, T)
            e_old, n_old = energy(buf, s)
            H, g = accumulate_normal_equations(points, host_feat, fimg, cam, T, buf, s)
            lam *= lam_acc
            accepted += 1
        else:
            lam = max(lam * lam_rej, lam_lim)
        if not (np.linalg.norm(inc) > inc_break):
            break
    rmse = math.sqrt(e_old / n_old) if n_old > 0 else math.nan
    return T, stats, np.array([iterations, accepted, repeat, rmse], float)
