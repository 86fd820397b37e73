"""Coarse-to-fine two-frame direct tracker (DSO's CoarseTracker) with optional FlowNorm.

The reference (host) keyframe holds per-level inverse-depth point sets; ``track`` aligns a
target pyramid to it from a queue of trial poses, level by level from the coarsest, with
Levenberg–Marquardt on (v, ω, α, β). See ``docs/tracker.md`` for the formulation.

Convention:
    ``T_target_host`` (4,4) float64 maps host-camera coordinates to target-camera coordinates;
    increments are left-multiplied, ``T ← exp(δ)·T`` with δ = (v, ω). Affine brightness
    ``(α, β)`` is relative, host to target: ``I_t ≈ exp(α)·I_h + β``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Protocol

import numpy as np

from flownorm_vo.errors import ConfigError
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.kernels import coarse_depth as kdepth
from flownorm_vo.kernels import coarse_depth_reference as kdepth_ref
from flownorm_vo.kernels import photometric as ph
from flownorm_vo.kernels import photometric_reference as ph_ref


class FlowPositions(Protocol):
    """What the tracker needs of a flow (``flownorm_vo.flow.base.FlowField`` provides it)."""

    def positions_at_level(
        self, u: np.ndarray, v: np.ndarray, level: int, image_size: tuple[int, int]
    ) -> tuple[np.ndarray, np.ndarray]: ...

    def sigma_at_level(self, level: int, image_size: tuple[int, int]) -> float: ...


ALIGNMENTS = ("photometric", "featuremetric")
FEATURE_CHOICES = ("descriptor_fields", "learned", "intensity")


@dataclass
class TrackerConfig:
    """Numbers of the coarse tracker; defaults are DSO's (settings.cpp, CoarseTracker.cpp)."""

    huber_threshold: float = 9.0  # setting_huberTH (intensity units)
    cutoff_threshold: float = 20.0  # setting_coarseCutoffTH
    cutoff_saturation_fraction: float = 0.6  # double the cutoff while more are saturated
    max_cutoff_repeat: float = 50.0
    max_iterations: tuple[int, ...] = (10, 20, 50, 50, 50)  # per level, level 0 first
    lambda_init: float = 0.01
    lambda_accept: float = 0.5
    lambda_reject: float = 4.0
    lambda_extrapolation_limit: float = 0.001
    increment_break: float = 1e-3  # stop the level when |inc| ≤ this
    abort_factor: float = 1.5  # abort a try when rmse[l] > abort_factor·achieved[l]
    retrack_threshold: float = 1.5  # stop trying when achieved[0] < reference_rmse·this
    # DSO's parameter scaling; its "SCALE_XI_ROT" acts on the first three (translation).
    scale_translation: float = 1.0
    scale_rotation: float = 0.5
    scale_affine_a: float = 10.0
    scale_affine_b: float = 1000.0
    optimize_affine_a: bool = True
    optimize_affine_b: bool = True
    max_affine_a: float = 1.2  # |α| above this fails the try
    max_affine_b: float = 200.0  # |β| above this fails the try
    flownorm_levels: int = 2  # FlowNorm on this many coarsest levels when a flow is given
    # FlowNorm's ladder ended above retrack_threshold: also run it without the flow, keep
    # the lower level-0 RMSE (docs/precision.md, "FlowNorm's fallback")
    flownorm_fallback: bool = True
    point_margin: int = 2  # reference points keep this distance from the level border
    # Feature-metric alignment (frontend/feature_tracker.py, docs/featuremetric.md).
    alignment: str = field(default="photometric", metadata={
        "help": "residuals of the frame tracker: photometric (intensities, affine brightness) "
                "or featuremetric (C-channel feature maps, pose only)",
        "choices": ALIGNMENTS})
    features: str = field(default="learned", metadata={
        "help": "feature extractor of the feature-metric tracker (make_feature_extractor): "
                "learned (shipped weights, GN-Net loss) or descriptor_fields (no training)",
        "choices": FEATURE_CHOICES})
    feature_huber_threshold: float = field(default=0.5, metadata={
        "help": "Huber threshold on the residual norm |r| (feature units)", "low": 0.0})
    feature_cutoff_threshold: float = field(default=2.0, metadata={
        "help": "residual norms above this saturate (feature units; doubled while too many "
                "do, as cutoff_threshold)", "low": 0.0})

    def __post_init__(self) -> None:
        self.max_iterations = tuple(int(k) for k in self.max_iterations)
        for f in fields(self):
            val = getattr(self, f.name)
            if isinstance(val, bool) or f.name == "max_iterations":
                continue
            if isinstance(val, str) and f.metadata.get("choices"):
                if val not in f.metadata["choices"]:
                    raise ConfigError(f"tracker.{f.name} is {val!r}; allowed values: "
                                      + ", ".join(repr(c) for c in f.metadata["choices"]))
                continue
            if not (isinstance(val, int | float) and math.isfinite(val)):
                raise ConfigError(f"tracker.{f.name} must be a finite number, got {val!r}")
        positive = (
            "huber_threshold", "cutoff_threshold", "lambda_init", "lambda_accept",
            "lambda_reject", "lambda_extrapolation_limit", "scale_translation", "scale_rotation",
            "scale_affine_a", "scale_affine_b", "max_affine_a", "max_affine_b", "abort_factor",
            "retrack_threshold", "max_cutoff_repeat", "feature_huber_threshold",
            "feature_cutoff_threshold",
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise ConfigError(f"tracker.{name} must be > 0, got {getattr(self, name)}")
        if not self.max_iterations or min(self.max_iterations) < 0:
            raise ConfigError(f"tracker.max_iterations must be non-negative, got "
                              f"{self.max_iterations}")
        if self.flownorm_levels < 0:
            raise ConfigError(f"tracker.flownorm_levels must be ≥ 0, got {self.flownorm_levels}")
        if self.point_margin < 2:
            raise ConfigError(f"tracker.point_margin must be ≥ 2, got {self.point_margin}")


@dataclass
class TrackResult:
    """Outcome of :meth:`CoarseTracker.track`.

    ``rmse`` is the per-level RMSE sqrt(E/N) of the winning try (plain Huber energy, level 0
    first), ``achieved_rmse`` the per-level minimum over the tries run (DSO's achievedRes);
    ``flow_t`` / ``flow_rt`` are the mean squared pixel shifts of level-0 points under the
    translation-only / full motion (DSO's keyframe indicators, ``flow_r`` is always 0).
    On failure the pose is the first try's start pose and the indicators are NaN.
    """

    T_target_host: np.ndarray
    affine: np.ndarray
    rmse: np.ndarray
    achieved_rmse: np.ndarray
    inlier_fraction: float
    success: bool
    trial_index: int
    iterations: list[int]
    trials_run: int
    flow_t: float
    flow_r: float
    flow_rt: float
    flownorm_used: bool = False
    cutoff_repeats: list[float] = field(default_factory=list)

    def lost(self, max_rmse: float) -> bool:
        """Tracking lost: failed, not finite, or a level-0 RMSE above ``max_rmse`` (a
        black, corrupted or unrelated frame "converges" to a huge residual)."""
        if not self.success or not math.isfinite(self.rmse[0]):
            return True
        if not all(math.isfinite(x) for x in (self.flow_t, self.flow_rt)):
            return True
        return bool(self.rmse[0] > max_rmse)


@dataclass
class _Try:
    ok: bool
    T: np.ndarray
    affine: np.ndarray
    rmse: np.ndarray
    iterations: list[int]
    repeats: list[float]
    stats0: np.ndarray | None


class CoarseTracker:
    """Frame-to-keyframe direct alignment on the pyramid (DSO ``CoarseTracker``)."""

    def __init__(self, config: TrackerConfig | None = None, impl: str = "numba") -> None:
        """``impl="numpy"`` runs the reference twins (benchmarks/tests only)."""
        if impl not in ("numba", "numpy"):
            raise ValueError(f"impl must be 'numba' or 'numpy', got {impl!r}")
        self.config = config or TrackerConfig()
        self.impl = impl
        self._lm = ph.lm_level if impl == "numba" else ph_ref.lm_level
        self.host: Pyramid | None = None
        self.points: list[np.ndarray] = []
        # FLOW_NORM; FLOW_LITERAL (the paper's printed cases) for tests and benchmarks only
        self.flow_mode = ph.FLOW_NORM

    # ------------------------------------------------------------------ reference
    def set_reference(
        self,
        host: Pyramid,
        u: np.ndarray,
        v: np.ndarray,
        idepth: np.ndarray,
        weight: np.ndarray | None = None,
    ) -> None:
        """Build the per-level point sets from level-0 points (u, v, idepth, weight) (N,) each.

        As DSO's ``makeCoarseDepthL0``: weighted sums at the rounded level-0 pixel, 2×2 sums to
        coarser levels, one dilation per level (diagonal neighbours on levels 0–1, direct ones
        from level 2), then one point per filled pixel with the weighted-mean inverse depth.
        Points with non-finite or non-positive inverse depth are dropped.
        """
        u = np.ascontiguousarray(u, dtype=np.float64).ravel()
        v = np.ascontiguousarray(v, dtype=np.float64).ravel()
        idepth = np.ascontiguousarray(idepth, dtype=np.float64).ravel()
        weight = (np.ones_like(idepth) if weight is None
                  else np.ascontiguousarray(weight, dtype=np.float64).ravel())
        if not (u.shape == v.shape == idepth.shape == weight.shape):
            raise ValueError("u, v, idepth and weight must have the same length")
        mod = kdepth if self.impl == "numba" else kdepth_ref
        sum_id, sum_w = mod.splat_idepth(u, v, idepth, weight, host.width, host.height)
        self.points = []
        for lvl in range(host.n_levels):
            if lvl > 0:
                sum_id, sum_w = mod.sum2x2(sum_id), mod.sum2x2(sum_w)
            d_id, d_w = mod.dilate_idepth(sum_id, sum_w, lvl < 2)
            pts = mod.extract_points(d_id, d_w, host.images[lvl], self.config.point_margin)
            self.points.append(np.ascontiguousarray(pts))
        self.host = host

    # ---------------------------------------------------------------------- track
    def _params(self, level: int, sigma: float, flow_stats: bool) -> np.ndarray:
        c = self.config
        max_it = c.max_iterations[min(level, len(c.max_iterations) - 1)]
        return np.array([
            c.cutoff_threshold, c.huber_threshold, float(max_it), c.lambda_init,
            c.lambda_accept, c.lambda_reject, c.lambda_extrapolation_limit, c.increment_break,
            sigma, 1.0 if flow_stats else 0.0, c.cutoff_saturation_fraction, c.max_cutoff_repeat,
        ])

    def _flow_inputs(
        self, flow: FlowPositions | None
    ) -> tuple[list[np.ndarray | None], list[float]]:
        """Flow positions p° (N_l, 2) and σ per level (None where FlowNorm is off)."""
        assert self.host is not None
        n_levels = self.host.n_levels
        flow_uv: list[np.ndarray | None] = [None] * n_levels
        sigma = [0.0] * n_levels
        if flow is None:
            return flow_uv, sigma
        size = (self.host.width, self.host.height)
        for lvl in range(max(0, n_levels - self.config.flownorm_levels), n_levels):
            pts = self.points[lvl]
            fu, fv = flow.positions_at_level(pts[:, 0].copy(), pts[:, 1].copy(), lvl, size)
            flow_uv[lvl] = np.ascontiguousarray(np.stack([fu, fv], axis=1), dtype=np.float64)
            sigma[lvl] = float(flow.sigma_at_level(lvl, size))
        return flow_uv, sigma

    def _align_level(self, target: Pyramid, lvl: int, T: np.ndarray, aff: np.ndarray,
                     fuv: np.ndarray | None, sigma: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """LM on one level from (T, aff): ``(T, aff, stats, info)`` of ``lm_level``."""
        c = self.config
        scales = np.array([c.scale_translation] * 3 + [c.scale_rotation] * 3
                          + [c.scale_affine_a, c.scale_affine_b])
        opt_aff = np.array([c.optimize_affine_a, c.optimize_affine_b])
        mode = ph.FLOW_NONE if fuv is None else self.flow_mode
        return self._lm(
            self.points[lvl], target.img3[lvl], target.cam(lvl), T, aff,
            self._params(lvl, sigma, lvl == 0), scales, opt_aff,
            np.zeros((0, 2)) if fuv is None else fuv, mode,
        )

    def _affine_ok(self, aff: np.ndarray) -> bool:
        """DSO's check that the optimised brightness parameters did not explode."""
        c = self.config
        return not ((c.optimize_affine_a and abs(aff[0]) > c.max_affine_a)
                    or (c.optimize_affine_b and abs(aff[1]) > c.max_affine_b))

    def _final_stats(self, target: Pyramid, T: np.ndarray, stats0: np.ndarray) -> np.ndarray:
        """Level-0 statistics of the finished try (the keyframe rule's flow indicators)."""
        return stats0

    def _track_one(
        self,
        target: Pyramid,
        T0: np.ndarray,
        aff0: np.ndarray,
        flow_uv: list[np.ndarray | None],
        sigma: list[float],
        achieved: np.ndarray,
    ) -> _Try:
        """One try (DSO ``trackNewestCoarse``): coarse to fine from (T0, aff0)."""
        c = self.config
        n_levels = target.n_levels
        T = np.ascontiguousarray(T0, dtype=np.float64)
        aff = np.ascontiguousarray(aff0, dtype=np.float64)
        rmse = np.full(n_levels, np.nan)
        iterations = [0] * n_levels
        repeats = [1.0] * n_levels
        stats0 = None
        have_repeated = False
        lvl = n_levels - 1
        while lvl >= 0:
            T, aff, stats, info = self._align_level(target, lvl, T, aff, flow_uv[lvl],
                                                    sigma[lvl])
            iterations[lvl] += int(info[0])
            repeats[lvl] = float(info[2])
            n = stats[ph.S_COUNT]
            rmse[lvl] = math.sqrt(stats[ph.S_ENERGY] / n) if n > 0 else math.nan
            if lvl == 0:
                stats0 = stats
            if not self._affine_ok(aff):
                return _Try(False, T, aff, rmse, iterations, repeats, None)
            if not math.isfinite(rmse[lvl]) or rmse[lvl] > c.abort_factor * achieved[lvl]:
                return _Try(False, T, aff, rmse, iterations, repeats, None)
            if info[2] > 1.0 and not have_repeated:
                have_repeated = True  # DSO's "REPEAT LEVEL": run this level once more
                continue
            lvl -= 1
        assert stats0 is not None
        return _Try(True, T, aff, rmse, iterations, repeats, self._final_stats(target, T, stats0))

    def _ladder(self, target: Pyramid,
                initial_poses: Sequence[tuple[np.ndarray, Sequence[float] | np.ndarray]],
                flow_uv: list[np.ndarray | None], sigma: list[float],
                reference_rmse: float | None
                ) -> tuple[_Try | None, int, np.ndarray, int, bool]:
        """The trial ladder: ``(best try, its index, achieved RMSE per level, tries run,
        good)``; ``good``: it stopped at a try below ``reference_rmse · retrack_threshold``."""
        n_levels = target.n_levels
        achieved = np.full(n_levels, np.nan)
        best: _Try | None = None
        best_index = -1
        trials_run = 0
        for k, (T0, aff0) in enumerate(initial_poses):
            trials_run += 1
            tr = self._track_one(target, np.asarray(T0, float), np.asarray(aff0, float),
                                 flow_uv, sigma, achieved)
            if tr.ok and math.isfinite(tr.rmse[0]) and not (tr.rmse[0] >= achieved[0]):
                best, best_index = tr, k
            if best is not None:
                for lvl in range(n_levels):
                    if not math.isfinite(achieved[lvl]) or achieved[lvl] > tr.rmse[lvl]:
                        achieved[lvl] = tr.rmse[lvl]
            if (best is not None and reference_rmse is not None
                    and achieved[0] < reference_rmse * self.config.retrack_threshold):
                return best, best_index, achieved, trials_run, True
        return best, best_index, achieved, trials_run, False

    def track(
        self,
        target: Pyramid,
        initial_poses: Sequence[tuple[np.ndarray, Sequence[float] | np.ndarray]],
        flow: FlowPositions | None = None,
        reference_rmse: float | None = None,
    ) -> TrackResult:
        """Align ``target`` to the reference from each trial ``(T_target_host, (α, β))`` in turn.

        A try becomes the best when it succeeds with a finite level-0 RMSE below every earlier
        one; ``achieved_rmse`` collects the per-level minima, and later tries abort at a level
        whose RMSE exceeds ``abort_factor`` times it. Trying stops once
        ``achieved_rmse[0] < reference_rmse · retrack_threshold`` (``None``: run every try;
        DSO starts with 100). With ``flow``, FlowNorm acts on the ``flownorm_levels`` coarsest
        levels; with ``flownorm_fallback``, when FlowNorm's ladder ends without reaching
        ``reference_rmse · retrack_threshold``, the ladder runs again without the flow and
        the lower level-0 RMSE wins (``flownorm_used`` is then False). Convention: poses
        are T_target_host, affine is host → target.
        """
        if self.host is None:
            raise RuntimeError("CoarseTracker.track called before set_reference")
        if target.n_levels != self.host.n_levels or target.size(0) != self.host.size(0):
            raise ValueError("target pyramid must match the reference pyramid's size and levels")
        if len(initial_poses) == 0:
            raise ValueError("initial_poses must hold at least one (T_target_host, affine)")
        flow_uv, sigma = self._flow_inputs(flow)
        n_levels = target.n_levels
        best, best_index, achieved, trials_run, good = self._ladder(
            target, initial_poses, flow_uv, sigma, reference_rmse)
        flownorm_used = any(f is not None for f in flow_uv)
        if flownorm_used and self.config.flownorm_fallback and reference_rmse is not None \
                and not good:
            # FlowNorm did not reach a good fit: DSO's plain ladder too, the better fit wins
            plain = self._ladder(target, initial_poses, [None] * n_levels, [0.0] * n_levels,
                                 reference_rmse)
            trials_run += plain[3]
            if plain[0] is not None and (best is None or plain[0].rmse[0] < best.rmse[0]):
                best, best_index, achieved = plain[0], plain[1], plain[2]
                flownorm_used = False
        if best is None or best.stats0 is None:
            T0, aff0 = initial_poses[0]
            return TrackResult(
                T_target_host=np.array(T0, float), affine=np.array(aff0, float),
                rmse=np.full(n_levels, np.nan), achieved_rmse=achieved, inlier_fraction=0.0,
                success=False, trial_index=-1, iterations=[0] * n_levels,
                trials_run=trials_run, flow_t=math.nan, flow_r=math.nan, flow_rt=math.nan,
                flownorm_used=flownorm_used,
            )
        st = best.stats0
        n_pts = max(len(self.points[0]), 1)
        inliers = st[ph.S_COUNT] * (1.0 - st[ph.S_SATURATED]) / n_pts
        return TrackResult(
            T_target_host=best.T, affine=best.affine, rmse=best.rmse, achieved_rmse=achieved,
            inlier_fraction=float(inliers), success=True, trial_index=best_index,
            iterations=best.iterations, trials_run=trials_run, flow_t=float(st[ph.S_FLOW_T]),
            flow_r=float(st[ph.S_FLOW_R]), flow_rt=float(st[ph.S_FLOW_RT]),
            flownorm_used=flownorm_used, cutoff_repeats=best.repeats,
        )
