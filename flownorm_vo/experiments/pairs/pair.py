"""One pair of the benchmark, prepared for the trackers: the rendered images, the host
points with their ground-truth inverse depth, the reference set once for every method;
and the start-pose perturbation and the pose errors it is judged by.

Convention:
    Poses are ``T_target_host`` (host = image A, target = image B; ``Pair.T_b_a``). A start
    pose is ``T_start = ΔT·T_gt`` with ``ΔT = [R(axis, rot_noise), t]``, ``|t| =
    trans_noise·depth_scale``: the perturbation acts in the target camera frame, so the
    reported errors of an estimate are those of ``ΔT_est = T_est·T_gt⁻¹`` (rotation angle,
    ``|t|/depth_scale``), the same quantities the noise sets. ``depth_scale`` is the median
    z-depth of the selected host points.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flownorm_vo.experiments.pairs.spec import PairBenchmarkSpec
from flownorm_vo.flow.base import FlowField
from flownorm_vo.frontend.pixel_selection import PixelSelector
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.frontend.tracker import CoarseTracker, TrackerConfig
from flownorm_vo.synth import Pair, PairOptions, make_pair

#: flow sources by name, ``fn(context) -> FlowField`` (filled by :mod:`.methods`)
FLOW_SOURCES: dict[str, Callable[[PairContext], FlowField]] = {}


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    Kx = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * Kx + (1.0 - math.cos(angle)) * (Kx @ Kx)


def perturb_pose(T_target_host: np.ndarray, axis: np.ndarray, direction: np.ndarray,
                 rot_deg: float, trans_m: float) -> np.ndarray:
    """Start pose ``ΔT·T`` with ``ΔT = [R(axis, rot_deg), trans_m·direction/|direction|]``.

    T_target_host (4,4) float64; axis, direction (3,) any non-zero length.
    Convention: ΔT acts in the target camera frame (left perturbation).
    """
    D = np.eye(4)
    D[:3, :3] = _rotation(axis, math.radians(rot_deg))
    d = np.asarray(direction, dtype=np.float64)
    D[:3, 3] = trans_m * d / np.linalg.norm(d)
    return D @ np.asarray(T_target_host, dtype=np.float64)


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres) of ``T_est·T_gt⁻¹``.

    The inverse of :func:`perturb_pose`: a start pose made with (rot_deg, trans_m) has
    exactly these errors. Non-finite poses give (inf, inf).
    """
    T_est = np.asarray(T_est, dtype=np.float64)
    if not np.all(np.isfinite(T_est)):
        return math.inf, math.inf
    D = T_est @ np.linalg.inv(np.asarray(T_gt, dtype=np.float64))
    c = float(np.clip((np.trace(D[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
    return math.degrees(math.acos(c)), float(np.linalg.norm(D[:3, 3]))


@dataclass
class PairContext:
    """One rendered pair, prepared for the tracker; shared by every method on that pair.

    u, v, idepth: (N,) float64 host points (level-0 pixels, DSO convention) with their
    ground-truth inverse depths; depth_scale: median z-depth of those points (m).
    ``tracker`` has its reference set; ``flow(name)`` computes a flow field once per pair.
    """

    index: int
    pair: Pair
    host: Pyramid
    target: Pyramid
    tracker: CoarseTracker
    u: np.ndarray
    v: np.ndarray
    idepth: np.ndarray
    depth_scale: float
    spec: PairBenchmarkSpec
    shared: dict[str, Any] = field(default_factory=dict)
    redraws: int = 0
    _flows: dict[str, FlowField] = field(default_factory=dict)
    _features: dict[str, Any] = field(default_factory=dict)

    @property
    def K(self) -> np.ndarray:
        """(3,3) level-0 intrinsics."""
        return self.pair.K

    @property
    def image_size(self) -> tuple[int, int]:
        """(W0, H0)."""
        return self.host.width, self.host.height

    @property
    def points_host(self) -> np.ndarray:
        """(N, 2) float64 host points (u, v), level 0."""
        return np.stack([self.u, self.v], axis=1)

    def flow(self, name: str) -> FlowField:
        """Host → target flow field of the registered flow source ``name`` (cached)."""
        if name not in self._flows:
            if name not in FLOW_SOURCES:
                raise KeyError(f"unknown flow source {name!r}; known: {sorted(FLOW_SOURCES)}")
            self._flows[name] = FLOW_SOURCES[name](self)
        return self._flows[name]


def sub_seed(*words: int) -> int:
    """A seed derived from ``words`` (independent streams per pair and purpose)."""
    return int(np.random.SeedSequence([int(w) for w in words]).generate_state(1)[0])


def prepare_pair(spec: PairBenchmarkSpec, index: int, shared: dict[str, Any] | None = None
                 ) -> PairContext:
    """Render pair ``index`` (seeded by (spec.seed, index)), select host points, set the tracker.

    Points: DSO's pixel selector (``spec.pairs.points`` wanted) on the host pyramid, with the
    ground-truth inverse depth 1/z of the rendered depth at each selected pixel. A pair whose
    host yields fewer than ``min_points_fraction·points`` (a textureless view) is redrawn.
    """
    ps = spec.pairs
    opt = PairOptions(width=ps.width, height=ps.height, focal_ratio=ps.focal_ratio,
                      mode="random", rotation_deg=(ps.rotation_deg[0], ps.rotation_deg[1]),
                      translation_m=(ps.translation_m[0], ps.translation_m[1]),
                      min_overlap=ps.min_overlap)
    need = max(10, math.ceil(ps.min_points_fraction * ps.points))
    for attempt in range(ps.max_redraws + 1):
        words = [spec.seed, index, 0] + ([attempt] if attempt else [])
        pair = make_pair(np.random.default_rng(np.random.SeedSequence(words)), opt)
        host = Pyramid(pair.image_a, pair.K)
        selector = PixelSelector(seed=sub_seed(spec.seed, index, 1, attempt))
        n_sel = min(3, host.n_levels)
        dx = [host.img3[lvl][..., 1] for lvl in range(n_sel)]
        dy = [host.img3[lvl][..., 2] for lvl in range(n_sel)]
        ys, xs = np.nonzero(selector.select(dx, dy, ps.points))
        z = pair.depth_a[ys, xs].astype(np.float64)
        keep = np.isfinite(z) & (z > 0)
        if np.count_nonzero(keep) >= need:
            break
    else:
        raise RuntimeError(f"pair {index}: fewer than {need} host points in "
                           f"{ps.max_redraws + 1} draws")
    u, v, z = xs[keep].astype(np.float64), ys[keep].astype(np.float64), z[keep]
    target = Pyramid(pair.image_b, pair.K)
    tracker = CoarseTracker(TrackerConfig(**spec.tracker))
    tracker.set_reference(host, u, v, 1.0 / z)
    return PairContext(index, pair, host, target, tracker, u, v, 1.0 / z,
                       float(np.median(z)), spec, shared if shared is not None else {},
                       redraws=attempt)
