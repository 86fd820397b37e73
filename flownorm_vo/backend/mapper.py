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

import numpy as np

from flownorm_vo.backend.optimizer import WindowBA
from flownorm_vo.config import MappingConfig
from flownorm_vo.frontend.activation import distance_map, spacing_select
from flownorm_vo.frontend.brightness import relative_affine
from flownorm_vo.frontend.immature import (
    ImmaturePoints,
    activation_candidates,
    idepth_estimate,
    removal_mask,
    trace,
)
from flownorm_vo.frontend.pixel_selection import PixelSelector
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.geometry.transforms import reproject
from flownorm_vo.state import ActivePoints, FrameShell, Keyframe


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
        self.min_act_dist = 2.0
        self.map_points: list[np.ndarray] = []  # world points of keyframes that left
        self.ba: WindowBA | None = None
        #: ms of the mapping work (either thread): ``trace`` per frame, ``refine`` (prune,
        #: activate, window BA) per keyframe
        self.timings_ms: dict[str, list[float]] = {"trace": [], "refine": []}
        #: graceful degradation (:func:`flownorm_vo.degrade.apply`): frames other than
        #: keyframes are traced, and the LM iterations of the window BA (None: all)
        self.trace_frames = True
        self.ba_iterations: int | None = None

    # ---------------------------------------------------------------- queries
    def n_active(self) -> int:
        return sum(len(kf.active) for kf in self.window)

    def project_active_into(self, ref: Keyframe) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All active points of the window as (u, v, idepth) in the reference keyframe."""
        us, vs, ds = [], [], []
        T_ref_world = np.linalg.inv(ref.T_world_cam)
        for kf in self.window:
            if len(kf.active) == 0:
                continue
            T = T_ref_world @ kf.T_world_cam
            u, v, d = self._transfer(kf.active.u, kf.active.v, kf.active.idepth, T)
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
            trace(kf.immature, pyr.img3[0], self.K, T, (math.exp(alpha), beta))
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
                kf.active.append(imm.u[sel], imm.v[sel], d_est[take])
                activated += int(sel.size)
                keep = np.ones(len(imm), bool)
                keep[sel] = False
            else:
                keep = np.ones(len(imm), bool)
            keep &= ~removal_mask(imm)
            kf.immature = imm.subset(keep)
        return activated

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
            keep = ~gone
            kf.active = ActivePoints(a.u[keep], a.v[keep], a.idepth[keep])
            removed += int(gone.sum())
        return removed

    def add_keyframe(self, kf: Keyframe) -> list[Keyframe]:
        """Insert a keyframe; return the keyframes that left the window."""
        self.window.append(kf)
        gone: list[Keyframe] = []
        while len(self.window) > self.cfg.max_keyframes:
            victim = self._choose_marginalized()
            if self.ba is not None:  # fold it into the BA's prior
                self.ba.marginalize_frame(self.window, victim)
            self.window.remove(victim)
            gone.append(victim)
            self.map_points.append(self._world(victim))
        return gone

    def _choose_marginalized(self) -> Keyframe:
        """DSO's distance score: far from the newest keyframe, close to the others."""
        newest = self.window[-1]
        pos = [kf.T_world_cam[:3, 3] for kf in self.window]
        best, best_score = self.window[0], -math.inf
        for i, kf in enumerate(self.window[:-1]):
            d_new = float(np.linalg.norm(pos[i] - newest.T_world_cam[:3, 3]))
            s = sum(
                1.0 / (float(np.linalg.norm(pos[i] - pos[j])) + 1e-5)
                for j in range(len(self.window) - 1) if j != i
            )
            score = math.sqrt(d_new) * s
            if score > best_score:
                best, best_score = kf, score
        return best

    def refine(self, newest: Keyframe) -> None:
        """Map a new keyframe (already inserted): move the points that left its view to the
        map, activate converged immature points, optimise the window (with at most
        :attr:`ba_iterations` LM iterations when set: graceful degradation)."""
        t0 = time.perf_counter()
        self.prune_out_of_view(newest)
        self.activate(newest)
        self.optimize(self.ba_iterations)
        self.timings_ms["refine"].append((time.perf_counter() - t0) * 1e3)

    def timing_report(self) -> dict[str, dict[str, float]]:
        """Mean / max / count of :attr:`timings_ms` (summary.json ``mapping_ms``)."""
        return {k: {"mean": float(np.mean(v)), "max": float(np.max(v)), "n": len(v)}
                for k, v in self.timings_ms.items() if v}

    def optimize(self, iterations: int | None = None) -> None:
        """Window optimisation: photometric bundle adjustment (:mod:`flownorm_vo.backend`);
        ``iterations`` caps the LM iterations of this call."""
        if not self.cfg.bundle_adjustment:
            return
        if self.ba is None:
            self.ba = WindowBA(self.cfg, self.K)
        full = self.ba.settings
        if iterations is not None and iterations < full.iterations:
            self.ba.settings = dataclasses.replace(full, iterations=iterations)
        try:
            self.ba.optimize(self.window)
        finally:
            self.ba.settings = full

    def reset(self) -> list[Keyframe]:
        """Tracking was lost: move the window's active points to the map and empty the
        window; return the keyframes that were in it."""
        gone, self.window = self.window, []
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

    def __init__(self, handle: Callable[[MappingJob], None]) -> None:
        self._handle = handle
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
