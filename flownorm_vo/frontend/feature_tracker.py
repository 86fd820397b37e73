"""Coarse-to-fine two-frame feature-metric tracker (BA-Net-style), optionally with FlowNorm.

The :class:`CoarseTracker`'s algorithm with the photometric residual replaced by the C-channel
feature residual r_c = F_t,c(π(T·p)) − F_h,c(p) of :mod:`flownorm_vo.kernels.featuremetric`:
the same reference point sets (DSO's coarse depth splat and dilation, built by
``CoarseTracker.set_reference`` on the level-0 image pyramid), the same trial queue, abort rule,
level repeat and success test (``CoarseTracker.track`` runs unchanged), pose only (the affine
brightness of a try is returned as given). RMSEs are in feature units, so ``reference_rmse``
must be a feature-metric RMSE too.

Convention:
    ``T_target_host`` (4,4) float64, left increments ``T ← exp(δ)·T``, δ = (v, ω).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from flownorm_vo.features.pyramid import FeaturePyramid
from flownorm_vo.frontend.tracker import CoarseTracker, FlowPositions, TrackerConfig, TrackResult
from flownorm_vo.frontend.tracker import _Try as Try
from flownorm_vo.kernels import featuremetric as kfm
from flownorm_vo.kernels import featuremetric_reference as kfm_ref
from flownorm_vo.kernels import photometric as ph
from flownorm_vo.kernels import reference as kref


class FeatureTracker(CoarseTracker):
    """Frame-to-keyframe direct alignment on a :class:`FeaturePyramid` (pose only)."""

    def __init__(self, config: TrackerConfig | None = None, backend: str = "numba") -> None:
        """``backend="numpy"`` runs the reference twins (benchmarks/tests only)."""
        super().__init__(config, backend)
        self._fm_lm = kfm.lm_level if backend == "numba" else kfm_ref.lm_level
        self._ph_warp = ph.warp_residuals if backend == "numba" else kref.warp_residuals
        self.host_features: list[np.ndarray] = []

    def set_reference(  # type: ignore[override]
        self,
        host: FeaturePyramid,
        u: np.ndarray,
        v: np.ndarray,
        idepth: np.ndarray,
        weight: np.ndarray | None = None,
    ) -> None:
        """Per-level point sets from level-0 points (u, v, idepth, weight) (N,) each.

        The point sets are :meth:`CoarseTracker.set_reference`'s on ``host.image``; each point's
        host feature vector F_h(p) is read at its (integer) level pixel.
        """
        super().set_reference(host.image, u, v, idepth, weight)
        self.host_features = []
        for lvl, pts in enumerate(self.points):
            x = pts[:, 0].astype(np.int64)
            y = pts[:, 1].astype(np.int64)
            self.host_features.append(
                np.ascontiguousarray(host.features[lvl][y, x, :], dtype=np.float64))
        self.host = host  # type: ignore[assignment]

    def _params(self, level: int, sigma: float, flow_stats: bool) -> np.ndarray:
        c = self.config
        p = super()._params(level, sigma, flow_stats)
        p[0] = c.feature_cutoff_threshold
        p[1] = c.feature_huber_threshold
        return p

    def _track_one(  # type: ignore[override]
        self,
        target: FeaturePyramid,
        T0: np.ndarray,
        aff0: np.ndarray,
        flow_uv: list[np.ndarray | None],
        sigma: list[float],
        achieved: np.ndarray,
    ) -> Try:
        """One try, coarse to fine from T0 (CoarseTracker._track_one's rules, no affine)."""
        c = self.config
        n_levels = target.n_levels
        scales = np.array([c.scale_translation] * 3 + [c.scale_rotation] * 3)
        empty_flow = np.zeros((0, 2))
        T = np.ascontiguousarray(T0, dtype=np.float64)
        aff = np.ascontiguousarray(aff0, dtype=np.float64)
        rmse = np.full(n_levels, np.nan)
        iterations = [0] * n_levels
        repeats = [1.0] * n_levels
        stats0 = None
        have_repeated = False
        lvl = n_levels - 1
        while lvl >= 0:
            pts = self.points[lvl]
            fuv = flow_uv[lvl]
            mode = ph.FLOW_NONE if fuv is None else self._flow_mode
            T, stats, info = self._fm_lm(
                pts, self.host_features[lvl], target.fimg[lvl], target.cam(lvl), T,
                self._params(lvl, sigma[lvl], False), scales,
                empty_flow if fuv is None else fuv, mode,
            )
            iterations[lvl] += int(info[0])
            repeats[lvl] = float(info[2])
            n = stats[kfm.S_COUNT]
            rmse[lvl] = math.sqrt(stats[kfm.S_ENERGY] / n) if n > 0 else math.nan
            if lvl == 0:
                stats0 = stats.copy()
            if not math.isfinite(rmse[lvl]) or rmse[lvl] > c.abort_factor * achieved[lvl]:
                return Try(False, T, aff, rmse, iterations, repeats, None)
            if info[2] > 1.0 and not have_repeated:
                have_repeated = True  # DSO's "REPEAT LEVEL"
                continue
            lvl -= 1
        assert stats0 is not None
        # DSO's keyframe indicators are geometric: the photometric warp's flow statistics of
        # the level-0 points at the final pose (its residuals are not used).
        buf = np.empty((len(self.points[0]), ph.NBUF))
        geo = self._ph_warp(self.points[0], target.image.img3[0], target.cam(0), T,
                            np.zeros(2), 1e30, 1e30, True, buf)
        stats0[ph.S_FLOW_T] = geo[ph.S_FLOW_T]
        stats0[ph.S_FLOW_R] = geo[ph.S_FLOW_R]
        stats0[ph.S_FLOW_RT] = geo[ph.S_FLOW_RT]
        return Try(True, T, aff, rmse, iterations, repeats, stats0)

    def track(  # type: ignore[override]
        self,
        target: FeaturePyramid,
        initial_poses: Sequence[tuple[np.ndarray, Sequence[float] | np.ndarray]],
        flow: FlowPositions | None = None,
        reference_rmse: float | None = None,
    ) -> TrackResult:
        """Align ``target`` from each trial ``(T_target_host, (α, β))`` in turn.

        :meth:`CoarseTracker.track`'s queue semantics (best level-0 RMSE wins, per-level
        achieved minima, abort at ``abort_factor``, stop below ``reference_rmse ·
        retrack_threshold``; FlowNorm on the ``flownorm_levels`` coarsest levels); RMSEs in
        feature units; the affine of the result is the winning try's input.
        """
        if not isinstance(target, FeaturePyramid):
            raise TypeError("FeatureTracker.track needs a FeaturePyramid target")
        if self.host is not None and target.channels != self.host.channels:  # type: ignore
            raise ValueError(f"target has {target.channels} feature channels, the reference "
                             f"{self.host.channels}")  # type: ignore[union-attr]
        return super().track(target, initial_poses, flow, reference_rmse)  # type: ignore
