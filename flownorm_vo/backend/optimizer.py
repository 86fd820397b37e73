"""Levenberg–Marquardt over the window: poses, affine brightness and point inverse depths.

One iteration: linearise at the current state, build ``H_FF``/``b_F`` from the per-pair
blocks, add the affine priors and the gauge, damp (``diag·(1+λ)`` on frames, ``H_dd·(1+λ)``
on points — DSO's ``solveSystemF``), eliminate the points (Schur complement), solve the
8F×8F frame system, back-substitute the points, and evaluate the energy at the trial state.
The step is accepted only if the total energy decreases (λ ×0.25), else λ ×10 and retry.

Gauge (7 DoF + 2 brightness), ``gauge="anchor"`` (no prior): the anchor keyframe (the
oldest in the window) keeps its 8 parameters fixed, which removes pose and brightness
gauges; the remaining scale freedom (scaling the world about the anchor camera centre) is
removed with a stiff prior on the step along its null vector
``n_f = (R_f c_anchor + t_f, 0, 0, 0, 0, 0)``. ``gauge="nullspace"`` (with a marginalisation
prior, which carries information on the oldest keyframe too): no frame is fixed; a weak
prior ``w·QQᵀ`` on the orthonormalised 7 gauge directions Q (SE(3) + scale, see
:func:`.marginalize.gauge_null_space`) makes the system regular, and the frame step is
orthogonalised against Q (DSO's ORTHOGONALIZE_X) before the points are back-substituted.
Brightness stays held by the affine priors.

Marginalisation prior (:mod:`.marginalize`): ``H_M`` is added to the frame block and
``H_M Δ + b_M`` (Δ = state − x0 in the tangent space at x0, FEJ) to the gradient; its energy
``Δᵀ H_M Δ + 2 b_Mᵀ Δ`` counts in the accept/reject test. With ``fej`` (``ba_fej``) the
live residuals' geometric Jacobians (and host maps) of the frames in the prior are
evaluated at the prior's x0 (``WindowProblem.T_fej``), so that prior + live Hessian share
the gauge null space ``gauge_null_space(T_lin)``, which the null-space gauge then uses.

Points leaving the view are folded in by :meth:`WindowBA.marginalize_points` (inliers)
before the mapper removes them.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from flownorm_vo.backend.linearize import NF, relative_pieces
from flownorm_vo.backend.marginalize import (
    MarginalPrior,
    PriorTerm,
    gauge_null_space,
    marginalize_into_prior,
    marginalize_points,
    sub_problem,
)
from flownorm_vo.backend.schur import accumulate_frames, back_substitute, schur_complement
from flownorm_vo.backend.window import (
    BASettings,
    Img3Stack,
    Linearization,
    WindowProblem,
    build_window,
    frame_energy_threshold,
    linearize,
    newest_pair_states,
    outlier_points,
    per_keyframe,
    point_quality,
    write_back,
)
from flownorm_vo.config import MappingConfig
from flownorm_vo.geometry.lie import se3_exp
from flownorm_vo.interrupt import checkpoint, sigint_test_point

log = logging.getLogger(__name__)


def fej_poses(prior: MarginalPrior, window_ids: list[int]) -> np.ndarray:
    """(F, 4, 4) ``WindowProblem.T_fej`` of a window: the prior's x0 poses on the slots of
    its frames, NaN (follow the state) on the others."""
    T = np.full((len(window_ids), 4, 4), np.nan)
    for k, fid in enumerate(prior.frame_ids):
        if fid in window_ids:
            T[window_ids.index(fid)] = prior.T_cw0[k]
    return T


def scale_null_vector(T_cw: np.ndarray, anchor: int) -> np.ndarray:
    """(8F,) frame-space direction of scaling the world about the anchor camera centre."""
    F = T_cw.shape[0]
    c_a = -T_cw[anchor, :3, :3].T @ T_cw[anchor, :3, 3]
    n = np.zeros(NF * F)
    for f in range(F):
        n[NF * f:NF * f + 3] = T_cw[f, :3, :3] @ c_a + T_cw[f, :3, 3]
    n[NF * anchor:NF * anchor + NF] = 0.0
    norm = float(np.sqrt(np.dot(n, n))) if np.isfinite(n).all() else 0.0
    return n / norm if norm > 0 else np.zeros_like(n)


def frame_system(
    prob: WindowProblem, lin: Linearization, affine_prior: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Undamped ``(H_FF, b_F)`` with the affine priors, and the host maps M (F, F, 8, 8)
    (built at the poses the Jacobians of ``lin`` belong to: FEJ, see ``lin_poses``)."""
    _, M = relative_pieces(prob.T_cw if lin.T_lin is None else lin.T_lin, prob.aff)
    H, b = accumulate_frames(lin.H_rel, lin.b_rel, M)
    da = prob.aff - prob.aff_prior
    for f in range(prob.n_frames):
        H[NF * f + 6, NF * f + 6] += affine_prior[0]
        H[NF * f + 7, NF * f + 7] += affine_prior[1]
        b[NF * f + 6] += affine_prior[0] * da[f, 0]
        b[NF * f + 7] += affine_prior[1] * da[f, 1]
    return H, b, M


def solve_step(
    prob: WindowProblem,
    lin: Linearization,
    lam: float,
    affine_prior: tuple[float, float],
    scale_gauge: bool = True,
    scale_weight: float | None = None,
    marg_prior: PriorTerm | None = None,
    gauge: str = "anchor",
    gauge_weight: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Damped Gauss–Newton step ``(x_F (8F,), x_d (N,))`` via the point Schur complement.

    ``gauge`` "anchor": anchor fixed + scale prior, whose ``scale_weight`` (``w·n nᵀ``)
    defaults to 10³·max|diag| of the reduced system (stiff against the data, which is flat
    along n). "nullspace": weak prior ``gauge_weight·mean(pose diag)·QQᵀ`` on the gauge
    directions and the step orthogonalised against them. ``marg_prior`` adds the
    marginalisation prior (Hessian and gradient at the current state).
    """
    H, b, M = frame_system(prob, lin, affine_prior)
    if marg_prior is not None:
        H += marg_prior.H
        b += marg_prior.gradient(prob.T_cw, prob.aff)
    H_dd = lin.H_dd * (1.0 + lam)
    S, s = schur_complement(prob.host, lin.state, lin.H_fd, H_dd, lin.b_d, M)
    A = H - S
    r = -(b - s)
    A[np.diag_indices_from(A)] += lam * np.diag(H)
    if gauge == "nullspace":
        return _solve_nullspace_gauge(prob, lin, A, r, H_dd, M, gauge_weight)
    a = prob.anchor
    fixed = np.arange(NF * a, NF * a + NF)
    if scale_gauge and prob.n_frames > 1:
        n = scale_null_vector(prob.T_cw, a)
        w = scale_weight
        if w is None:
            w = 1e3 * max(float(np.abs(np.diag(A)).max()), 1.0)
        A += w * np.outer(n, n)
    A[fixed, :] = 0.0
    A[:, fixed] = 0.0
    A[fixed, fixed] = 1.0
    r[fixed] = 0.0
    # frames without any residual (empty rows) get an identity block: zero step
    empty = np.abs(A).sum(1) == 0.0
    A[empty, empty] = 1.0
    try:
        x_F = np.linalg.solve(A, r)
    except np.linalg.LinAlgError:
        x_F = np.linalg.lstsq(A, r, rcond=None)[0]
    x_d = back_substitute(x_F, prob.host, lin.state, lin.H_fd, H_dd, lin.b_d, M)
    return x_F, x_d


def _solve_nullspace_gauge(
    prob: WindowProblem, lin: Linearization, A: np.ndarray, r: np.ndarray, H_dd: np.ndarray,
    M: np.ndarray, gauge_weight: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Frame solve with the weak gauge prior and the orthogonalised step (see module doc)."""
    # frames without any residual (empty rows) get an identity block: zero step
    empty = np.abs(A).sum(1) == 0.0
    N = gauge_null_space(prob.T_cw if lin.T_lin is None else lin.T_lin)  # FEJ: at x_lin
    N[empty] = 0.0
    U, sv, _ = np.linalg.svd(N, full_matrices=False)
    Q = U[:, sv > 1e-9 * max(float(sv[0]), 1e-300)] if sv.size else U[:, :0]
    pose = np.ones(A.shape[0], bool)
    pose[6::NF] = False
    pose[7::NF] = False
    d = np.abs(np.diag(A))[pose & ~empty]
    w = gauge_weight * (float(d.mean()) if d.size and d.mean() > 0 else 1.0)
    A = A + w * (Q @ Q.T)
    A[empty, :] = 0.0
    A[:, empty] = 0.0
    A[empty, empty] = 1.0
    r = r.copy()
    r[empty] = 0.0
    try:
        x_F = np.linalg.solve(A, r)
    except np.linalg.LinAlgError:
        x_F = np.linalg.lstsq(A, r, rcond=None)[0]
    x_F -= Q @ (Q.T @ x_F)
    x_d = back_substitute(x_F, prob.host, lin.state, lin.H_fd, H_dd, lin.b_d, M)
    return x_F, x_d


def apply_step(
    prob: WindowProblem, x_F: np.ndarray, x_d: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Trial state ``(T_cw, aff, idepth)``: ``T_cw ← exp(δ)·T_cw``, affine and idepth added.

    An inverse depth that would turn non-positive is halved instead (kept in front).
    """
    T = np.empty_like(prob.T_cw)
    aff = prob.aff.copy()
    for f in range(prob.n_frames):
        x = x_F[NF * f:NF * f + NF]
        T[f] = se3_exp(np.ascontiguousarray(x[:6])) @ prob.T_cw[f]
        aff[f] += x[6:8]
    d = prob.idepth + x_d
    bad = ~(d > 0)
    d[bad] = 0.5 * prob.idepth[bad]
    return T, aff, d


@dataclass
class OptimizeResult:
    """What one window optimisation did."""

    iterations: int
    accepted: int
    energy_start: float
    energy_end: float
    rmse_start: float
    rmse_end: float
    n_points: int
    n_residuals: int
    removed: int = 0
    times_ms: dict[str, float] = field(default_factory=dict)
    #: median over the surviving points of depth after / depth before: the scale change
    #: this optimisation made (1 = none); the user-visible scale-drift signal
    depth_ratio: float = 1.0
    #: per window keyframe, masks over its active points after the write-back: the point's
    #: pair into the newest keyframe is IN (it goes into the tracking reference), and its
    #: pairs into the two newest are both OUTLIER (it leaves; see ``newest_pair_states``)
    in_newest: list[np.ndarray] = field(default_factory=list)
    stale: list[np.ndarray] = field(default_factory=list)


def step_is_small(x_F: np.ndarray, idepth: np.ndarray, factor: float) -> bool:
    """DSO's convergence test (``doStepFromBackup``): the RMS over frames of the step's
    brightness (a, b), rotation and translation × mean inverse depth below DSO's thresholds
    × ``factor`` (``setting_thOptIterations``). DSO's thresholds are on its scaled state
    (translation ×2, a ×0.1, b ×0.001 here): a 6e-3, b 0.06, rotation 6e-5 rad, translation
    × mean inverse depth 3e-5, each × factor / 1.2."""
    if factor <= 0 or x_F.size == 0:
        return False
    x = x_F.reshape(-1, NF)
    k = factor / 1.2
    rho = float(np.mean(np.abs(idepth))) if idepth.size else 1.0
    return bool(
        np.sqrt(np.mean(x[:, 6] ** 2)) < 6e-3 * k
        and np.sqrt(np.mean(x[:, 7] ** 2)) < 6e-2 * k
        and np.sqrt(np.mean(np.sum(x[:, 3:6] ** 2, 1))) < 6e-5 * k
        and np.sqrt(np.mean(np.sum(x[:, 0:3] ** 2, 1))) * rho < 3e-5 * k
    )


def _rmse(lin: Linearization) -> float:
    n = int((lin.state == 3).sum())
    e = float(lin.energy[lin.state == 3].sum())
    return float(np.sqrt(e / (8 * n))) if n else float("nan")


def optimize_problem(prob: WindowProblem, settings: BASettings,
                     lin: Linearization | None = None,
                     marg_prior: PriorTerm | None = None) -> tuple[OptimizeResult, Linearization]:
    """LM on ``prob`` in place (its T_cw, aff, idepth are updated); returns the result and
    the linearisation at the final state. ``marg_prior``: the marginalisation prior on the
    window's frames (its energy counts in the energies reported and compared)."""
    prior = (settings.affine_prior_a, settings.affine_prior_b)
    if lin is None:
        lin = linearize(prob, settings.huber, True, affine_prior=prior,
                        parallel=settings.parallel)
    has_prior = marg_prior is not None and marg_prior.slots.size > 0
    gauge = settings.gauge_mode(has_prior)
    mp = marg_prior if has_prior else None

    def e_prior(T: np.ndarray, aff: np.ndarray) -> float:
        return mp.energy(T, aff) if mp is not None else 0.0

    e_cur = lin.total_energy + e_prior(prob.T_cw, prob.aff)
    e0 = e_cur
    rmse0 = _rmse(lin)
    lam = settings.lambda_init
    accepted = 0
    it = 0
    t_solve = t_lin = 0.0
    for it in range(1, settings.iterations + 1):  # noqa: B007
        checkpoint()  # Ctrl-C stops between LM iterations (flownorm_vo.interrupt)
        sigint_test_point("ba")
        t0 = time.perf_counter()
        x_F, x_d = solve_step(prob, lin, lam, prior, settings.scale_gauge,
                              marg_prior=mp, gauge=gauge)
        if not (np.isfinite(x_F).all() and np.isfinite(x_d).all()):
            lam *= 10.0  # a singular system: damp harder (counts as a rejected step)
            continue
        T, aff, d = apply_step(prob, x_F, x_d)
        t1 = time.perf_counter()
        sigint_test_point("kernel")
        trial = linearize(prob, settings.huber, True, T, aff, d, affine_prior=prior,
                          parallel=settings.parallel)
        t2 = time.perf_counter()
        t_solve += t1 - t0
        t_lin += t2 - t1
        e_trial = trial.total_energy + e_prior(T, aff)
        if e_trial < e_cur:
            rel = (e_cur - e_trial) / max(abs(e_cur), 1e-12)
            prob.T_cw, prob.aff, prob.idepth = T, aff, d
            lin = trial
            e_cur = e_trial
            accepted += 1
            lam *= 0.25
            if rel < 1e-4 or step_is_small(x_F, d, settings.step_stop):
                break
        else:
            lam *= 10.0
            if lam > 1e6:
                break
    res = OptimizeResult(it, accepted, e0, e_cur, rmse0, _rmse(lin),
                         prob.n_points, int((lin.state == 3).sum()),
                         times_ms={"solve": 1e3 * t_solve, "linearize": 1e3 * t_lin})
    return res, lin


class WindowBA:
    """The mapper's bundle adjustment: bookkeeping across keyframes + one call per keyframe.

    Keeps per keyframe (by ``frame_index``) its outlier threshold and the affine prior mean
    (the keyframe's ``affine_prior`` — (log t/t₀, 0) from known exposures, DSO's
    photometric mode — else the tracked (A, B) when it first entered the BA), and the
    marginalisation prior
    (:class:`.marginalize.MarginalPrior`) that keyframes leaving the window fold into
    (:meth:`marginalize_frame`, when ``settings.marginalize``).
    """

    def __init__(self, cfg: MappingConfig, K: np.ndarray) -> None:
        from flownorm_vo.backend.warmup import wait_for_backend_warmup

        wait_for_backend_warmup()  # a first run: the helper compiles our kernels meanwhile
        self.settings = BASettings.from_config(cfg)
        self.K = np.asarray(K, np.float64)
        self.energy_th: dict[int, float] = {}
        self.aff_prior: dict[int, np.ndarray] = {}
        self.prior = MarginalPrior.empty()
        self.last: OptimizeResult | None = None
        self.last_marg_ms: float = 0.0
        self.last_marg_points_ms: float = 0.0
        # the last optimised problem (frame ids, problem, surviving points): the next
        # marginalisation reuses its host patterns when nothing changed
        self._last_problem: tuple[list[int], WindowProblem, np.ndarray] | None = None
        self._images = Img3Stack()  # the window's images, one buffer shared by its problems

    @staticmethod
    def _prior_mean(kf: Any) -> np.ndarray:
        """Where the BA pulls a keyframe's (A, B): its exposure prior, else its tracked value."""
        p = getattr(kf, "affine_prior", None)
        return np.array(kf.affine if p is None else p, np.float64)

    def affine_weights(self, frames: list[Any]) -> tuple[float, float]:
        """Affine prior weights for a window of ``frames``: DSO's stiff exposure prior
        (``exposure_prior_a/b``) when every frame has one, else the tracked-value weights."""
        s = self.settings
        if frames and all(getattr(kf, "affine_prior", None) is not None for kf in frames):
            return s.exposure_prior_a, s.exposure_prior_b
        return s.affine_prior_a, s.affine_prior_b

    def _problem_for(self, frames: list[Any]) -> WindowProblem:
        """The window problem of ``frames`` at their current state: the cached one of the
        last optimisation when it still matches them (ids, poses, points), else built."""
        ids = [kf.frame_index for kf in frames]
        cached, self._last_problem = self._last_problem, None
        if cached is not None and cached[0] == ids:
            _, prob, alive = cached
            sub = sub_problem(prob, None, np.flatnonzero(alive))
            counts = np.bincount(sub.host, minlength=len(frames))
            ok = all(len(kf.active) == counts[f] for f, kf in enumerate(frames))
            if ok and sub.n_points:
                d = np.concatenate([kf.active.idepth for kf in frames if len(kf.active)])
                ok = d.shape == sub.idepth.shape and np.array_equal(d, sub.idepth)
            ok = ok and all(
                np.allclose(np.linalg.inv(kf.T_world_cam), sub.T_cw[f], rtol=0, atol=1e-12)
                and np.array_equal(np.asarray(kf.affine), sub.aff[f])
                for f, kf in enumerate(frames))
            if ok:
                return sub
        th = np.array([self.energy_th[i] for i in ids])
        aff_prior = np.stack([self.aff_prior.get(kf.frame_index, self._prior_mean(kf))
                              for kf in frames]).astype(np.float64)
        prob, _ = build_window(frames, self.K, th, aff_prior, self._images)
        return prob

    def marginalize_frame(self, window: list[Any], victim: Any, fej: bool = True) -> bool:
        """Fold ``victim`` (still in ``window``, with its points) into the prior.

        Uses the keyframes that have been through a BA (the newest, not yet optimised one
        is left out) at the FEJ linearisation point: frames already in the prior at their
        x0, the others at their current state (with ``marg_at_state``: every residual at
        the current state, the Jacobians of prior frames at x0, the gradient moved to x0).
        ``fej=False`` linearises every frame at its current state (an ablation / test of
        FEJ). Returns False when nothing was done
        (marginalisation off, or the victim never optimised).
        """
        s = self.settings
        if not s.enabled or not s.marginalize or victim.frame_index not in self.energy_th:
            return False
        t0 = time.perf_counter()
        frames = [kf for kf in window if kf.frame_index in self.energy_th]
        ids = [kf.frame_index for kf in frames]
        self.prior = self.prior.keep(ids)
        prob = self._problem_for(frames)
        prob.T_fej = None
        at_state = fej and s.marg_at_state and self.prior.n_frames > 0
        if at_state:  # residuals at x, Jacobians at x0, gradient moved to x0
            prob.T_fej = fej_poses(self.prior, ids)
        elif fej:  # evaluated at x0 outright
            for k, fid in enumerate(self.prior.frame_ids):
                slot = ids.index(fid)
                prob.T_cw[slot] = self.prior.T_cw0[k]
                prob.aff[slot] = self.prior.aff0[k]
        self.prior = marginalize_into_prior(
            self.prior, prob, ids, ids.index(victim.frame_index), s.huber, s.marg_weight,
            self.affine_weights(frames), s.marg_other_residuals, at_state)
        self.last_marg_ms = 1e3 * (time.perf_counter() - t0)
        log.debug("marginalised keyframe %d: prior on %d frames, %.1f ms",
                  victim.frame_index, self.prior.n_frames, self.last_marg_ms)
        return True

    def marginalize_points(self, window: list[Any],
                           leaving: dict[int, np.ndarray]) -> dict[int, np.ndarray] | None:
        """Fold points that leave the window into the prior (DSO ``flagPointsForRemoval``
        + ``marginalizePointsF``); call before they are removed from their hosts.

        ``leaving``: per host ``frame_index`` a bool mask over its ``active`` points. Only
        keyframes that have been through a BA take part (the newest is left out). A leaving
        point is marginalised if it is an inlier at the current state — at least
        ``marg_min_res`` IN residuals and an inverse-depth Hessian above
        ``marg_min_idepth_h`` — else dropped (no information kept). Returns per host the
        mask of the points that were marginalised, or None when point marginalisation is
        off (then nothing is decided here).
        """
        s = self.settings
        if not (s.enabled and s.marginalize and s.marginalize_points):
            return None
        t0 = time.perf_counter()
        frames = [kf for kf in window if kf.frame_index in self.energy_th]
        ids = [kf.frame_index for kf in frames]
        out = {fid: np.zeros(len(m), bool) for fid, m in leaving.items()}
        if len(frames) < 2 or not any(np.any(leaving.get(i, False)) for i in ids):
            return out
        self.prior = self.prior.keep(ids)
        sel = {i: np.flatnonzero(leaving[i]) if i in leaving else np.zeros(0, np.int64)
               for i in ids}
        proxies = [SimpleNamespace(frame_index=kf.frame_index, T_world_cam=kf.T_world_cam,
                                   affine=kf.affine, pyramid=kf.pyramid,
                                   active=kf.active.subset(sel[kf.frame_index]))
                   for kf in frames]
        th = np.array([self.energy_th[i] for i in ids])
        aff_prior = np.stack([self.aff_prior.get(kf.frame_index, self._prior_mean(kf))
                              for kf in frames]).astype(np.float64)
        prob, kept = build_window(proxies, self.K, th, aff_prior, self._images)
        if s.fej and self.prior.n_frames:
            prob.T_fej = fej_poses(self.prior, ids)
        lin = linearize(prob, s.huber, True, parallel=s.parallel)
        n_in, _ = point_quality(lin)
        inlier = (n_in >= s.marg_min_res) & (lin.H_dd > s.marg_min_idepth_h)
        if inlier.any():
            self.prior = marginalize_points(self.prior, prob, ids, np.flatnonzero(inlier),
                                            s.huber, s.marg_weight, s.fej)
        start = 0
        for f, fid in enumerate(ids):
            k = kept[f]
            if fid in out and k.size:
                out[fid][sel[fid][k]] = inlier[start:start + k.size]
            start += k.size
        self.last_marg_points_ms = 1e3 * (time.perf_counter() - t0)
        log.debug("marginalised %d of %d leaving points: prior on %d frames, %.1f ms",
                  int(inlier.sum()), prob.n_points, self.prior.n_frames,
                  self.last_marg_points_ms)
        return out

    def optimize(self, window: list[Any]) -> OptimizeResult | None:
        """Optimise the window in place (poses, affine, idepths) and drop outlier points."""
        if len(window) < 2 or sum(len(kf.active) for kf in window) == 0:
            return None
        t0 = time.perf_counter()
        w_a, w_b = self.affine_weights(window)
        s = dataclasses.replace(self.settings, affine_prior_a=w_a, affine_prior_b=w_b)
        for kf in window:
            self.aff_prior.setdefault(kf.frame_index, self._prior_mean(kf))
        fresh = [f for f, kf in enumerate(window) if kf.frame_index not in self.energy_th]
        th = np.array([self.energy_th.get(kf.frame_index, 0.0) for kf in window])
        th[fresh] = 8.0 * 8.0 * 8.0
        prior = np.stack([self.aff_prior[kf.frame_index] for kf in window])
        prob, kept = build_window(window, self.K, th, prior, self._images)
        t1 = time.perf_counter()
        term = None
        if s.marginalize and self.prior.n_frames:
            ids = [kf.frame_index for kf in window]
            self.prior = self.prior.keep(ids)  # frames gone without marginalisation (reset)
            if self.prior.n_frames:
                term = PriorTerm.for_window(self.prior, ids)
                if s.fej:  # live residuals of prior frames: Jacobians at x0
                    prob.T_fej = fej_poses(self.prior, ids)
        aff_w = (s.affine_prior_a, s.affine_prior_b)
        if fresh:  # thresholds from the pair energies alone (no Jacobians needed)
            lin = linearize(prob, s.huber, False, affine_prior=aff_w, parallel=s.parallel)
            for f in fresh:
                prob.energy_th[f] = frame_energy_threshold(lin, f)
                self.energy_th[window[f].frame_index] = float(prob.energy_th[f])
        lin = linearize(prob, s.huber, True, affine_prior=aff_w, parallel=s.parallel)
        d_before = prob.idepth.copy()
        res, lin = optimize_problem(prob, s, lin, term)
        drop = outlier_points(lin, prob.idepth, s.min_good, s.max_idepth_ratio)
        ok = ~drop & (d_before > 0) & (prob.idepth > 0)
        if ok.any():
            res.depth_ratio = float(np.median(d_before[ok] / prob.idepth[ok]))
        in_newest, stale = newest_pair_states(lin, prob.host)
        res.in_newest = per_keyframe(kept, drop, in_newest)
        res.stale = per_keyframe(kept, drop, stale)
        res.removed = write_back(window, prob, kept, drop)
        self._last_problem = ([kf.frame_index for kf in window], prob, ~drop)
        live = {kf.frame_index for kf in window}
        for d in (self.energy_th, self.aff_prior):
            for k in [k for k in d if k not in live]:
                del d[k]
        res.times_ms["build"] = 1e3 * (t1 - t0)
        res.times_ms["total"] = 1e3 * (time.perf_counter() - t0)
        log.debug("BA: %d its (%d acc), rmse %.3f -> %.3f, %d pts, %d res, %d removed, %.1f ms",
                  res.iterations, res.accepted, res.rmse_start, res.rmse_end, res.n_points,
                  res.n_residuals, res.removed, res.times_ms["total"])
        self.last = res
        return res
