"""The BA window as flat arrays: keyframe states, points, per-frame thresholds, energy.

:class:`WindowProblem` is what the kernels of :mod:`.linearize` and :mod:`.schur` see:
structure-of-arrays points and stacked keyframe images. :func:`build_window` makes one from
the mapper's keyframes and :func:`write_back` returns the optimised states and the surviving
points to them. :class:`BASettings` reads the optional ``mapping`` config keys.

Convention:
    frame slot f is ``window[f]``; poses are kept as ``T_cw = T_world_cam⁻¹`` (world→camera,
    DSO's worldToCam) because the BA increments them on the left; affine (A, B) is absolute
    with I_frame ≈ exp(A)·I_first + B.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from flownorm_vo.backend.linearize import (
    PAIR_IN,
    PAIR_NONE,
    PAIR_OUTLIER,
    linearize_window,
    linearize_window_parallel,
)
from flownorm_vo.config import MappingConfig
from flownorm_vo.frontend.pattern import GRADIENT_WEIGHT_C, PATTERN, host_pattern
from flownorm_vo.priority import spare_core
from flownorm_vo.state import ActivePoints

#: DSO's initial frameEnergyTH: 8 pattern pixels × 8².
INITIAL_ENERGY_TH = 8.0 * 8.0 * 8.0


@dataclass
class BASettings:
    """Window BA settings; ``from_config`` reads them off the ``mapping`` config.

    ``MappingConfig`` keys (the names below; ``ba_marg_other_residuals`` and ``ba_gauge``
    are settings only, for tests and ablations): ``bundle_adjustment`` (bool),
    ``ba_iterations`` (DSO maxOptIterations 6), ``ba_huber`` (9), ``ba_affine_prior_a`` /
    ``ba_affine_prior_b`` (weights pulling (A, B) to their tracked values),
    ``ba_exposure_prior_a`` / ``ba_exposure_prior_b`` (used instead when every keyframe of
    the window has an exposure prior ``Keyframe.affine_prior`` — (log t/t₀, 0) — DSO's
    affineOptModeA/B 1e12 / 1e8 of photometric mode 0), ``ba_min_good``
    (points with fewer IN residuals are dropped), ``ba_max_idepth_ratio`` (points whose
    inverse depth ends above this multiple of the window's median are dropped: no real
    point is that close, and one the BA drives towards the epipole grows without bound,
    ~×10¹⁴ per BA, until the normal equations overflow), ``ba_lambda`` (initial LM λ),
    ``ba_step_stop`` (stop once the accepted step is below DSO's thresholds times this factor,
    DSO ``setting_thOptIterations`` = 1.2; 0: only the relative energy decrease stops).

    Marginalisation (:mod:`.marginalize`): ``ba_marginalize`` (bool, True: keyframes leaving
    fold into a FEJ prior), ``ba_marg_weight`` (0.5; DSO margWeightFac 0.25 on the marginalised
    residuals), ``ba_marg_other_residuals`` (True: other points' residuals in the leaving
    keyframe enter with their own idepth copy; False: dropped, as DSO), ``ba_gauge``
    ("auto": "nullspace" while a marginalisation prior is present — no frame fixed, a weak
    prior on the 7 gauge directions + step orthogonalisation — else "anchor", the oldest
    keyframe fixed + the scale prior).

    Points that leave (:meth:`.optimizer.WindowBA.marginalize_points`):
    ``ba_marginalize_points`` (bool, True: points leaving the newest keyframe's view fold
    into the prior when they are inliers, DSO ``flagPointsForRemoval``),
    ``ba_marg_min_res`` (3, DSO minGoodActiveResForMarg: IN residuals an inlier needs),
    ``ba_marg_min_idepth_h`` (50, DSO minIdepthH_marg: its inverse-depth Hessian), and
    ``ba_fej`` (bool, True: the Jacobians of live residuals of frames in the prior are
    evaluated at the prior's x0, so prior + live residuals keep the gauge null space),
    ``ba_marg_at_state`` (bool: a leaving keyframe's residuals at the current state, their
    Jacobians at x0, the gradient moved to x0, as the points' path; False: at x0 outright).
    """

    enabled: bool = True
    iterations: int = 6
    huber: float = 9.0
    affine_prior_a: float = 1e8
    affine_prior_b: float = 1e5
    exposure_prior_a: float = 1e12
    exposure_prior_b: float = 1e8
    min_good: int = 1
    max_idepth_ratio: float = 100.0
    lambda_init: float = 1e-2
    step_stop: float = 0.5
    parallel: bool = False
    scale_gauge: bool = True
    marginalize: bool = True
    marg_weight: float = 0.5
    marg_other_residuals: bool = True
    gauge: str = "auto"
    marginalize_points: bool = True
    marg_min_res: int = 3
    marg_min_idepth_h: float = 50.0
    fej: bool = True
    marg_at_state: bool = False

    def gauge_mode(self, has_prior: bool) -> str:
        """"anchor" or "nullspace" (``gauge`` "auto" resolved: nullspace iff a prior)."""
        if self.gauge == "auto":
            return "nullspace" if has_prior else "anchor"
        return self.gauge

    @classmethod
    def from_config(cls, cfg: MappingConfig) -> BASettings:
        """The BA's settings from the ``mapping`` section (keys ``bundle_adjustment``,
        ``ba_*``)."""
        return cls(
            enabled=cfg.bundle_adjustment, iterations=cfg.ba_iterations, huber=cfg.ba_huber,
            affine_prior_a=cfg.ba_affine_prior_a, affine_prior_b=cfg.ba_affine_prior_b,
            exposure_prior_a=cfg.ba_exposure_prior_a, exposure_prior_b=cfg.ba_exposure_prior_b,
            min_good=cfg.ba_min_good, max_idepth_ratio=cfg.ba_max_idepth_ratio,
            lambda_init=cfg.ba_lambda, step_stop=cfg.ba_step_stop,
            parallel=cfg.ba_parallel,
            marginalize=cfg.ba_marginalize, marg_weight=cfg.ba_marg_weight,
            marginalize_points=cfg.ba_marginalize_points, marg_min_res=cfg.ba_marg_min_res,
            marg_min_idepth_h=cfg.ba_marg_min_idepth_h, fej=cfg.ba_fej,
            marg_at_state=cfg.ba_marg_at_state,
        )


@dataclass
class WindowProblem:
    """Flat state of one window optimisation (F keyframes, N points).

    Attributes:
        cam: (4,) float64 level-0 (fx, fy, cx, cy).
        img3: (C, H, W, 3) float32 level-0 [I, dx, dy] images; keyframe f's is
            ``img3[image_index[f]]`` (a buffer shared with other problems, see :class:`Img3Stack`).
        T_cw: (F, 4, 4) float64 world→camera poses.
        aff: (F, 2) float64 absolute (A, B); aff_prior: (F, 2) their prior means.
        energy_th: (F,) float64 per-frame outlier thresholds (DSO frameEnergyTH).
        u, v, idepth: (N,) float64 host pixels and inverse depths; host: (N,) int64 slots.
        color, weight: (N, 8) float64 host pattern intensities and gradient weights.
        anchor: slot whose 8 parameters are held fixed (the gauge: pose and brightness).
        T_fej: None, or (F, 4, 4) fixed linearisation poses of the geometric Jacobians
            (first-estimate Jacobians of frames in the marginalisation prior); rows that
            are NaN follow the state (see :func:`lin_poses`).
    """

    cam: np.ndarray
    img3: np.ndarray
    T_cw: np.ndarray
    aff: np.ndarray
    aff_prior: np.ndarray
    energy_th: np.ndarray
    u: np.ndarray
    v: np.ndarray
    idepth: np.ndarray
    host: np.ndarray
    color: np.ndarray
    weight: np.ndarray
    anchor: int = 0
    T_fej: np.ndarray | None = None
    image_index: np.ndarray | None = None  # (F,) int64 keyframe f's image; None: 0 … F−1

    @property
    def n_frames(self) -> int:
        return int(self.T_cw.shape[0])

    def image_indices(self) -> np.ndarray:
        """(F,) int64: where in ``img3`` each keyframe's image is."""
        if self.image_index is None:
            return np.arange(self.n_frames, dtype=np.int64)
        return self.image_index

    @property
    def n_points(self) -> int:
        return int(self.u.shape[0])

    def copy_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.T_cw.copy(), self.aff.copy(), self.idepth.copy()


def host_patterns(pyr: Any, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                  np.ndarray]:
    """(color (N, 8), weight (N, 8), valid (N,)) of host pixels (u, v) on level 0 of ``pyr``
    (the gradients read in place from ``img3``, not copied out per call)."""
    img3 = pyr.img3[0]
    c, w, _, valid = host_pattern(
        np.ascontiguousarray(pyr.images[0], np.float32), img3[:, :, 1], img3[:, :, 2],
        u.astype(np.float32), v.astype(np.float32), PATTERN, GRADIENT_WEIGHT_C,
    )
    return c.astype(np.float64), w.astype(np.float64), valid


class Img3Stack:
    """The level-0 ``[I, dx, dy]`` images of the window's keyframes in one (C, H, W, 3)
    buffer: a keyframe's image is copied in once, when a problem first asks for its
    pyramid (by identity), and stays while the last two requests name it, so a window's
    BA and its marginalisations share it without stacking copies (3.7 MB per keyframe at
    640×480). A problem's images are therefore valid until two later requests have left
    one of its keyframes out: :class:`~.optimizer.WindowBA` uses each problem before that
    (its cached one is taken by the next marginalisation, before any other request)."""

    def __init__(self) -> None:
        self._buf: np.ndarray | None = None
        self._held: list[Any] = []  # the pyramid of each buffer entry (None: free)
        self._last: set[int] = set()

    def get(self, pyramids: list[Any]) -> tuple[np.ndarray, np.ndarray]:
        """``(buffer, index (F,) int64)``: pyramid f's level-0 image is ``buffer[index[f]]``."""
        if not pyramids:
            return np.zeros((0, 1, 1, 3), np.float32), np.zeros(0, np.int64)
        ids = {id(p) for p in pyramids}
        keep = ids | self._last
        self._last = ids
        shape = pyramids[0].img3[0].shape
        if self._buf is not None and self._buf.shape[1:] != shape:
            self._buf, self._held = None, []  # another image size: start afresh
        self._held = [p if p is not None and id(p) in keep else None for p in self._held]
        where = {id(p): k for k, p in enumerate(self._held) if p is not None}
        index = np.empty(len(pyramids), np.int64)
        for f, p in enumerate(pyramids):
            k = where.get(id(p))
            if k is None:
                k = self._free_entry(shape, len(pyramids))
                self._buf[k] = p.img3[0]
                self._held[k] = p
                where[id(p)] = k
            index[f] = k
        assert self._buf is not None
        return self._buf, index

    def _free_entry(self, shape: tuple[int, ...], wanted: int) -> int:
        """A free buffer entry; the buffer grows (its images kept) when none is."""
        free = [k for k, p in enumerate(self._held) if p is None]
        if free:
            return free[0]
        old = self._buf  # grows by one entry: no more memory than the window needs
        cap = max(len(self._held) + 1, wanted)
        self._buf = np.empty((cap, *shape), np.float32)
        if old is not None:
            self._buf[:old.shape[0]] = old
        k = len(self._held)
        self._held += [None] * (cap - k)
        return k


def build_window(
    keyframes: list[Any],
    K: np.ndarray,
    energy_th: np.ndarray | None = None,
    aff_prior: np.ndarray | None = None,
    images: Img3Stack | None = None,
) -> tuple[WindowProblem, list[np.ndarray]]:
    """A :class:`WindowProblem` from keyframes (``T_world_cam``, ``affine``, ``pyramid``,
    ``active``); returns it and, per keyframe, the indices of its points that entered
    (points whose pattern leaves the host image are left out). ``images``: a stack kept
    by the caller, reused when the keyframes' pyramids are the same."""
    F = len(keyframes)
    T_cw = np.stack([np.linalg.inv(kf.T_world_cam) for kf in keyframes])
    aff = np.stack([np.asarray(kf.affine, np.float64) for kf in keyframes])
    pyramids = [kf.pyramid for kf in keyframes]
    if images is not None:
        img3, index = images.get(pyramids)
    else:
        img3, index = np.stack([p.img3[0] for p in pyramids]), None
    us, vs, ds, hs, cs, ws, kept = [], [], [], [], [], [], []
    for f, kf in enumerate(keyframes):
        a = kf.active
        if len(a) == 0:
            kept.append(np.zeros(0, np.int64))
            continue
        c, w, valid = host_patterns(kf.pyramid, a.u, a.v)
        valid &= np.isfinite(a.idepth) & (a.idepth > 0)
        idx = np.flatnonzero(valid)
        kept.append(idx)
        us.append(a.u[idx])
        vs.append(a.v[idx])
        ds.append(a.idepth[idx])
        hs.append(np.full(idx.size, f, np.int64))
        cs.append(c[idx])
        ws.append(w[idx])
    if us:
        u, v, d = np.concatenate(us), np.concatenate(vs), np.concatenate(ds)
        host, color, weight = np.concatenate(hs), np.concatenate(cs), np.concatenate(ws)
    else:
        u = v = d = np.zeros(0)
        host = np.zeros(0, np.int64)
        color = weight = np.zeros((0, 8))
    cam = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.float64)
    th = np.full(F, INITIAL_ENERGY_TH) if energy_th is None else np.asarray(energy_th, float)
    prior = aff.copy() if aff_prior is None else np.asarray(aff_prior, np.float64)
    anchor = int(np.argmin([kf.frame_index for kf in keyframes])) if F else 0
    prob = WindowProblem(cam, np.ascontiguousarray(img3), T_cw, aff, prior, th,
                         np.ascontiguousarray(u), np.ascontiguousarray(v),
                         np.ascontiguousarray(d), host, np.ascontiguousarray(color),
                         np.ascontiguousarray(weight), anchor, image_index=index)
    return prob, kept


def lin_poses(prob: WindowProblem, T_cw: np.ndarray) -> np.ndarray:
    """(F, 4, 4) poses the Jacobians are evaluated at for the state ``T_cw``: the problem's
    fixed first estimates (``T_fej``) where set, ``T_cw`` elsewhere."""
    if prob.T_fej is None:
        return T_cw
    fixed = np.isfinite(prob.T_fej).all((1, 2))
    if not fixed.any():
        return T_cw
    T = np.array(T_cw, np.float64, copy=True)
    T[fixed] = prob.T_fej[fixed]
    return T


@dataclass
class Linearization:
    """Output of one :func:`linearize` call (see ``linearize_window`` for the fields);
    ``T_lin`` the poses its Jacobians (and host maps) belong to."""

    state: np.ndarray
    energy: np.ndarray
    H_rel: np.ndarray
    b_rel: np.ndarray
    H_dd: np.ndarray
    b_d: np.ndarray
    H_fd: np.ndarray
    total_energy: float
    T_lin: np.ndarray | None = None


#: one Python thread at a time in the parallel kernel (numba's workqueue layer is not
#: re-entrant); a second one takes the serial kernel
_PARALLEL = threading.Lock()


def linearize(
    prob: WindowProblem,
    huber: float,
    with_jacobians: bool = True,
    T_cw: np.ndarray | None = None,
    aff: np.ndarray | None = None,
    idepth: np.ndarray | None = None,
    affine_prior: tuple[float, float] = (0.0, 0.0),
    parallel: bool = False,
) -> Linearization:
    """Residuals (and normal-equation pieces) at the given or the problem's state, the
    Jacobians at :func:`lin_poses` (first estimates of the frames in ``prob.T_fej``).
    ``parallel``: in numba's threads (``linearize_window_parallel``) while a core is spare
    (:func:`~flownorm_vo.priority.spare_core`) and no other Python thread is in that kernel;
    else the serial one. Both give the same bits.

    ``total_energy`` = Σ pair energies (OOB and outlier pairs at their threshold) + affine
    prior ``Σ_f w_A (A_f − A°_f)² + w_B (B_f − B°_f)²``.
    """
    T_cw = prob.T_cw if T_cw is None else T_cw
    aff = prob.aff if aff is None else aff
    idepth = prob.idepth if idepth is None else idepth
    T_lin = lin_poses(prob, T_cw)
    args = (prob.u, prob.v, idepth, prob.host, prob.color, prob.weight, prob.img3,
            prob.image_indices(), T_cw, aff, prob.energy_th, prob.cam, huber, with_jacobians,
            T_lin)
    if parallel and spare_core() and _PARALLEL.acquire(blocking=False):
        try:
            out = linearize_window_parallel(*args)
        finally:
            _PARALLEL.release()
    else:
        out = linearize_window(*args)
    state, energy = out[0], out[1]
    e = float(energy[state != PAIR_NONE].sum())
    da = aff - prob.aff_prior
    e += float(affine_prior[0] * (da[:, 0] ** 2).sum() + affine_prior[1] * (da[:, 1] ** 2).sum())
    return Linearization(*out, total_energy=e, T_lin=T_lin)


def frame_energy_threshold(lin: Linearization, slot: int) -> float:
    """DSO's frameEnergyTH of a new keyframe from the pair energies that target it:
    ``(0.5·26 + 0.5·1.5·sqrt(p70))²`` with p70 the 70th percentile (initial value if none)."""
    col = lin.state[:, slot]
    e = lin.energy[(col == PAIR_IN) | (col == PAIR_OUTLIER), slot]
    if e.size < 10:
        return INITIAL_ENERGY_TH
    p70 = float(np.quantile(e, 0.7))
    return (0.5 * 26.0 + 0.5 * 1.5 * np.sqrt(p70)) ** 2


def point_quality(lin: Linearization) -> tuple[np.ndarray, np.ndarray]:
    """Per point ``(n_in (N,), n_outlier (N,))``: its IN and OUTLIER pair counts."""
    return (lin.state == PAIR_IN).sum(1), (lin.state == PAIR_OUTLIER).sum(1)


def outlier_points(lin: Linearization, idepth: np.ndarray, min_good: int,
                   max_idepth_ratio: float = 0.0) -> np.ndarray:
    """(N,) bool: points to drop — fewer than ``min_good`` IN pairs, a non-positive /
    non-finite inverse depth, or (``max_idepth_ratio`` > 0) one above that multiple of the
    median of the valid ones. Outlier pairs themselves only leave the normal equations (they
    are re-tested at every linearisation); a point goes when none of its pairs is good, as
    DSO's ``removeOutliers`` drops points without residuals."""
    n_in, _ = point_quality(lin)
    bad = (n_in < min_good) | ~np.isfinite(idepth) | (idepth <= 0)
    if max_idepth_ratio > 0 and not bad.all():
        bad |= idepth > max_idepth_ratio * float(np.median(idepth[~bad]))
    return bad


def newest_pair_states(lin: Linearization, host: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point, from a window linearisation (newest keyframe in the last slot):
    ``(in_newest, stale)``. ``in_newest``: its pair into the newest keyframe is IN (DSO's
    ``lastResiduals[0]`` IN: only those points go into the tracking reference,
    ``CoarseTracker::makeCoarseDepthL0``). ``stale``: its pairs into the two newest
    keyframes are both OUTLIER, the host being older (DSO ``PointHessian::isOOB``: such a
    point leaves the window). Points hosted by the newest keyframe count as in it."""
    F = lin.state.shape[1]
    if F == 0:
        z = np.zeros(host.shape[0], bool)
        return z, z.copy()
    in_newest = (lin.state[:, F - 1] == PAIR_IN) | (host == F - 1)
    if F < 3:
        return in_newest, np.zeros(host.shape[0], bool)
    stale = ((lin.state[:, F - 1] == PAIR_OUTLIER) & (lin.state[:, F - 2] == PAIR_OUTLIER)
             & (host < F - 2))
    return in_newest, stale


def per_keyframe(kept: list[np.ndarray], drop: np.ndarray, values: np.ndarray
                 ) -> list[np.ndarray]:
    """Split a per-point array of a problem into per-keyframe arrays aligned with the
    keyframes' ``active`` points after :func:`write_back` (``drop`` removed)."""
    out, start = [], 0
    for idx in kept:
        sl = slice(start, start + idx.size)
        start += idx.size
        out.append(values[sl][~drop[sl]])
    return out


def write_back(keyframes: list[Any], prob: WindowProblem, kept: list[np.ndarray],
               drop: np.ndarray) -> int:
    """Store the optimised poses, affine and idepths in the keyframes; remove dropped points.

    Returns the number of points removed (dropped by the BA or invalid at build time).
    """
    removed = 0
    idx_all = np.concatenate(kept) if kept else np.zeros(0, np.int64)
    sels = per_keyframe(kept, drop, idx_all)
    idepths = per_keyframe(kept, drop, prob.idepth)
    for f, kf in enumerate(keyframes):
        kf.T_world_cam = np.linalg.inv(prob.T_cw[f])
        kf.affine = prob.aff[f].copy()
        n_before = len(kf.active)
        if n_before == 0:
            continue
        a, sel = kf.active, sels[f]
        kf.active = ActivePoints(a.u[sel].copy(), a.v[sel].copy(), idepths[f].copy())
        removed += n_before - sel.size
    return removed
