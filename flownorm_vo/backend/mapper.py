"""The mapper: DSO's mapping side of the keyframe window.

For every tracked frame it traces the window's immature points; for a keyframe it
inserts it (marginalising the keyframe DSO's distance score picks when the window is
full), moves active points that left the view to the map, activates converged immature
points with DSO's adaptive spacing and runs the windowed photometric bundle adjustment
(:class:`~flownorm_vo.backend.optimizer.WindowBA`, see docs/backend.md) over the window.
The state it works on is :mod:`flownorm_vo.state`.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from flownorm_vo.backend.optimizer import WindowBA
from flownorm_vo.backend.window import (
    INITIAL_ENERGY_TH,
    build_window,
    linearize,
    point_quality,
)
from flownorm_vo.config import MappingConfig
from flownorm_vo.frontend.activation import distance_map, spacing_select
from flownorm_vo.frontend.brightness import relative_affine
from flownorm_vo.frontend.immature import (
    ImmaturePoints,
    TraceSettings,
    activation_candidates,
    idepth_estimate,
    removal_mask,
    trace,
)
from flownorm_vo.frontend.pixel_selection import PixelSelector
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.geometry.transforms import reproject
from flownorm_vo.priority import lower_thread_priority
from flownorm_vo.state import ActivePoints, FrameShell, Keyframe


def scale_drift_summary(depth_ratios: list[tuple[int, float]]) -> dict[str, Any]:
    """Scale drift the window BAs made, for summary.json: per keyframe the ratio of the
    window's depths after / before its BA and their running product (1 = no drift).

    ``cumulative_min`` / ``cumulative_max`` bound the running product; ``largest_step``
    is the ratio farthest from 1 (as max(r, 1/r)). The product runs over the whole run
    (after a reset the map's scale is a new one anyway; ``losses`` says so).
    """
    if not depth_ratios:
        return {"per_keyframe": [], "cumulative_min": 1.0, "cumulative_max": 1.0,
                "largest_step": 1.0}
    cum, rows = 1.0, []
    lo = hi = 1.0
    for kf, r in depth_ratios:
        cum *= r
        lo, hi = min(lo, cum), max(hi, cum)
        rows.append([int(kf), round(float(r), 5), round(cum, 5)])
    step = max(max(r, 1.0 / r) for _, r in depth_ratios if r > 0)
    return {"per_keyframe": rows, "cumulative_min": lo, "cumulative_max": hi,
            "largest_step": float(step)}


class Mapper:
    """Keeps the keyframe window: immature tracing, activation, marginalisation, BA.

    Active points start with the inverse depth of the immature filter; :meth:`optimize`
    refines them and the window's poses and brightness with the windowed bundle adjustment
    (``mapping.bundle_adjustment``; off, they keep the filter's depths). :attr:`ba` is built
    on the first optimisation; marginalisation folds into its prior from then on.
    """

    def __init__(self, cfg: MappingConfig, K: np.ndarray, width: int, height: int,
                 seed: int) -> None:
        self.cfg = cfg
        self.K = K
        self.Kinv = np.linalg.inv(K)
        self.width = width
        self.height = height
        self.window: list[Keyframe] = []
        self.selector = PixelSelector(seed=seed)
        self.trace_settings = TraceSettings(
            max_pix_search=cfg.trace_max_pix_search,
            first_max_pix_search=cfg.trace_first_max_pix_search or None,
        )
        self.min_act_dist = 2.0
        self.first_keyframe = -1  # frame index of the map's first keyframe (never by distance)
        self.exposure0: float | None = None  # its exposure (ms): the brightness origin
        self.flagged: list[Keyframe] = []  # leave at the end of the next refine (DSO order)
        #: images are photometrically corrected (irradiance ∝ exposure): known exposures then
        #: fix the keyframes' brightness in the BA (run.py clears it for uncorrected data)
        self.photometric_linear = True
        self.map_points: list[np.ndarray] = []  # world points of keyframes that left
        self.ba: WindowBA | None = None
        #: (newest keyframe index, BA depth ratio) per window optimisation: scale drift
        self.depth_ratios: list[tuple[int, float]] = []
        #: ms of the mapping work (either thread): ``trace`` per frame, ``refine`` (prune,
        #: activate, window BA) per keyframe
        self.timings_ms: dict[str, list[float]] = {"trace": [], "refine": []}
        #: graceful degradation (:func:`flownorm_vo.degrade.apply`): frames other than
        #: keyframes are traced, and the LM iterations of the window BA (None: all)
        self.trace_frames = True
        self.ba_iterations: int | None = None
        #: per window keyframe, its active points whose pair into the newest keyframe was
        #: IN at the end of the last BA (empty: no BA ran since the last keyframe)
        self.in_newest: dict[int, np.ndarray] = {}

    # ---------------------------------------------------------------- queries
    def n_active(self) -> int:
        return sum(len(kf.active) for kf in self.window)

    def reference_points(self, ref: Keyframe) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The points the tracker aligns against ``ref`` (the newest keyframe): with
        ``reference_inliers`` and a BA over ``ref`` those whose pair into it was IN (DSO's
        ``makeCoarseDepthL0`` uses only points whose last residual is IN: a point that
        matched its first tracing frame wrongly stays an inlier there, but not in a new
        keyframe), else all active points."""
        masks = self.in_newest if self.cfg.reference_inliers else None
        return self.project_active_into(ref, masks)

    def project_active_into(self, ref: Keyframe, masks: dict[int, np.ndarray] | None = None
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Active points of the window as (u, v, idepth) in the reference keyframe: all, or
        of a keyframe in ``masks`` those its mask selects."""
        us, vs, ds = [], [], []
        T_ref_world = np.linalg.inv(ref.T_world_cam)
        for kf in self.window:
            a = kf.active
            m = masks.get(kf.frame_index) if masks else None
            if m is not None and m.size == len(a):
                a = a.subset(m)
            if len(a) == 0:
                continue
            T = T_ref_world @ kf.T_world_cam
            u, v, d = self._transfer(a.u, a.v, a.idepth, T)
            us.append(u)
            vs.append(v)
            ds.append(d)
        if not us:
            z = np.zeros(0)
            return z, z.copy(), z.copy()
        u, v, d = np.concatenate(us), np.concatenate(vs), np.concatenate(ds)
        ok = (
            np.isfinite(u) & np.isfinite(v) & (d > 0)
            & (u >= 2) & (v >= 2) & (u < self.width - 3) & (v < self.height - 3)
        )
        return u[ok], v[ok], d[ok]

    def _transfer(
        self, u: np.ndarray, v: np.ndarray, idepth: np.ndarray, T_target_host: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return reproject(self.Kinv, self.K, u, v, idepth, T_target_host)

    def world_points(self, include_map: bool = True) -> np.ndarray:
        """(N, 3) world positions of the active points (and of the map that left)."""
        pts = list(self.map_points) if include_map else []
        for kf in self.window:
            pts.append(self._world(kf))
        pts = [p for p in pts if len(p)]
        return np.concatenate(pts) if pts else np.zeros((0, 3))

    def _world(self, kf: Keyframe) -> np.ndarray:
        a = kf.active
        if len(a) == 0:
            return np.zeros((0, 3))
        rays = self.Kinv @ np.stack([a.u, a.v, np.ones_like(a.u)])
        p_cam = rays / a.idepth[None, :]
        R, t = kf.T_world_cam[:3, :3], kf.T_world_cam[:3, 3:4]
        return (R @ p_cam + t).T

    # ---------------------------------------------------------------- updates
    def new_immature(self, pyr: Pyramid) -> ImmaturePoints:
        # the selector looks at levels 0-2; tiny images with fewer levels reuse the coarsest
        levels = [min(lvl, pyr.n_levels - 1) for lvl in range(3)]
        dx = [pyr.img3[lvl][:, :, 1] for lvl in levels]
        dy = [pyr.img3[lvl][:, :, 2] for lvl in levels]
        mask = self.selector.select(dx, dy, self.cfg.immature_density)
        return ImmaturePoints.from_selection(pyr.images[0], dx[0], dy[0], mask)

    def trace_all(self, pyr: Pyramid, T_world_cam: np.ndarray, affine: np.ndarray,
                  keyframe: bool = True) -> None:
        """Trace the immature points of every window keyframe in a new frame (a frame that
        is no keyframe only while :attr:`trace_frames`)."""
        if not (keyframe or self.trace_frames):
            return
        t0 = time.perf_counter()
        T_cam_world = np.linalg.inv(T_world_cam)
        for kf in self.window:
            if len(kf.immature) == 0:
                continue
            T = T_cam_world @ kf.T_world_cam
            alpha, beta = relative_affine(kf.affine, affine)
            trace(kf.immature, pyr.img3[0], self.K, T, (math.exp(alpha), beta),
                  self.trace_settings)
        self.timings_ms["trace"].append((time.perf_counter() - t0) * 1e3)

    def activate(self, newest: Keyframe) -> int:
        """Activate converged immature points, keeping DSO-like spacing in the newest KF."""
        cfg = self.cfg
        n_have = self.n_active()
        ratio = n_have / max(cfg.point_density, 1)
        if ratio < 0.66:
            self.min_act_dist -= 0.8
        elif ratio < 0.8:
            self.min_act_dist -= 0.5
        elif ratio < 0.9:
            self.min_act_dist -= 0.2
        elif ratio < 1.0:
            self.min_act_dist -= 0.1
        if ratio > 1.5:
            self.min_act_dist += 0.8
        elif ratio > 1.3:
            self.min_act_dist += 0.5
        elif ratio > 1.15:
            self.min_act_dist += 0.2
        elif ratio > 1.0:
            self.min_act_dist += 0.1
        self.min_act_dist = float(np.clip(self.min_act_dist, 0.0, 4.0))

        # distance to the existing active points at half resolution (CoarseDistanceMap)
        w1, h1 = self.width // 2, self.height // 2
        occ = np.zeros((h1, w1), bool)
        u, v, _ = self.project_active_into(newest)
        iu = np.clip((u * 0.5).astype(int), 0, w1 - 1)
        occ[np.clip((v * 0.5).astype(int), 0, h1 - 1), iu] = True
        dist = distance_map(occ)
        T_new_world = np.linalg.inv(newest.T_world_cam)
        activated = 0
        picked: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # frame → (sel, idepth)
        masks: dict[int, np.ndarray] = {}  # frame → immature points that stay
        for kf in self.window:
            imm = kf.immature
            if kf is newest or len(imm) == 0:  # the newest keyframe's points are untraced
                continue
            cand = activation_candidates(imm)
            if cand.size:
                d_est = idepth_estimate(imm)[cand].astype(np.float64)
                T = T_new_world @ kf.T_world_cam
                pu, pv, pd = self._transfer(
                    imm.u[cand].astype(np.float64), imm.v[cand].astype(np.float64), d_est, T
                )
                inside = (
                    np.isfinite(pu) & np.isfinite(pv) & (pd > 0)
                    & (pu >= 0) & (pv >= 0) & (pu < self.width - 1) & (pv < self.height - 1)
                )
                xs = np.where(inside, pu * 0.5, -1).astype(np.int64)
                ys = np.where(inside, pv * 0.5, -1).astype(np.int64)
                take = spacing_select(dist, xs, ys, imm.point_type[cand].astype(np.float64),
                                      self.min_act_dist)
                sel = cand[take]
                picked[kf.frame_index] = (sel, d_est[take])
                keep = np.ones(len(imm), bool)
                keep[sel] = False
                # DSO activatePointsMT: a candidate outside the newest keyframe is deleted
                # (else its host keeps "live" points that no frame sees again and is never
                # marginalised by the points-remaining rule)
                keep[cand[~inside]] = False
            else:
                keep = np.ones(len(imm), bool)
            keep &= ~removal_mask(imm)
            masks[kf.frame_index] = keep
        refined = self._refine_candidates(picked) if picked else {}
        for kf in self.window:
            keep = masks.get(kf.frame_index)
            if keep is None:
                continue
            imm = kf.immature
            if kf.frame_index in picked:
                sel, d = picked[kf.frame_index]
                ok, d, retry = refined.get(kf.frame_index, (np.ones(sel.size, bool), d, None))
                kf.active.append(imm.u[sel[ok]], imm.v[sel[ok]], d[ok])
                activated += int(ok.sum())
                if retry is not None:
                    keep[sel[retry]] = True  # not constrained enough yet: stays immature
            kf.immature = imm.subset(keep)
        return activated

    def _refine_candidates(self, picked: dict[int, tuple[np.ndarray, np.ndarray]]
                           ) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """DSO's ``optimizeImmaturePoint`` for the activation candidates: ≤
        ``activation_gn_iterations`` damped Gauss–Newton steps on each point's inverse depth
        over its 8-pattern residuals in every other window keyframe (the BA's
        linearisation, poses fixed). Per host: ``(activate, idepth, retry)`` — activate
        points with ≥ 1 good residual and an inverse-depth Hessian above
        ``activation_min_idepth_h`` (DSO ``minIdepthH_act`` = 100); ``retry``: finite ones
        below it stay immature; the others are deleted."""
        iters = self.cfg.activation_gn_iterations
        if iters <= 0 or len(self.window) < 2:
            return {}
        proxies = []
        for kf in self.window:
            u = v = d = np.zeros(0)
            if kf.frame_index in picked:
                sel, d = picked[kf.frame_index]
                u, v = kf.immature.u[sel].astype(np.float64), kf.immature.v[sel].astype(np.float64)
            proxies.append(SimpleNamespace(
                frame_index=kf.frame_index, T_world_cam=kf.T_world_cam, affine=kf.affine,
                pyramid=kf.pyramid, active=ActivePoints(u, v, np.asarray(d, np.float64))))
        th = np.array([self.ba.energy_th.get(kf.frame_index, INITIAL_ENERGY_TH)
                       if self.ba is not None else INITIAL_ENERGY_TH for kf in self.window])
        prob, kept = build_window(proxies, self.K, th)
        if prob.n_points == 0:
            return {}
        huber = self.cfg.ba_huber
        d = prob.idepth.copy()
        lam = np.full(d.size, 0.1)
        lin = linearize(prob, huber, True, idepth=d)
        e = lin.energy.sum(1)
        for _ in range(iters):
            step = np.zeros_like(d)
            np.divide(-lin.b_d, lin.H_dd * (1.0 + lam), out=step, where=lin.H_dd > 0)
            d_new = np.where(np.isfinite(step), d + step, d)
            d_new = np.where(d_new > 0, d_new, 0.5 * d)
            trial = linearize(prob, huber, True, idepth=d_new)
            e_new = trial.energy.sum(1)
            better = e_new < e
            d = np.where(better, d_new, d)
            lam = np.where(better, 0.5 * lam, 5.0 * lam)
            lin = linearize(prob, huber, True, idepth=d) if not better.all() else trial
            e = lin.energy.sum(1)
        n_in, _ = point_quality(lin)
        good = (n_in >= 1) & np.isfinite(d) & (d > 0)
        strong = good & (lin.H_dd > self.cfg.activation_min_idepth_h)
        out: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        start = 0
        for kf, k in zip(self.window, kept, strict=True):
            if kf.frame_index not in picked:
                start += k.size
                continue
            n = picked[kf.frame_index][0].size
            ok, retry = np.zeros(n, bool), np.zeros(n, bool)
            idepth = picked[kf.frame_index][1].astype(np.float64).copy()
            sl = slice(start, start + k.size)
            ok[k] = strong[sl]
            retry[k] = good[sl] & ~strong[sl]
            idepth[k] = d[sl]
            start += k.size
            out[kf.frame_index] = (ok, idepth, retry)
        return out

    def prune_out_of_view(self, newest: Keyframe, margin: float = 2.0) -> int:
        """Remove active points that leave the newest keyframe's view from the window.

        As DSO's ``flagPointsForRemoval``: with the BA and ``ba_marginalize`` on
        (``ba_marginalize_points``), the inliers among them are marginalised into the BA's
        prior first (:meth:`~flownorm_vo.backend.optimizer.WindowBA.marginalize_points`)
        and go to the map, the others are dropped; otherwise all move to the map. Keeping
        them would count against the point density and starve the tracker of visible
        points.
        """
        T_new_world = np.linalg.inv(newest.T_world_cam)
        leaving: dict[int, np.ndarray] = {}
        for kf in self.window:
            a = kf.active
            if kf is newest or len(a) == 0:
                continue
            u, v, d = self._transfer(a.u, a.v, a.idepth, T_new_world @ kf.T_world_cam)
            keep = (np.isfinite(u) & np.isfinite(v) & (d > 0) & (u >= margin) & (v >= margin)
                    & (u < self.width - 1 - margin) & (v < self.height - 1 - margin))
            if not keep.all():
                leaving[kf.frame_index] = ~keep
        return self._remove_points(leaving)

    def _remove_points(self, leaving: dict[int, np.ndarray]) -> int:
        """Remove the active points ``leaving`` selects (per host a mask over its active
        points): the BA's inliers among them are marginalised into its prior and go to the
        map, the others are dropped (without the BA all go to the map). Returns how many
        left."""
        if not leaving:
            return 0
        marg = None
        if self.ba is not None and self.cfg.bundle_adjustment:
            marg = self.ba.marginalize_points(self.window, leaving)
        removed = 0
        for kf in self.window:
            gone = leaving.get(kf.frame_index)
            if gone is None:
                continue
            a = kf.active
            to_map = gone if marg is None else marg[kf.frame_index]
            self.map_points.append(self._world(kf)[to_map])
            kf.points_out += int(gone.sum())
            keep = ~gone
            kf.active = ActivePoints(a.u[keep], a.v[keep], a.idepth[keep])
            m = self.in_newest.get(kf.frame_index)
            if m is not None and m.size == keep.size:
                self.in_newest[kf.frame_index] = m[keep]
            removed += int(gone.sum())
        return removed

    def add_keyframe(self, kf: Keyframe, exposure: float | None = None) -> list[Keyframe]:
        """Insert a keyframe; return the keyframes that left the window now.

        The first keyframe of a map (empty window: start or reset) is its brightness and
        scale origin: ``first_keyframe``, and its ``exposure`` (ms) is t₀. With known
        exposures on photometrically corrected images (``photometric_linear``) every
        keyframe gets ``affine_prior = (log t/t₀, 0)``, DSO's brightness with calibration.

        DSO's ``flagFramesForMarginalization`` (before the new keyframe goes in): every
        keyframe with fewer than ``min_points_remaining`` of its points still live (active +
        immature vs. those marginalised or dropped), or whose brightness is more than
        ``max_log_affine_in_window`` off the newest's, is flagged while more than
        ``min_keyframes`` stay; then, while the window would exceed ``max_keyframes``, the
        one with the largest distance score (:meth:`_choose_marginalized`). With
        ``marginalize_after_ba`` (DSO's order) the flagged keyframes stay through the next
        :meth:`refine` — its BA sees ``max_keyframes`` + 1 keyframes, the new one's
        residuals into them included — and leave at its end (:meth:`refine` returns them);
        otherwise they leave here, before the BA.
        """
        cfg = self.cfg
        gone = self._flush_flagged()
        if not self.window:
            self.first_keyframe, self.exposure0 = kf.frame_index, exposure
        if self.photometric_linear and exposure and self.exposure0:
            kf.affine_prior = np.array([math.log(exposure / self.exposure0), 0.0])
        defer = cfg.marginalize_after_ba
        flagged: list[Keyframe] = []
        if self.window:
            latest = self.window[-1]
            for k in list(self.window):
                if len(self.window) - len(flagged) <= cfg.min_keyframes:
                    break
                if (len(k.active) + len(k.immature) < cfg.min_points_remaining
                        * (len(k.active) + len(k.immature) + k.points_out)
                        or abs(float(k.affine[0] - latest.affine[0]))
                        > cfg.max_log_affine_in_window):
                    if defer:
                        flagged.append(k)
                    else:
                        self._marginalize(k, gone)
        self.window.append(kf)
        while len(self.window) - len(flagged) > cfg.max_keyframes:
            victim = self._choose_marginalized(exclude=flagged)
            if defer:
                flagged.append(victim)
            else:
                self._marginalize(victim, gone)
        self.flagged = flagged
        return gone

    def _flush_flagged(self) -> list[Keyframe]:
        """Marginalise the keyframes flagged by :meth:`add_keyframe`; return them."""
        gone: list[Keyframe] = []
        for victim in self.flagged:
            if any(k is victim for k in self.window):
                self._marginalize(victim, gone)
        self.flagged = []
        return gone

    def _marginalize(self, victim: Keyframe, gone: list[Keyframe]) -> None:
        if self.ba is not None:  # fold it into the BA's prior
            self.ba.marginalize_frame(self.window, victim)
        self.window.remove(victim)
        gone.append(victim)
        self.map_points.append(self._world(victim))

    def _choose_marginalized(self, exclude: list[Keyframe] | tuple = ()) -> Keyframe:
        """DSO's distance score: far from the newest keyframe, close to the others. The
        map's first keyframe is never chosen (DSO: ``frameID == 0``); only the points rule
        removes it. ``exclude``: keyframes already flagged (not chosen again)."""
        newest = self.window[-1]
        pos = [kf.T_world_cam[:3, 3] for kf in self.window]
        best, best_score = self.window[0], -math.inf
        for i, kf in enumerate(self.window[:-1]):
            if any(kf is x for x in exclude) or (kf.frame_index == self.first_keyframe
                                 and len(self.window) > 2):
                continue
            d_new = float(np.linalg.norm(pos[i] - newest.T_world_cam[:3, 3]))
            s = sum(
                1.0 / (float(np.linalg.norm(pos[i] - pos[j])) + 1e-5)
                for j in range(len(self.window) - 1) if j != i
            )
            score = math.sqrt(d_new) * s
            if score > best_score:
                best, best_score = kf, score
        return best

    def refine(self, newest: Keyframe) -> list[Keyframe]:
        """Map a new keyframe (already inserted): move the points that left its view to the
        map, activate converged immature points, optimise the window (with at most
        :attr:`ba_iterations` LM iterations when set: graceful degradation), then
        marginalise the keyframes :meth:`add_keyframe` flagged; return those."""
        t0 = time.perf_counter()
        self.prune_out_of_view(newest)
        self.activate(newest)
        self.optimize(self.ba_iterations)
        gone = self._flush_flagged()
        self.timings_ms["refine"].append((time.perf_counter() - t0) * 1e3)
        return gone

    def timing_report(self) -> dict[str, dict[str, float]]:
        """Mean / max / count of :attr:`timings_ms` (summary.json ``mapping_ms``)."""
        return {k: {"mean": float(np.mean(v)), "max": float(np.max(v)), "n": len(v)}
                for k, v in self.timings_ms.items() if v}

    def optimize_initial(self) -> None:
        """BA of a new map's first two keyframes (the initialiser's pose and inverse
        depths, at full resolution), with ``ba_init_iterations`` LM iterations."""
        if self.cfg.ba_init_iterations > 0:
            self._optimize(self.cfg.ba_init_iterations)

    def optimize(self, iterations: int | None = None) -> None:
        """Window optimisation: photometric bundle adjustment (:mod:`flownorm_vo.backend`);
        ``iterations`` caps the LM iterations of this call."""
        capped = iterations is not None and iterations < self.cfg.ba_iterations
        self._optimize(iterations if capped else None)

    def _optimize(self, iterations: int | None) -> None:
        """The window BA with ``iterations`` LM iterations (None: ``ba_iterations``)."""
        if not self.cfg.bundle_adjustment:
            return
        if self.ba is None:
            self.ba = WindowBA(self.cfg, self.K)
        full = self.ba.settings
        if iterations is not None:
            self.ba.settings = dataclasses.replace(full, iterations=iterations)
        n_before = [len(kf.active) for kf in self.window]
        self.in_newest = {}
        try:
            res = self.ba.optimize(self.window)
        finally:
            self.ba.settings = full
        for kf, n in zip(self.window, n_before, strict=True):
            kf.points_out += max(n - len(kf.active), 0)  # dropped by the BA
        if res is not None:
            self.in_newest = {kf.frame_index: m
                              for kf, m in zip(self.window, res.in_newest, strict=True)}
            if self.cfg.ba_drop_stale:
                self._remove_points({kf.frame_index: m for kf, m in
                                     zip(self.window, res.stale, strict=True) if m.any()})
            self.depth_ratios.append((self.window[-1].frame_index, res.depth_ratio))

    def reset(self) -> list[Keyframe]:
        """Tracking was lost: move the window's active points to the map and empty the
        window; return the keyframes that were in it."""
        gone, self.window, self.flagged, self.in_newest = self.window, [], [], {}
        for kf in gone:
            self.map_points.append(self._world(kf))
        return gone


@dataclass
class MappingJob:
    """A tracked frame for mapping: trace the window's immature points with it and, if
    asked, make it a keyframe."""

    frame: FrameShell
    pyramid: Pyramid
    is_keyframe: bool


class MappingThread:
    """DSO's mapping thread (real-time mode): runs ``handle`` on the waiting jobs in order —
    keyframes always, of the other frames only the newest — and keeps an exception for
    the tracking thread to raise (:meth:`take_error`).

    Its inbox is bounded: a new job replaces every waiting non-keyframe job (counted in
    :attr:`skipped`; it traces the immature points in a newer frame), keyframes are never
    replaced, and the tracker makes no new keyframe while one waits
    (``System._kf_pending``), so at most one keyframe and one other frame wait
    (:attr:`most_waiting`). :meth:`put` never blocks.
    """

    def __init__(self, handle: Callable[[MappingJob], None], nice: int = 0) -> None:
        self._handle = handle
        self._nice = int(nice)
        self._cv = threading.Condition()
        self._jobs: deque[MappingJob | None] = deque()
        self._busy = False
        self._error: BaseException | None = None
        self.skipped = 0  # frames not traced because a newer one came
        self.most_waiting = 0
        self._thread = threading.Thread(target=self._loop, name="mapping", daemon=True)
        self._thread.start()

    def put(self, job: MappingJob | None) -> None:
        """Queue ``job`` (None: stop once the waiting keyframes are handled)."""
        with self._cv:
            kept = deque(j for j in self._jobs if j is None or j.is_keyframe)
            self.skipped += len(self._jobs) - len(kept)
            kept.append(job)
            self._jobs = kept
            self.most_waiting = max(self.most_waiting, len(kept))
            self._cv.notify_all()

    def waiting(self) -> int:
        """Jobs waiting now (≤ 2, see the class docstring)."""
        with self._cv:
            return len(self._jobs)

    def drain(self) -> None:
        """Wait until every waiting job has been handled."""
        with self._cv:
            while self._jobs or self._busy:
                self._cv.wait()

    def take_error(self) -> BaseException | None:
        """The exception a job raised (once), or None."""
        exc, self._error = self._error, None
        return exc

    def close(self) -> BaseException | None:
        """Handle the waiting keyframes, stop the thread; return a job's exception, if any."""
        self.put(None)
        self._thread.join(timeout=120.0)
        return self.take_error()

    def _loop(self) -> None:
        lower_thread_priority(self._nice)
        while True:
            with self._cv:
                while not self._jobs:
                    self._cv.wait()
                job = self._jobs.popleft()
                self._busy = job is not None
            if job is None:
                return
            try:
                self._handle(job)
            except BaseException as exc:  # surfaces in the tracking thread
                self._error = exc
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()
