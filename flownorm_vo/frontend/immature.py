"""Immature points: candidate points whose inverse depth is found by epipolar search.

A keyframe's selected pixels start as *immature points* with an inverse-depth interval
``[idepth_min, idepth_max]`` (``[0, NaN]`` at creation: anywhere from infinity to the camera).
Each later frame projects both interval ends into the target image, searches the epipolar
segment between them in 1-pixel steps with the 8-pixel pattern (Huber energy, relative affine
brightness), refines the best step with up to 3 Gauss-Newton steps along the line and replaces
the interval by the one spanned by ``best ± errorInPixel`` where
``errorInPixel = 0.2 + 0.2·(a + b)/a`` grows when the host gradient runs across the line
(``a``: gradient energy along the line, ``b``: across it). Points with a small interval and a
distinct minimum (quality = second-best / best energy > 3) are ready to become active points
of the window BA. This is DSO's ``ImmaturePoint::traceOn`` (settings in reference.md §3.1
"Immature-point tracing", §3.4 "Points"), written anew.

Differences from DSO:
  * an exactly degenerate epipolar line (zero translation for an unbounded interval, or a
    point at the epipole) gives SKIPPED with an infinite pixel interval instead of DSO's OOB
    through NaN arithmetic, so a pure rotation does not kill fresh points;
  * pattern samples that leave the image count as non-finite (energy 1e5) instead of reading
    past the border; the quality ratio guards a zero best energy.

Convention:
    ``T_target_host`` (4,4) maps host-camera to target-camera coordinates; inverse depth is
    ``1/z`` of the host camera (a host pixel's 3-D point is ``K⁻¹(u, v, 1)/idepth``); the
    affine brightness ``(a, b)`` is relative host→target: ``I_target ≈ a·I_host + b``
    (reference.md §3.4 "Brightness model"). DSO's pixel convention; all at pyramid level 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from enum import IntEnum

import numpy as np
from numba import njit

from flownorm_vo.frontend.pattern import GRADIENT_WEIGHT_C, PATTERN, host_pattern
from flownorm_vo.kernels.image import bilinear3


class TraceStatus(IntEnum):
    """Result of the last trace (DSO's ``ImmaturePointStatus``, same codes)."""

    GOOD = 0  # traced successfully, interval updated
    OOB = 1  # out of bounds (or outlier twice): never traced again
    OUTLIER = 2  # energy above threshold
    SKIPPED = 3  # interval already < slack in this frame: not traced, interval kept
    BADCONDITION = 4  # gradient mostly across the epipolar line: not traced
    UNINITIALIZED = 5  # never traced


_GOOD = np.int8(TraceStatus.GOOD)
_OOB = np.int8(TraceStatus.OOB)
_OUTLIER = np.int8(TraceStatus.OUTLIER)
_SKIPPED = np.int8(TraceStatus.SKIPPED)
_BADCONDITION = np.int8(TraceStatus.BADCONDITION)

MAX_SEARCH_STEPS = 99  # DSO keeps the step energies in a 100-entry buffer


@dataclass(frozen=True)
class TraceSettings:
    """DSO's immature-point tracing settings (``setting_trace_*``, reference.md §3.1)."""

    max_pix_search: float = 0.027  # search length ≤ max_pix_search·(w + h) pixels
    # the first trace's (unbounded interval) length; None: max_pix_search, as in DSO
    first_max_pix_search: float | None = None
    step_size: float = 1.0  # discrete search step along the line (px)
    gn_iterations: int = 3  # Gauss-Newton refinements of the best step
    gn_threshold: float = 0.1  # stop GN when the step is below this (px)
    extra_slack_on_th: float = 1.2  # outlier if energy ≥ energy_th · this
    slack_interval: float = 1.5  # SKIPPED when the interval projects shorter (px)
    min_improvement_factor: float = 2.0  # BADCONDITION when errorInPixel·this > interval
    min_trace_test_radius: int = 2  # second best excludes ±this many steps of the best
    huber_th: float = 9.0  # setting_huberTH (intensity units)
    border_margin: float = 4.0  # projections must satisfy margin < u < w − margin − 1

    def first_search_px(self, w: int, h: int) -> float:
        """Search length (px) of a first trace, whose interval is unbounded."""
        first = self.first_max_pix_search
        return (self.max_pix_search if first is None else first) * (w + h)


@dataclass
class ImmaturePoints:
    """Immature points of one host keyframe, one array per field (structure of arrays).

    Attributes (N points):
        u, v: (N,) float32 level-0 host pixel.
        idepth_min, idepth_max: (N,) float32 inverse-depth interval; ``idepth_max`` is NaN
            (unbounded) until the first successful trace.
        host_color: (N, 8) float32 host intensities at the pattern pixels.
        weights: (N, 8) float32 gradient weights ``sqrt(c/(c + |∇I|²))``.
        grad_h: (N, 3) float32 ``[Σgx², Σgx·gy, Σgy²]`` of the host gradient over the pattern.
        quality: (N,) float32 second-best / best search energy (10000 at creation).
        status: (N,) int8 :class:`TraceStatus` code of the last trace.
        last_pixel_interval: (N,) float32 length (px) of the interval in the last target
            (−1 before the first trace, 0 after OOB/OUTLIER, inf for a degenerate line).
        last_u, last_v: (N,) float32 last traced target pixel (−1 when none).
        energy_th: (N,) float32 outlier threshold ``8·outlierTH·overallEnergyTHWeight²``.
        point_type: (N,) float32 selection level type (1, 2, 4) from the selection map.
    """

    u: np.ndarray
    v: np.ndarray
    idepth_min: np.ndarray
    idepth_max: np.ndarray
    host_color: np.ndarray
    weights: np.ndarray
    grad_h: np.ndarray
    quality: np.ndarray
    status: np.ndarray
    last_pixel_interval: np.ndarray
    last_u: np.ndarray
    last_v: np.ndarray
    energy_th: np.ndarray
    point_type: np.ndarray

    def __len__(self) -> int:
        return int(self.u.shape[0])

    @classmethod
    def from_selection(
        cls,
        host_image: np.ndarray,
        dx: np.ndarray,
        dy: np.ndarray,
        mask: np.ndarray,
        outlier_th: float = 12.0**2,
        overall_energy_th_weight: float = 1.0,
    ) -> ImmaturePoints:
        """Create points at the nonzero pixels of a selection map.

        host_image, dx, dy: (H, W) float32 level-0 host intensity and gradients; mask: (H, W)
        uint8 selection map (0 = not selected, else the point type, as
        :class:`~flownorm_vo.frontend.pixel_selection.PixelSelector` returns). Pixels whose
        pattern leaves the image or reads non-finite values are dropped (DSO deletes points
        with a NaN ``energyTH``). Points come in row-major pixel order.
        """
        img = np.ascontiguousarray(host_image, dtype=np.float32)
        gx = np.ascontiguousarray(dx, dtype=np.float32)
        gy = np.ascontiguousarray(dy, dtype=np.float32)
        mask = np.asarray(mask)
        if img.ndim != 2 or gx.shape != img.shape or gy.shape != img.shape:
            raise ValueError(
                f"host image and gradients must be equal (H, W) arrays, got {img.shape}, "
                f"{gx.shape}, {gy.shape}"
            )
        if mask.shape != img.shape:
            raise ValueError(f"selection mask shape {mask.shape} != image shape {img.shape}")
        ys, xs = np.nonzero(mask)
        u = xs.astype(np.float32)
        v = ys.astype(np.float32)
        color, weights, grad_h, valid = host_pattern(img, gx, gy, u, v, PATTERN, GRADIENT_WEIGHT_C)
        keep = np.flatnonzero(valid)
        n = keep.shape[0]
        energy_th = float(PATTERN.shape[0]) * outlier_th * overall_energy_th_weight**2
        return cls(
            u=np.ascontiguousarray(u[keep]),
            v=np.ascontiguousarray(v[keep]),
            idepth_min=np.zeros(n, dtype=np.float32),
            idepth_max=np.full(n, np.nan, dtype=np.float32),
            host_color=np.ascontiguousarray(color[keep]),
            weights=np.ascontiguousarray(weights[keep]),
            grad_h=np.ascontiguousarray(grad_h[keep]),
            quality=np.full(n, 10000.0, dtype=np.float32),
            status=np.full(n, TraceStatus.UNINITIALIZED, dtype=np.int8),
            last_pixel_interval=np.full(n, -1.0, dtype=np.float32),
            last_u=np.full(n, -1.0, dtype=np.float32),
            last_v=np.full(n, -1.0, dtype=np.float32),
            energy_th=np.full(n, energy_th, dtype=np.float32),
            point_type=np.ascontiguousarray(mask[ys[keep], xs[keep]].astype(np.float32)),
        )

    def subset(self, index: np.ndarray) -> ImmaturePoints:
        """New points holding the rows ``index`` (int indices or a bool mask) of every field."""
        return ImmaturePoints(
            **{f.name: np.ascontiguousarray(getattr(self, f.name)[index]) for f in fields(self)}
        )

    def copy(self) -> ImmaturePoints:
        """Deep copy (tracing updates in place)."""
        return ImmaturePoints(**{f.name: getattr(self, f.name).copy() for f in fields(self)})


def _target_img3(target: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
    """Interleaved (H, W, 3) float32 ``[I, dx, dy]`` from an img3 array or three (H, W) arrays."""
    if isinstance(target, np.ndarray) and target.ndim == 3:
        if target.shape[2] != 3:
            raise ValueError(f"target img3 must be (H, W, 3), got {target.shape}")
        return np.ascontiguousarray(target, dtype=np.float32)
    parts = list(target)
    if len(parts) != 3 or any(np.shape(p) != np.shape(parts[0]) for p in parts):
        raise ValueError(
            "target must be an (H, W, 3) array or three equal (H, W) arrays [I, dx, dy]"
        )
    return np.ascontiguousarray(np.stack(parts, axis=-1), dtype=np.float32)


def epipolar_transfer(K: np.ndarray, T_target_host: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(KRKi (3,3), Kt (3,))`` float64: a host pixel p with inverse depth ρ maps to the target
    pixel of ``KRKi·(u, v, 1) + Kt·ρ`` (homogeneous), DSO's ``hostToFrame_KRKi`` / ``_Kt``."""
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T_target_host, dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"K must be (3, 3) and T_target_host (4, 4), got {K.shape}, {T.shape}")
    KRKi = K @ T[:3, :3] @ np.linalg.inv(K)
    Kt = K @ T[:3, 3]
    return np.ascontiguousarray(KRKi), np.ascontiguousarray(Kt)


@njit(cache=True, nogil=True)
def _sample(img3: np.ndarray, x: float, y: float) -> tuple[float, float, float, bool]:
    """Bilinear [I, dx, dy] at (x, y); ok=False outside ``[0, W−1) × [0, H−1)`` or non-finite."""
    h = img3.shape[0]
    w = img3.shape[1]
    if not (x >= 0.0 and y >= 0.0 and x < w - 1 and y < h - 1):
        return 0.0, 0.0, 0.0, False
    a, b, c = bilinear3(img3, x, y)
    return a, b, c, bool(np.isfinite(a) and np.isfinite(b) and np.isfinite(c))


@njit(cache=True, nogil=True)
def _div(a: float, b: float) -> float:
    """IEEE quotient a/b (±inf, NaN on zero divisors) without numba's ZeroDivisionError."""
    if b != 0.0:
        return a / b
    if a == 0.0 or a != a:
        return np.nan
    return np.inf if (a > 0.0) == (np.copysign(1.0, b) > 0.0) else -np.inf


@njit(cache=True, nogil=True)
def _inside(x: float, y: float, w: int, h: int, margin: float) -> bool:
    return x > margin and y > margin and x < w - margin - 1.0 and y < h - margin - 1.0


@njit(cache=True, nogil=True)
def trace_kernel(
    u: np.ndarray,
    v: np.ndarray,
    idepth_min: np.ndarray,
    idepth_max: np.ndarray,
    host_color: np.ndarray,
    weights: np.ndarray,
    grad_h: np.ndarray,
    quality: np.ndarray,
    status: np.ndarray,
    last_pixel_interval: np.ndarray,
    last_u: np.ndarray,
    last_v: np.ndarray,
    energy_th: np.ndarray,
    img3: np.ndarray,
    KRKi: np.ndarray,
    Kt: np.ndarray,
    aff_a: float,
    aff_b: float,
    pattern: np.ndarray,
    max_search: float,
    first_search: float,
    step_size: float,
    slack_interval: float,
    min_improvement: float,
    gn_iterations: int,
    gn_threshold: float,
    extra_slack: float,
    huber_th: float,
    test_radius: int,
    margin: float,
) -> np.ndarray:
    """Trace all points of one host in one target (in place); returns (6,) int64 status counts.

    Arrays as in :class:`ImmaturePoints`; img3: (H, W, 3) float32 target ``[I, dx, dy]``;
    KRKi (3,3), Kt (3,) float64 from :func:`epipolar_transfer`; max_search: the longest search
    of a bounded interval, first_search of an unbounded one (the first trace), in pixels.
    """
    n = u.shape[0]
    h = img3.shape[0]
    w = img3.shape[1]
    npat = pattern.shape[0]
    counts = np.zeros(6, dtype=np.int64)
    errors = np.empty(MAX_SEARCH_STEPS + 1)
    # the pattern rotates with the in-plane part of the host→target rotation
    rot = np.empty((npat, 2))
    for k in range(npat):
        rot[k, 0] = KRKi[0, 0] * pattern[k, 0] + KRKi[0, 1] * pattern[k, 1]
        rot[k, 1] = KRKi[1, 0] * pattern[k, 0] + KRKi[1, 1] * pattern[k, 1]
    for i in range(n):
        if status[i] == _OOB:
            counts[_OOB] += 1
            continue
        if not np.isfinite(energy_th[i]):
            status[i] = _OOB
            counts[_OOB] += 1
            continue
        prx = KRKi[0, 0] * u[i] + KRKi[0, 1] * v[i] + KRKi[0, 2]
        pry = KRKi[1, 0] * u[i] + KRKi[1, 1] * v[i] + KRKi[1, 2]
        prz = KRKi[2, 0] * u[i] + KRKi[2, 1] * v[i] + KRKi[2, 2]
        imin = float(idepth_min[i])
        imax = float(idepth_max[i])
        zmin = prz + Kt[2] * imin
        umin = _div(prx + Kt[0] * imin, zmin)
        vmin = _div(pry + Kt[1] * imin, zmin)
        if not _inside(umin, vmin, w, h, margin):
            last_u[i] = -1.0
            last_v[i] = -1.0
            last_pixel_interval[i] = 0.0
            status[i] = _OOB
            counts[_OOB] += 1
            continue
        bounded = np.isfinite(imax)
        if bounded:
            zmax = prz + Kt[2] * imax
            umax = _div(prx + Kt[0] * imax, zmax)
            vmax = _div(pry + Kt[1] * imax, zmax)
            if not _inside(umax, vmax, w, h, margin):
                last_u[i] = -1.0
                last_v[i] = -1.0
                last_pixel_interval[i] = 0.0
                status[i] = _OOB
                counts[_OOB] += 1
                continue
            dist = np.sqrt((umin - umax) ** 2 + (vmin - vmax) ** 2)
            if dist < slack_interval:
                last_u[i] = 0.5 * (umin + umax)
                last_v[i] = 0.5 * (vmin + vmax)
                last_pixel_interval[i] = dist
                status[i] = _SKIPPED
                counts[_SKIPPED] += 1
                continue
        else:
            dist = first_search
            z01 = prz + Kt[2] * 0.01
            ex = _div(prx + Kt[0] * 0.01, z01) - umin
            ey = _div(pry + Kt[1] * 0.01, z01) - vmin
            norm = np.sqrt(ex * ex + ey * ey)
            if not norm > 1e-12:  # no translation: the line carries no depth information
                last_u[i] = -1.0
                last_v[i] = -1.0
                last_pixel_interval[i] = np.inf
                status[i] = _SKIPPED
                counts[_SKIPPED] += 1
                continue
            umax = umin + dist * ex / norm
            vmax = vmin + dist * ey / norm
            if not _inside(umax, vmax, w, h, margin):
                last_u[i] = -1.0
                last_v[i] = -1.0
                last_pixel_interval[i] = 0.0
                status[i] = _OOB
                counts[_OOB] += 1
                continue
        # a large depth change (scale change of the patch) makes the pattern comparison invalid
        if not (imin < 0.0 or (zmin > 0.75 and zmin < 1.5)):
            last_u[i] = -1.0
            last_v[i] = -1.0
            last_pixel_interval[i] = 0.0
            status[i] = _OOB
            counts[_OOB] += 1
            continue
        # expected localisation error (px) from the gradient along / across the line
        ddx = step_size * (umax - umin)
        ddy = step_size * (vmax - vmin)
        gxx = float(grad_h[i, 0])
        gxy = float(grad_h[i, 1])
        gyy = float(grad_h[i, 2])
        ga = ddx * ddx * gxx + 2.0 * ddx * ddy * gxy + ddy * ddy * gyy
        gb = ddy * ddy * gxx - 2.0 * ddx * ddy * gxy + ddx * ddx * gyy
        err_px = 0.2 + 0.2 * _div(ga + gb, ga)
        if err_px * min_improvement > dist and bounded:
            last_u[i] = 0.5 * (umin + umax)
            last_v[i] = 0.5 * (vmin + vmax)
            last_pixel_interval[i] = dist
            status[i] = _BADCONDITION
            counts[_BADCONDITION] += 1
            continue
        if err_px > 10.0:
            err_px = 10.0
        # discrete search along the line in steps of step_size
        dxn = _div(ddx, dist)
        dyn = _div(ddy, dist)
        if bounded and dist > max_search:  # an unbounded search is first_search long
            umax = umin + max_search * dxn
            vmax = vmin + max_search * dyn
            dist = max_search
        n_steps = int(1.9999 + dist / step_size)
        if n_steps > MAX_SEARCH_STEPS:
            n_steps = MAX_SEARCH_STEPS
        # deterministic sub-step dither of the sampling grid (DSO's randShift)
        shift = umin * 1000.0 - np.floor(umin * 1000.0)
        ptx = umin - shift * dxn
        pty = vmin - shift * dyn
        if not (np.isfinite(dxn) and np.isfinite(dyn)):
            last_u[i] = -1.0
            last_v[i] = -1.0
            last_pixel_interval[i] = 0.0
            status[i] = _OOB
            counts[_OOB] += 1
            continue
        best_e = 1e10
        best_idx = -1
        bu = 0.0
        bv = 0.0
        for s in range(n_steps):
            e = 0.0
            for k in range(npat):
                val, _gx, _gy, ok = _sample(img3, ptx + rot[k, 0], pty + rot[k, 1])
                if not ok:
                    e += 1e5
                    continue
                r = val - (aff_a * host_color[i, k] + aff_b)
                ar = abs(r)
                hw = 1.0 if ar < huber_th else huber_th / ar
                e += hw * r * r * (2.0 - hw)
            errors[s] = e
            if e < best_e:
                best_e = e
                best_idx = s
                bu = ptx
                bv = pty
            ptx += dxn
            pty += dyn
        second = 1e10
        for s in range(n_steps):
            far = s < best_idx - test_radius or s > best_idx + test_radius
            if far and errors[s] < second:
                second = errors[s]
        new_quality = second / max(best_e, 1e-12)
        if new_quality < quality[i] or n_steps > 10:
            quality[i] = new_quality
        # Gauss-Newton along the line, with step halving when the energy rises
        ubak = bu
        vbak = bv
        gn_step = 1.0
        step_back = 0.0
        if gn_iterations > 0:
            best_e = 1e5
        for _it in range(gn_iterations):
            hh = 1.0
            bb = 0.0
            e = 0.0
            for k in range(npat):
                val, gx, gy, ok = _sample(img3, bu + rot[k, 0], bv + rot[k, 1])
                if not ok:
                    e += 1e5
                    continue
                r = val - (aff_a * host_color[i, k] + aff_b)
                dr = dxn * gx + dyn * gy
                ar = abs(r)
                hw = 1.0 if ar < huber_th else huber_th / ar
                hh += hw * dr * dr
                bb += hw * r * dr
                wk = float(weights[i, k])
                e += wk * wk * hw * r * r * (2.0 - hw)
            if e > best_e:
                gn_step *= 0.5
                step_back *= 0.5
                bu = ubak + step_back * dxn
                bv = vbak + step_back * dyn
            else:
                st = -gn_step * bb / hh
                if st < -0.5:
                    st = -0.5
                elif st > 0.5:
                    st = 0.5
                if not np.isfinite(st):
                    st = 0.0
                ubak = bu
                vbak = bv
                step_back = st
                bu += st * dxn
                bv += st * dyn
                best_e = e
            if abs(step_back) < gn_threshold:
                break
        if not best_e < energy_th[i] * extra_slack:
            last_u[i] = -1.0
            last_v[i] = -1.0
            last_pixel_interval[i] = 0.0
            if status[i] == _OUTLIER:
                status[i] = _OOB
                counts[_OOB] += 1
            else:
                status[i] = _OUTLIER
                counts[_OUTLIER] += 1
            continue
        # new interval: invert the projection at best ± err_px along the dominant axis
        if dxn * dxn > dyn * dyn:
            x0 = bu - err_px * dxn
            x1 = bu + err_px * dxn
            new_min = _div(prz * x0 - prx, Kt[0] - Kt[2] * x0)
            new_max = _div(prz * x1 - prx, Kt[0] - Kt[2] * x1)
        else:
            y0 = bv - err_px * dyn
            y1 = bv + err_px * dyn
            new_min = _div(prz * y0 - pry, Kt[1] - Kt[2] * y0)
            new_max = _div(prz * y1 - pry, Kt[1] - Kt[2] * y1)
        if new_min > new_max:
            tmp = new_min
            new_min = new_max
            new_max = tmp
        if not (np.isfinite(new_min) and np.isfinite(new_max)) or new_max < 0.0:
            last_u[i] = -1.0
            last_v[i] = -1.0
            last_pixel_interval[i] = 0.0
            status[i] = _OUTLIER
            counts[_OUTLIER] += 1
            continue
        idepth_min[i] = new_min
        idepth_max[i] = new_max
        last_pixel_interval[i] = 2.0 * err_px
        last_u[i] = bu
        last_v[i] = bv
        status[i] = _GOOD
        counts[_GOOD] += 1
    return counts


def trace(
    points: ImmaturePoints,
    target: np.ndarray | Sequence[np.ndarray],
    K: np.ndarray,
    T_target_host: np.ndarray,
    affine: tuple[float, float] = (1.0, 0.0),
    settings: TraceSettings | None = None,
) -> None:
    """Trace every point of one host keyframe in one target frame, updating ``points`` in place.

    target: level-0 target as an (H, W, 3) float32 ``[I, dx, dy]`` array (``Pyramid.img3[0]``)
    or three (H, W) float32 arrays ``[I, dx, dy]``; K: (3,3) level-0 intrinsics shared by host
    and target; T_target_host: (4,4) host→target pose; affine: relative ``(a, b)`` with
    ``I_target ≈ a·I_host + b``. Status counts: :func:`status_counts`.

    Convention: ``T_target_host = inv(T_world_target) @ T_world_host``.
    """
    s = settings or TraceSettings()
    img3 = _target_img3(target)
    h, w = img3.shape[:2]
    KRKi, Kt = epipolar_transfer(K, T_target_host)
    p = points
    trace_kernel(
        p.u, p.v, p.idepth_min, p.idepth_max, p.host_color, p.weights, p.grad_h, p.quality,
        p.status, p.last_pixel_interval, p.last_u, p.last_v, p.energy_th,
        img3, KRKi, Kt, float(affine[0]), float(affine[1]), PATTERN,
        s.max_pix_search * (w + h), s.first_search_px(w, h), s.step_size, s.slack_interval,
        s.min_improvement_factor,
        int(s.gn_iterations), s.gn_threshold, s.extra_slack_on_th, s.huber_th,
        int(s.min_trace_test_radius), s.border_margin,
    )


def status_counts(points: ImmaturePoints) -> dict[str, int]:
    """Number of points per :class:`TraceStatus` name (for per-frame stats)."""
    codes = np.bincount(points.status.astype(np.int64), minlength=len(TraceStatus))
    return {st.name: int(codes[st.value]) for st in TraceStatus}


def idepth_estimate(points: ImmaturePoints) -> np.ndarray:
    """(N,) float32 inverse-depth estimate: the middle of the interval (NaN if unbounded)."""
    return (0.5 * (points.idepth_min + points.idepth_max)).astype(np.float32)


def can_activate(
    points: ImmaturePoints, max_pixel_interval: float = 8.0, min_quality: float = 3.0
) -> np.ndarray:
    """(N,) bool: DSO's ``canActivate`` test of ``activatePointsMT``.

    Last status GOOD, SKIPPED, BADCONDITION or OOB; last pixel interval < ``max_pixel_interval``;
    quality > ``min_quality``; ``idepth_min + idepth_max > 0`` (finite).
    """
    st = points.status
    status_ok = (
        (st == _GOOD) | (st == _SKIPPED) | (st == _BADCONDITION) | (st == _OOB)
    )
    with np.errstate(invalid="ignore"):
        depth_sum = points.idepth_min + points.idepth_max
        return (
            status_ok
            & (points.last_pixel_interval < max_pixel_interval)
            & (points.quality > min_quality)
            & np.isfinite(depth_sum)
            & (depth_sum > 0)
        )


def activation_candidates(
    points: ImmaturePoints, max_pixel_interval: float = 8.0, min_quality: float = 3.0
) -> np.ndarray:
    """(M,) int64 indices of the points ready to activate (:func:`can_activate`).

    The caller still applies DSO's distance-map spacing test (``CoarseDistanceMap``).
    """
    return np.flatnonzero(can_activate(points, max_pixel_interval, min_quality)).astype(np.int64)


def removal_mask(
    points: ImmaturePoints,
    host_marginalized: bool = False,
    max_pixel_interval: float = 8.0,
    min_quality: float = 3.0,
) -> np.ndarray:
    """(N,) bool: points DSO deletes during activation.

    Never bounded (``idepth_max`` not finite) or OUTLIER on the last trace; or not activatable
    and either OOB or on a host about to be marginalised.
    """
    st = points.status
    dead = ~np.isfinite(points.idepth_max) | (st == _OUTLIER)
    inactive = ~can_activate(points, max_pixel_interval, min_quality)
    return dead | (inactive & ((st == _OOB) | bool(host_marginalized)))
