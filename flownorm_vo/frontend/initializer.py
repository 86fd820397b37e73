"""Monocular initialisation: DSO's coarse initializer or a flow-seeded one, behind one interface.

* ``method="coarse"`` (DSO ``CoarseInitializer``): points of the first frame on every pyramid
  level, ρ = 1; each following frame is aligned to the first with pose, affine brightness and
  every ρ optimised jointly (Schur-eliminated per point), under the α regulariser (ρ → 1,
  t → 0) until the α energy exceeds α_K·N ("snap"), then with neighbour smoothing. Succeeds
  ``frames_after_snap`` frames after snapping. Each frame starts from the previous frame's
  solution, so the motion between consecutive frames must stay inside the photometric basin.
* ``method="flow"``: flow from the first to the current frame at high-gradient pixels →
  essential matrix (RANSAC) → pose and triangulated ρ → cheirality/parallax checks → a few
  photometric iterations of pose + ρ with the same kernels. Waits (returns None) while the
  median parallax is below ``min_parallax_deg``. Works at any frame skip the flow survives.

A failure (too little parallax, too few inliers, residual too high) is returned as an
``InitResult`` with ``success=False`` and a reason, kept in ``Initializer.failures``, and the
initializer re-seeds itself with that frame as the new first frame, so later frames retry.

Convention:
    ``T_second_first`` (4×4 float64) maps first-camera coordinates to the coordinates of the
    frame that completed the initialisation; points are level-0 DSO pixels of the first frame
    with ρ scaled so that mean ρ = 1 (and t scaled to match), as DSO's
    ``initializeFromInitializer``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from flownorm_vo.errors import ConfigError
from flownorm_vo.flow.base import FlowField
from flownorm_vo.frontend.init_coarse import (
    CoarseOptimizer,
    LevelOutcome,
    LevelPoints,
    host_colors,
    link_parents,
    make_level_points,
    propagate_down,
    propagate_up,
    select_grid,
)
from flownorm_vo.frontend.init_flow import correspondences, two_view_candidates
from flownorm_vo.frontend.pixel_selection import PixelSelector
from flownorm_vo.frontend.pyramid import Pyramid

log = logging.getLogger(__name__)

METHODS = ("coarse", "flow")

REASON_PARALLAX = "too little parallax"
REASON_INLIERS = "too few inliers"
REASON_RESIDUAL = "residual too high"


@dataclass
class InitializerConfig:
    """Settings of both initializers (DSO's values where DSO has one).

    Common: method, n_levels (None: DSO's level count), huber (intensity units), max_frames
    (frames after the first before giving up), max_rmse (level-0 pattern RMSE above which the
    result is a failure), optimize_affine (False: images are photometrically calibrated
    irradiance, as DSO mode 0 whose affine priors of 1e12/1e8 all but fix it), seed.
    Coarse: densities (points per level as a fraction of W0·H0, DSO {0.03, 0.05, 0.15, 0.5,
    1}), min_gradient (|∇I| floor of the coarser levels' selection), iterations (LM iterations
    per level, DSO {5, 5, 10, 30, 50}), alpha_w (α_W = 150²), alpha_k (α_K = 2.5²),
    coupling_weight (1), reg_weight (0.8), n_neighbours (10), max_pixel_step (0.25 px),
    frames_after_snap (5), min_good_fraction (of level-0 points still valid).
    Flow: flow_points (level-0 points wanted), ransac_threshold_px, ransac_prob,
    min_inliers, min_inlier_fraction (of the matched points), min_parallax_deg (median),
    refine_levels (pyramid levels of the photometric refinement, coarse to fine),
    refine_iterations (per level), flow_prior_weight (coupling of ρ to the triangulation),
    n_candidates (best-MSAC pose hypotheses refined photometrically; the lowest RMSE
    wins; 1 = trust the geometric ranking, which is better on near-planar views);
    max_refine_change: drop points whose refined ρ moved more than this fraction from the
    triangulated seed; ambiguity_margin / ambiguity_rot_deg / ambiguity_tdir_deg: wait (None)
    while another hypothesis within that relative MSAC margin differs by more than these
    angles.
    """

    method: str = "flow"
    n_levels: int | None = None
    huber: float = 9.0
    max_frames: int = 20
    max_wait_frames: int = 4
    max_rmse: float = 12.0
    optimize_affine: bool = True
    seed: int = 0
    densities: tuple[float, ...] = (0.03, 0.05, 0.15, 0.5, 1.0)
    min_gradient: float = 3.0
    iterations: tuple[int, ...] = (5, 5, 10, 30, 50)
    alpha_w: float = 150.0**2
    alpha_k: float = 2.5**2
    coupling_weight: float = 1.0
    reg_weight: float = 0.8
    n_neighbours: int = 10
    max_pixel_step: float = 0.25
    frames_after_snap: int = 5
    min_good_fraction: float = 0.3
    flow_points: int = 2000
    ransac_threshold_px: float = 1.0
    ransac_prob: float = 0.999
    min_inliers: int = 100
    min_inlier_fraction: float = 0.5
    min_parallax_deg: float = 1.0
    refine_levels: tuple[int, ...] = (2, 1, 0)
    refine_iterations: int = 8
    flow_prior_weight: float = 1.0
    n_candidates: int = 1
    max_refine_change: float = 0.1
    ambiguity_margin: float = 0.1
    ambiguity_rot_deg: float = 1.0
    ambiguity_tdir_deg: float = 10.0

    def validate(self) -> InitializerConfig:
        """Raise ConfigError on a value out of range; returns self."""
        if self.method not in METHODS:
            raise ConfigError(f"init.method must be one of {METHODS}, got {self.method!r}")
        positive = ("huber", "max_rmse", "alpha_w", "alpha_k", "max_pixel_step",
                    "ransac_threshold_px", "min_parallax_deg")
        for key in positive:
            if not getattr(self, key) > 0:
                raise ConfigError(f"init.{key} must be > 0, got {getattr(self, key)}")
        for key in ("max_frames", "max_wait_frames", "frames_after_snap", "flow_points",
                    "min_inliers", "refine_iterations", "n_neighbours", "n_candidates"):
            if int(getattr(self, key)) < 1:
                raise ConfigError(f"init.{key} must be >= 1, got {getattr(self, key)}")
        for key in ("min_good_fraction", "min_inlier_fraction", "reg_weight"):
            if not 0.0 <= getattr(self, key) <= 1.0:
                raise ConfigError(f"init.{key} must be in [0, 1], got {getattr(self, key)}")
        if not 0.0 < self.ransac_prob < 1.0:
            raise ConfigError(f"init.ransac_prob must be in (0, 1), got {self.ransac_prob}")
        if len(self.densities) < 1 or len(self.iterations) < 1:
            raise ConfigError("init.densities and init.iterations must not be empty")
        return self


@dataclass
class InitResult:
    """Outcome of an initialisation attempt.

    success; T_second_first (4,4) float64; points (N, 3) float64 rows (u, v, ρ) in level-0
    pixels of the first frame, mean ρ = 1 (empty on failure); rmse: level-0 photometric RMSE
    (intensity units, per pattern pixel); reason: "" on success, else why it failed;
    method; frames: frames after the first one that were used; n_inliers; parallax_deg:
    median parallax of the points (flow method; NaN for coarse).
    """

    success: bool
    T_second_first: np.ndarray
    points: np.ndarray
    rmse: float
    reason: str = ""
    method: str = ""
    frames: int = 0
    n_inliers: int = 0
    parallax_deg: float = math.nan
    info: dict = field(default_factory=dict)


def _failure(method: str, reason: str, frames: int, T: np.ndarray | None = None,
             rmse: float = math.nan, n_inliers: int = 0, parallax: float = math.nan,
             **info) -> InitResult:
    return InitResult(False, np.eye(4) if T is None else T, np.zeros((0, 3)), rmse, reason,
                      method, frames, n_inliers, parallax, dict(info))


def _normalise_scale(T: np.ndarray, idepth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scale ρ to mean 1 and t by the same factor (DSO ``initializeFromInitializer``)."""
    m = float(np.mean(idepth)) if idepth.size else 1.0
    if not (m > 0 and math.isfinite(m)):
        return T, idepth
    T = T.copy()
    T[:3, 3] *= m
    return T, idepth / m


def _select_level0(selector: PixelSelector, pyr: Pyramid, want: int) -> np.ndarray:
    """(N, 2) float64 level-0 pixels: DSO's PixelSelector (grid fallback below 3 levels)."""
    margin = 4
    if pyr.n_levels >= 3:
        dx = [pyr.img3[lvl][:, :, 1] for lvl in range(3)]
        dy = [pyr.img3[lvl][:, :, 2] for lvl in range(3)]
        tmap = selector.select(dx, dy, int(want))
        ys, xs = np.nonzero(tmap)
        uv = np.stack([xs, ys], axis=1).astype(np.float64)
    else:
        uv = select_grid(pyr.grad_sq[0], int(want), margin, 3.0)
    w, h = pyr.size(0)
    keep = ((uv[:, 0] >= margin) & (uv[:, 1] >= margin) & (uv[:, 0] < w - margin)
            & (uv[:, 1] < h - margin))
    return np.ascontiguousarray(uv[keep])


def _angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    c = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.rad2deg(np.arccos(np.clip(c, -1.0, 1.0))))


def _ambiguous(cands: list, cfg: InitializerConfig) -> bool:
    """True if a pose hypothesis scoring within ``ambiguity_margin`` of the best differs from it
    by more than ``ambiguity_rot_deg`` or ``ambiguity_tdir_deg`` (translation direction)."""
    best = cands[0]
    for g in cands[1:]:
        if g.score > best.score * (1.0 + cfg.ambiguity_margin):
            break
        tdir = float(np.rad2deg(np.arccos(np.clip(g.t @ best.t, -1.0, 1.0))))
        if _angle_deg(g.R, best.R) > cfg.ambiguity_rot_deg or tdir > cfg.ambiguity_tdir_deg:
            return True
    return False


# ---------------------------------------------------------------------------------------------


class _CoarseMethod:
    """DSO's coarse initializer (module docstring); one instance per first frame."""

    def __init__(self, cfg: InitializerConfig, pyr: Pyramid) -> None:
        self.cfg = cfg
        self.n_levels = pyr.n_levels
        self.opt = CoarseOptimizer(cfg.huber, 8 * 12.0**2 * 20.0, cfg.max_pixel_step,
                                   cfg.optimize_affine)
        selector = PixelSelector(seed=cfg.seed)
        w0, h0 = pyr.size(0)
        self.levels: list[LevelPoints] = []
        for lvl in range(self.n_levels):
            dens = cfg.densities[min(lvl, len(cfg.densities) - 1)]
            want = int(dens * w0 * h0)
            if lvl == 0:
                uv = _select_level0(selector, pyr, want)
            else:
                uv = select_grid(pyr.grad_sq[lvl], want, 4, cfg.min_gradient)
            self.levels.append(make_level_points(pyr.img3[lvl], uv, cfg.n_neighbours,
                                                 self.opt.outlier_energy))
        for lvl in range(self.n_levels - 1):
            link_parents(self.levels[lvl], self.levels[lvl + 1])
        self.T = np.eye(4)
        self.affine = np.zeros(2)
        self.snapped = False
        self.snapped_at = 0
        self.frame_id = 0

    def add_frame(self, pyr: Pyramid) -> InitResult | None:
        cfg = self.cfg
        top = self.n_levels - 1
        out0 = LevelOutcome(math.inf, 0, 0.0, 0)
        for lvl in range(top, -1, -1):
            if lvl < top:
                propagate_down(self.levels[lvl + 1], self.levels[lvl], self.snapped,
                               cfg.reg_weight)
            iters = cfg.iterations[min(lvl, len(cfg.iterations) - 1)]
            self.T, self.affine, self.snapped, out = self.opt.optimize(
                self.levels[lvl], pyr.img3[lvl], pyr.cam(lvl), self.T, self.affine, iters,
                cfg.alpha_w, cfg.alpha_k, cfg.coupling_weight, self.snapped, cfg.reg_weight,
                smooth=True,
            )
            if lvl == 0:
                out0 = out
        for lvl in range(1, self.n_levels):
            propagate_up(self.levels[lvl - 1], self.levels[lvl], self.snapped, cfg.reg_weight)
        self.frame_id += 1
        if not self.snapped:
            self.snapped_at = 0
        elif self.snapped_at == 0:
            self.snapped_at = self.frame_id
        pts = self.levels[0]
        rmse = math.sqrt(out0.energy / out0.n_res) if out0.n_res > 0 else math.inf
        good = float(pts.ok.mean()) if pts.n else 0.0
        info = dict(snapped=self.snapped, snapped_at=self.snapped_at, good_fraction=good)
        if good < cfg.min_good_fraction:
            return _failure("coarse", REASON_INLIERS, self.frame_id, self.T, rmse,
                            int(pts.ok.sum()), **info)
        if self.snapped and self.frame_id > self.snapped_at + cfg.frames_after_snap:
            if not rmse <= cfg.max_rmse:
                return _failure("coarse", REASON_RESIDUAL, self.frame_id, self.T, rmse,
                                int(pts.ok.sum()), **info)
            rho = pts.idepth[pts.ok]
            T, rho = _normalise_scale(self.T, rho)
            points = np.column_stack([pts.uv[pts.ok], rho])
            return InitResult(True, T, points, rmse, "", "coarse", self.frame_id,
                              int(pts.ok.sum()), math.nan, info)
        if self.frame_id >= cfg.max_frames:
            reason = REASON_RESIDUAL if self.snapped else REASON_PARALLAX
            return _failure("coarse", reason, self.frame_id, self.T, rmse, int(pts.ok.sum()),
                            **info)
        return None


class _FlowMethod:
    """Flow-seeded initializer (module docstring); one instance per first frame."""

    def __init__(self, cfg: InitializerConfig, pyr: Pyramid, image: np.ndarray,
                 K: np.ndarray) -> None:
        self.cfg = cfg
        self.K = K
        self.first = pyr
        self.first_image = image
        self.uv = _select_level0(PixelSelector(seed=cfg.seed), pyr, cfg.flow_points)
        self.frame_id = 0
        self.opt = CoarseOptimizer(cfg.huber, 8 * 12.0**2 * 20.0, cfg.max_pixel_step,
                                   cfg.optimize_affine)
        self._flow_source = None

    def _flow(self, image: np.ndarray) -> FlowField:
        if self._flow_source is None:
            from flownorm_vo.flow.dis import DisFlowSource

            self._flow_source = DisFlowSource()
        return self._flow_source.predict(self.first_image, image)

    def add_frame(self, pyr: Pyramid, image: np.ndarray, flow: FlowField | None
                  ) -> InitResult | None:
        cfg = self.cfg
        self.frame_id += 1
        fid = self.frame_id
        w, h = self.first.size(0)
        if flow is None:
            flow = self._flow(image)
        p2, keep = correspondences(flow, self.uv, w, h)
        n_match = int(keep.sum())
        if n_match < cfg.min_inliers:
            return _failure("flow", REASON_INLIERS, fid, n_inliers=n_match, matched=n_match)
        p1 = self.uv[keep]
        p2 = p2[keep]
        cands = two_view_candidates(p1, p2, self.K, cfg.ransac_threshold_px, cfg.ransac_prob,
                                    seed=cfg.seed)
        if cands:
            # parallax first: under pure rotation every t fits and cheirality is random
            c0 = cands[0]
            par0 = float(np.median(c0.parallax_deg[c0.consistent])) if c0.consistent.any() else 0.0
            if par0 < cfg.min_parallax_deg and c0.consistent.sum() >= cfg.min_inliers:
                if fid >= cfg.max_frames:
                    return _failure("flow", REASON_PARALLAX, fid,
                                    n_inliers=int(c0.consistent.sum()), parallax=par0)
                return None
        cands = [g for g in cands if g.inliers.sum() >= cfg.min_inliers
                 and g.inliers.sum() >= cfg.min_inlier_fraction * n_match]
        if not cands:
            # noisy flow on a small baseline often fits no motion well yet: keep the first
            # frame a few frames longer; then give up and re-seed (at large frame skips the
            # flow to an ever more distant frame only gets worse)
            if fid < cfg.max_wait_frames:
                return None
            return _failure("flow", REASON_INLIERS, fid, n_inliers=0, matched=n_match)
        if _ambiguous(cands, cfg):
            # two different motions explain the matches about equally well (near-planar
            # view, small baseline): wait for more motion rather than guess
            if fid >= cfg.max_frames:
                return _failure("flow", REASON_PARALLAX, fid,
                                n_inliers=int(cands[0].inliers.sum()), ambiguous=True)
            return None
        best = None
        for geo in cands[: cfg.n_candidates]:
            n_inl = int(geo.inliers.sum())
            par = float(np.median(geo.parallax_deg[geo.inliers]))
            if par < cfg.min_parallax_deg:
                continue
            T = np.eye(4)
            T[:3, :3] = geo.R
            T[:3, 3] = geo.t
            uv = p1[geo.inliers]
            rho = 1.0 / geo.depth1[geo.inliers]
            T, rho = _normalise_scale(T, rho)
            rho_seed = rho
            T, rho, ok, rmse, affine = self._refine(pyr, T, uv, rho)
            # flow and photometry disagree on these depths: neither is to be trusted
            ok = ok & (np.abs(rho / rho_seed - 1.0) <= cfg.max_refine_change)
            trial = (rmse, T, rho, ok, affine, geo, n_inl, par, uv)
            log.debug("flow init candidate %s: rmse %.2f, %d inliers, parallax %.2f deg",
                      geo.source, rmse, n_inl, par)
            if best is None or rmse < best[0]:
                best = trial
        if best is None:
            par = float(np.median(cands[0].parallax_deg[cands[0].inliers]))
            if fid >= cfg.max_frames:
                return _failure("flow", REASON_PARALLAX, fid, n_inliers=int(
                    cands[0].inliers.sum()), parallax=par)
            return None
        rmse, T, rho, ok, affine, geo, n_inl, par, uv = best
        n_ok = int(ok.sum())
        info = dict(matched=n_match, essential_inliers=n_inl, affine=affine.tolist(),
                    candidate=geo.source, n_candidates=len(cands),
                    T_essential=np.column_stack([geo.R, geo.t]).tolist())
        if n_ok < cfg.min_inliers:
            return _failure("flow", REASON_INLIERS, fid, T, rmse, n_ok, par, **info)
        if not rmse <= cfg.max_rmse:
            return _failure("flow", REASON_RESIDUAL, fid, T, rmse, n_ok, par, **info)
        T, rho = _normalise_scale(T, rho[ok])
        return InitResult(True, T, np.column_stack([uv[ok], rho]), rmse, "", "flow", fid, n_ok,
                          par, info)

    def _refine(self, pyr: Pyramid, T: np.ndarray, uv0: np.ndarray, rho: np.ndarray):
        """Photometric pose + ρ refinement over ``refine_levels``; ρ coupled to the seed."""
        cfg = self.cfg
        affine = np.zeros(2)
        ok = np.ones(uv0.shape[0], dtype=bool)
        rmse = math.inf
        levels = [lvl for lvl in cfg.refine_levels if lvl < pyr.n_levels] or [0]
        for lvl in levels:
            s = 0.5**lvl
            uv = np.ascontiguousarray((uv0 + 0.5) * s - 0.5)
            pts = LevelPoints(
                uv=uv, color=host_colors(self.first.img3[lvl], uv), idepth=rho.copy(),
                idepth_reg=rho.copy(), last_hessian=np.zeros(uv.shape[0]),
                ok=ok & True, e_prev=np.full(uv.shape[0], self.opt.outlier_energy),
                neighbours=np.full((uv.shape[0], 1), -1, dtype=np.int64),
                parent=np.full(uv.shape[0], -1, dtype=np.int64),
            )
            pts.ok &= np.all(np.isfinite(pts.color), axis=1)
            T, affine, _, out = self.opt.optimize(
                pts, pyr.img3[lvl], pyr.cam(lvl), T, affine, cfg.refine_iterations, 0.0,
                cfg.alpha_k, cfg.flow_prior_weight, True, 0.0, smooth=False,
            )
            rho = pts.idepth
            if lvl == levels[-1]:
                ok = pts.ok
            rmse = math.sqrt(out.energy / out.n_res) if out.n_res > 0 else math.inf
        return T, rho, ok, rmse, affine


# ---------------------------------------------------------------------------------------------


class Initializer:
    """Monocular initialisation front door (``config.method`` picks the algorithm).

    Usage: ``set_first(image)`` once, then ``add_frame(image)`` per new frame until it returns
    a successful InitResult. None means "need more frames"; a failed InitResult is also kept
    in ``failures`` and the frame it failed on becomes the new first frame (a retry), so the
    caller just keeps feeding frames. For ``method="flow"`` pass ``flow`` from
    ``first_image`` to ``image`` (host = first frame) or None to compute DIS flow here.
    """

    def __init__(self, config: InitializerConfig, K: np.ndarray, width: int, height: int
                 ) -> None:
        self.config = config.validate()
        self.K = np.asarray(K, dtype=np.float64)
        if self.K.shape != (3, 3):
            raise ConfigError(f"K must be (3, 3), got {self.K.shape}")
        self.width = int(width)
        self.height = int(height)
        self.failures: list[InitResult] = []
        self.first_image: np.ndarray | None = None
        self.first_index = 0  # frames fed so far when the current first frame was set
        self._frames_fed = 0
        self._method: _CoarseMethod | _FlowMethod | None = None

    def _pyramid(self, image: np.ndarray, pyramid: Pyramid | None) -> Pyramid:
        img = np.asarray(image)
        if img.shape != (self.height, self.width):
            raise ValueError(f"image is {img.shape}, expected {(self.height, self.width)}")
        if pyramid is not None:
            if pyramid.size(0) != (self.width, self.height):
                raise ValueError("pyramid does not match the initializer's image size")
            return pyramid
        return Pyramid(np.ascontiguousarray(img, dtype=np.float32), self.K,
                       self.config.n_levels)

    def set_first(self, frame_image: np.ndarray, pyramid: Pyramid | None = None) -> None:
        """Start (or restart) from this frame: select its points, reset the state."""
        pyr = self._pyramid(frame_image, pyramid)
        self.first_image = np.asarray(frame_image, dtype=np.float32)
        self.first_index = self._frames_fed
        self._frames_fed += 1
        if self.config.method == "coarse":
            self._method = _CoarseMethod(self.config, pyr)
        else:
            self._method = _FlowMethod(self.config, pyr, self.first_image, self.K)

    def add_frame(self, image: np.ndarray, pyramid: Pyramid | None = None,
                  flow: FlowField | None = None) -> InitResult | None:
        """Feed the next frame; None = need more frames, else success or a reported failure."""
        if self._method is None:
            raise RuntimeError("Initializer.add_frame called before set_first")
        pyr = self._pyramid(image, pyramid)
        if isinstance(self._method, _CoarseMethod):
            res = self._method.add_frame(pyr)
        else:
            res = self._method.add_frame(pyr, np.asarray(image, dtype=np.float32), flow)
        self._frames_fed += 1
        if res is not None and not res.success:
            log.info("initialisation failed after %d frames (%s); retrying from this frame",
                     res.frames, res.reason)
            self.failures.append(res)
            self._frames_fed -= 1  # set_first counts this frame again
            self.set_first(image, pyr)
        return res
