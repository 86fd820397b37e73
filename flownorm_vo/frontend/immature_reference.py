"""Plain numpy/Python twins of the immature-point kernels, for tests.

Slow (Python loop per point and per step), written for clarity: every step of
:func:`flownorm_vo.frontend.immature.trace_kernel` spelled out once more without numba.
"""

from __future__ import annotations

import math

import numpy as np

from flownorm_vo.frontend.immature import (
    MAX_SEARCH_STEPS,
    ImmaturePoints,
    TraceSettings,
    TraceStatus,
    _target_img3,
    epipolar_transfer,
)
from flownorm_vo.frontend.pattern import PATTERN


def _sample(img3: np.ndarray, x: float, y: float) -> tuple[float, float, float] | None:
    """Bilinear [I, dx, dy] at (x, y), or None outside [0, W−1) × [0, H−1) / non-finite."""
    h, w = img3.shape[:2]
    if not (x >= 0.0 and y >= 0.0 and x < w - 1 and y < h - 1):
        return None
    ix = math.floor(x)
    iy = math.floor(y)
    fx = x - ix
    fy = y - iy
    patch = img3[iy : iy + 2, ix : ix + 2].astype(np.float64)
    wts = np.array([[(1 - fx) * (1 - fy), fx * (1 - fy)], [(1 - fx) * fy, fx * fy]])
    out = np.einsum("ij,ijc->c", wts, patch)
    if not np.all(np.isfinite(out)):
        return None
    return float(out[0]), float(out[1]), float(out[2])


def _huber_weight(r: float, th: float) -> float:
    return 1.0 if abs(r) < th else th / abs(r)


def _div(a: float, b: float) -> float:
    """IEEE quotient (±inf / NaN for a zero divisor), as C++ float division."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return float(np.float64(a) / np.float64(b))


def _trace_point(
    p: ImmaturePoints, i: int, img3: np.ndarray, KRKi: np.ndarray, Kt: np.ndarray,
    aff: tuple[float, float], s: TraceSettings, max_search: float, first_search: float,
    rot: np.ndarray,
) -> None:
    """Trace point i (DSO ``traceOn``), writing its fields of ``p``."""
    h, w = img3.shape[:2]
    m = s.border_margin

    def inside(x: float, y: float) -> bool:
        return m < x < w - m - 1.0 and m < y < h - m - 1.0

    def finish(status: TraceStatus, interval: float, lu: float = -1.0, lv: float = -1.0) -> None:
        p.status[i] = status
        p.last_pixel_interval[i] = interval
        p.last_u[i] = lu
        p.last_v[i] = lv

    if p.status[i] == TraceStatus.OOB:
        return
    if not math.isfinite(p.energy_th[i]):
        p.status[i] = TraceStatus.OOB
        return
    u, v = float(p.u[i]), float(p.v[i])
    pr = [KRKi[r, 0] * u + KRKi[r, 1] * v + KRKi[r, 2] for r in range(3)]
    imin = float(p.idepth_min[i])
    imax = float(p.idepth_max[i])

    def project(rho: float) -> tuple[float, float, float]:
        z = pr[2] + Kt[2] * rho
        return _div(pr[0] + Kt[0] * rho, z), _div(pr[1] + Kt[1] * rho, z), z

    umin, vmin, zmin = project(imin)
    if not inside(umin, vmin):
        return finish(TraceStatus.OOB, 0.0)
    bounded = math.isfinite(imax)
    if bounded:
        umax, vmax, _ = project(imax)
        if not inside(umax, vmax):
            return finish(TraceStatus.OOB, 0.0)
        dist = math.sqrt((umin - umax) ** 2 + (vmin - vmax) ** 2)
        if dist < s.slack_interval:
            return finish(TraceStatus.SKIPPED, dist, 0.5 * (umin + umax), 0.5 * (vmin + vmax))
    else:
        dist = first_search
        u01, v01, _ = project(0.01)
        ex, ey = u01 - umin, v01 - vmin
        norm = math.sqrt(ex * ex + ey * ey)
        if not norm > 1e-12:
            return finish(TraceStatus.SKIPPED, math.inf)
        umax = umin + dist * ex / norm
        vmax = vmin + dist * ey / norm
        if not inside(umax, vmax):
            return finish(TraceStatus.OOB, 0.0)
    if not (imin < 0.0 or 0.75 < zmin < 1.5):
        return finish(TraceStatus.OOB, 0.0)
    # a: gradient energy along the line direction d, b: across it (d rotated by 90°)
    ddx = s.step_size * (umax - umin)
    ddy = s.step_size * (vmax - vmin)
    gxx, gxy, gyy = (float(g) for g in p.grad_h[i])
    ga = ddx * ddx * gxx + 2.0 * ddx * ddy * gxy + ddy * ddy * gyy
    gb = ddy * ddy * gxx - 2.0 * ddx * ddy * gxy + ddx * ddx * gyy
    err_px = 0.2 + 0.2 * _div(ga + gb, ga)
    if err_px * s.min_improvement_factor > dist and bounded:
        return finish(TraceStatus.BADCONDITION, dist, 0.5 * (umin + umax), 0.5 * (vmin + vmax))
    if err_px > 10.0:
        err_px = 10.0
    dxn, dyn = _div(ddx, dist), _div(ddy, dist)
    if bounded:
        dist = min(dist, max_search)
    n_steps = min(int(1.9999 + dist / s.step_size), MAX_SEARCH_STEPS)
    shift = umin * 1000.0 - math.floor(umin * 1000.0)
    if not (math.isfinite(dxn) and math.isfinite(dyn)):
        return finish(TraceStatus.OOB, 0.0)
    expected = [aff[0] * float(c) + aff[1] for c in p.host_color[i]]

    def search_energy(x: float, y: float) -> float:
        e = 0.0
        for k in range(rot.shape[0]):
            smp = _sample(img3, x + rot[k, 0], y + rot[k, 1])
            if smp is None:
                e += 1e5
                continue
            r = smp[0] - expected[k]
            hw = _huber_weight(r, s.huber_th)
            e += hw * r * r * (2.0 - hw)
        return e

    # step positions by repeated addition, as the kernel walks the line
    xs, ys = [], []
    x, y = umin - shift * dxn, vmin - shift * dyn
    for _ in range(n_steps):
        xs.append(x)
        ys.append(y)
        x += dxn
        y += dyn
    errors = np.array([search_energy(xs[j], ys[j]) for j in range(n_steps)])
    best_idx = int(np.argmin(errors))
    best_e = float(errors[best_idx])
    bu, bv = xs[best_idx], ys[best_idx]
    far = np.abs(np.arange(n_steps) - best_idx) > s.min_trace_test_radius
    second = min(1e10, float(errors[far].min())) if far.any() else 1e10
    new_quality = second / max(best_e, 1e-12)
    if new_quality < p.quality[i] or n_steps > 10:
        p.quality[i] = new_quality
    ubak, vbak, gn_step, step_back = bu, bv, 1.0, 0.0
    if s.gn_iterations > 0:
        best_e = 1e5
    wts = [float(c) for c in p.weights[i]]
    for _ in range(s.gn_iterations):
        hh, bb, e = 1.0, 0.0, 0.0
        for k in range(rot.shape[0]):
            smp = _sample(img3, bu + rot[k, 0], bv + rot[k, 1])
            if smp is None:
                e += 1e5
                continue
            r = smp[0] - expected[k]
            dr = dxn * smp[1] + dyn * smp[2]
            hw = _huber_weight(r, s.huber_th)
            hh += hw * dr * dr
            bb += hw * r * dr
            e += wts[k] * wts[k] * hw * r * r * (2.0 - hw)
        if e > best_e:
            gn_step *= 0.5
            step_back *= 0.5
            bu, bv = ubak + step_back * dxn, vbak + step_back * dyn
        else:
            st = min(max(-gn_step * bb / hh, -0.5), 0.5)
            if not math.isfinite(st):
                st = 0.0
            ubak, vbak, step_back = bu, bv, st
            bu, bv = bu + st * dxn, bv + st * dyn
            best_e = e
        if abs(step_back) < s.gn_threshold:
            break
    if not best_e < float(p.energy_th[i]) * s.extra_slack_on_th:
        was_outlier = p.status[i] == TraceStatus.OUTLIER
        return finish(TraceStatus.OOB if was_outlier else TraceStatus.OUTLIER, 0.0)
    # invert the projection along the axis the line runs most along
    axis = 0 if dxn * dxn > dyn * dyn else 1
    best = (bu, bv)[axis]
    step = (dxn, dyn)[axis]
    ends = [
        _div(pr[2] * c - pr[axis], Kt[axis] - Kt[2] * c)
        for c in (best - err_px * step, best + err_px * step)
    ]
    new_min, new_max = min(ends), max(ends)
    if not (math.isfinite(new_min) and math.isfinite(new_max)) or new_max < 0.0:
        return finish(TraceStatus.OUTLIER, 0.0)
    p.idepth_min[i] = new_min
    p.idepth_max[i] = new_max
    finish(TraceStatus.GOOD, 2.0 * err_px, bu, bv)


def trace(
    points: ImmaturePoints,
    target: np.ndarray,
    K: np.ndarray,
    T_target_host: np.ndarray,
    affine: tuple[float, float] = (1.0, 0.0),
    settings: TraceSettings | None = None,
) -> None:
    """Twin of :func:`flownorm_vo.frontend.immature.trace` (same arguments, in place)."""
    s = settings or TraceSettings()
    img3 = _target_img3(target)
    h, w = img3.shape[:2]
    KRKi, Kt = epipolar_transfer(K, T_target_host)
    rot = np.array(
        [
            [KRKi[0, 0] * px + KRKi[0, 1] * py, KRKi[1, 0] * px + KRKi[1, 1] * py]
            for px, py in PATTERN.tolist()
        ]
    )
    first = s.max_pix_search if s.first_max_pix_search is None else s.first_max_pix_search
    for i in range(len(points)):
        _trace_point(
            points, i, img3, KRKi, Kt, affine, s, s.max_pix_search * (w + h),
            first * (w + h), rot,
        )
