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

from collections.abc import Sequence

import numpy as np

from flownorm_vo.features.pyramid import FeaturePyramid
from flownorm_vo.frontend.tracker import CoarseTracker, FlowPositions, TrackerConfig, TrackResult
from flownorm_vo.kernels import featuremetric as kfm
from flownorm_vo.kernels import featuremetric_reference as kfm_ref
from flownorm_vo.kernels import photometric as ph
from flownorm_vo.kernels import photometric_reference as ph_ref


class FeatureTracker(CoarseTracker):
    """Frame-to-keyframe direct alignment on a :class:`FeaturePyramid` (pose only)."""

    def __init__(self, config: TrackerConfig | None = None, impl: str = "numba") -> None:
        """``impl="numpy"`` runs the reference twins (benchmarks/tests only)."""
        super().__init__(config, impl)
        self._fm_lm = kfm.lm_level if impl == "numba" else kfm_ref.lm_level
        self._ph_warp = ph.warp_residuals if impl == "numba" else ph_ref.warp_residuals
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

    def _align_level(  # type: ignore[override]
        self, target: FeaturePyramid, lvl: int, T: np.ndarray, aff: np.ndarray,
        fuv: np.ndarray | None, sigma: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Feature-metric LM on one level (pose only: the affine is returned as given)."""
        c = self.config
        scales = np.array([c.scale_translation] * 3 + [c.scale_rotation] * 3)
        mode = ph.FLOW_NONE if fuv is None else self.flow_mode
        T, stats, info = self._fm_lm(
            self.points[lvl], self.host_features[lvl], target.fimg[lvl], target.cam(lvl), T,
            self._params(lvl, sigma, False), scales,
            np.zeros((0, 2)) if fuv is None else fuv, mode,
        )
        return T, aff, stats, info

    def _affine_ok(self, aff: np.ndarray) -> bool:
        return True  # the affine is not optimised

    def _final_stats(self, target: FeaturePyramid, T: np.ndarray,  # type: ignore[override]
                     stats0: np.ndarray) -> np.ndarray:
        """DSO's keyframe indicators are geometric: the photometric warp's flow statistics
        of the level-0 points at the final pose (its residuals are not used)."""
        out = stats0.copy()
        buf = np.empty((len(self.points[0]), ph.NBUF))
        geo = self._ph_warp(self.points[0], target.image.img3[0], target.cam(0), T,
                            np.zeros(2), 1e30, 1e30, True, buf)
        out[ph.S_FLOW_T] = geo[ph.S_FLOW_T]
        out[ph.S_FLOW_R] = geo[ph.S_FLOW_R]
        out[ph.S_FLOW_RT] = geo[ph.S_FLOW_RT]
        return out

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
