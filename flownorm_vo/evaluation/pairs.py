"""Pair-convergence benchmark: the paper's BA-Net experiment (flownorm.md §6).

Rendered image pairs with ground-truth depth and relative pose, from small to large view
changes; the start pose of the two-frame tracker is the ground truth perturbed by a rotation
and a translation of increasing size; every method aligns the same pairs from the same start
poses and a trial counts as a success when the result lies within the success threshold of
the ground truth. Methods are pluggable by name (:func:`register_method`,
:func:`register_flow_source`); ``flownorm_<source>`` and ``flowinit_<source>`` exist for every
registered flow source.

Convention:
    Poses are ``T_target_host`` (host = image A, target = image B; ``Pair.T_b_a``). A start
    pose is ``T_start = ΔT·T_gt`` with ``ΔT = [R(axis, rot_noise), t]``, ``|t| =
    trans_noise·depth_scale``: the perturbation acts in the target camera frame, so the
    reported errors of an estimate are those of ``ΔT_est = T_est·T_gt⁻¹`` (rotation angle,
    ``|t|/depth_scale``), the same quantities the noise sets. ``depth_scale`` is the median
    z-depth of the selected host points.
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
import re
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flownorm_vo.config import dump_config, from_dict, load_config, option
from flownorm_vo.errors import ConfigError
from flownorm_vo.features import FEATURE_EXTRACTORS, make_feature_extractor
from flownorm_vo.features.pyramid import FeaturePyramid
from flownorm_vo.flow.base import FlowField
from flownorm_vo.flow.dis import DisFlowSource
from flownorm_vo.flow.oracle import OracleFlowSource
from flownorm_vo.frontend.feature_tracker import FeatureTracker
from flownorm_vo.frontend.flowinit import flowinit_from_field
from flownorm_vo.frontend.pixel_selection import PixelSelector
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.frontend.tracker import CoarseTracker, TrackerConfig
from flownorm_vo.synth import Pair, PairOptions, make_pair

__all__ = [
    "PAPER_RESULT",
    "BenchmarkResult",
    "MethodOutcome",
    "NoiseLevel",
    "PairBenchmarkSpec",
    "PairContext",
    "available_methods",
    "feature_context",
    "get_method",
    "main",
    "perturb_pose",
    "pose_errors",
    "prepare_pair",
    "register_flow_source",
    "register_method",
    "run_benchmark",
    "run_pair_benchmark",
    "write_outputs",
]

log = logging.getLogger(__name__)

# The paper's BA-Net experiment (Sect. Experiments): successes / trials.
PAPER_RESULT = {"flownorm": (48261, 60126), "original": (37218, 60126)}

ZERO_AFFINE = (0.0, 0.0)


# --------------------------------------------------------------------------------------
# the spec
# --------------------------------------------------------------------------------------


@dataclass
class NoiseLevel:
    """One start-pose perturbation size."""

    rot_deg: float = option(0.0, "rotation noise: angle about a random axis (degrees)",
                            low=0.0, high=180.0)
    trans: float = option(0.0, "translation noise: length as a fraction of the scene depth "
                          "(median depth of the host points)", low=0.0)


def _default_levels() -> list[NoiseLevel]:
    rot = [(r, 0.0) for r in (0.0, 2.5, 5.0, 7.5, 10.0, 15.0, 20.0, 30.0)]
    trans = [(0.0, t) for t in (0.05, 0.1, 0.15, 0.2, 0.3)]
    both = [(2.5, 0.025), (5.0, 0.05), (10.0, 0.1), (15.0, 0.15), (20.0, 0.2), (30.0, 0.3)]
    return [NoiseLevel(r, t) for r, t in rot + trans + both]


@dataclass
class PairSetSpec:
    """Which pairs are rendered (``flownorm_vo.synth.make_pair``, random mode)."""

    count: int = option(200, "number of pairs (each in a fresh random room)", low=1)
    width: int = option(640, "image width (px)", low=32)
    height: int = option(480, "image height (px)", low=32)
    focal_ratio: float = option(0.75, "fx = fy = focal_ratio·width", low=0.1)
    rotation_deg: list[float] = option([0.0, 30.0], "range of the pair's relative rotation "
                                       "(degrees, uniform)", low=0.0, high=90.0)
    translation_m: list[float] = option([0.0, 0.5], "range of the pair's relative translation "
                                        "(metres, uniform)", low=0.0)
    min_overlap: float = option(0.3, "minimum share of host pixels visible in the target",
                                low=0.0, high=1.0)
    points: int = option(2000, "host points wanted from the DSO pixel selector", low=10)
    min_points_fraction: float = option(
        0.5, "redraw a pair whose host yields fewer than this share of `points` (textureless "
        "views)", low=0.0, high=1.0)
    max_redraws: int = option(10, "redraws allowed per pair before giving up", low=0)


@dataclass
class NoiseSpec:
    """Start-pose perturbations: every level with the same random directions per trial."""

    levels: list[NoiseLevel] = option(default_factory=_default_levels,
                                      help="perturbation sizes (rot_deg, trans)")
    perturbations: int = option(3, "random start poses per pair and level", low=1)


@dataclass
class SuccessSpec:
    """When an aligned pose counts as converged (errors of T_est·T_gt⁻¹)."""

    max_rotation_deg: float = option(0.5, "largest rotation error of a success (degrees)",
                                     low=0.0)
    max_translation: float = option(0.02, "largest translation error of a success, as a "
                                    "fraction of the scene depth", low=0.0)


@dataclass
class OracleSpec:
    """The ground-truth flow source (``OracleFlowSource``)."""

    sigma: float = option(0.5, "σ it reports (px, flow grid = image size)", low=1e-6)
    noise_px: float = option(0.0, "per-pixel noise N(0, noise_px²) per component", low=0.0)
    bias_px: float = option(0.0, "per-pair offset N(0, bias_px²) per component", low=0.0)


@dataclass
class DisSpec:
    """The OpenCV DIS flow source (``DisFlowSource``)."""

    preset: str = option("medium", "DIS preset", choices=("ultrafast", "fast", "medium"))
    working_width: int = option(320, "DIS working width (px)", low=8)
    working_height: int = option(240, "DIS working height (px)", low=8)
    sigma: float | None = option(None, "σ in working-grid px (None: the measured value)",
                                 low=1e-6)


@dataclass
class PairBenchmarkSpec:
    """The pair-convergence benchmark (``configs/experiments/pairs.yaml`` mirrors it)."""

    experiment: str = option("pairs", "experiment kind", choices=("pairs",))
    seed: int = option(0, "seed of pairs, point selection and perturbations", low=0)
    methods: list[str] = option(
        ["dso", "flownorm_oracle", "flownorm_dis", "flowinit_dis"],
        "methods to run, by registered name (dso, flownorm_<flow>, flowinit_<flow>)",
    )
    baseline: str = option("dso", "the plain method the targets compare against")
    compare: str = option("flownorm_oracle", "the method the targets are about")
    pairs: PairSetSpec = option(default_factory=PairSetSpec)
    noise: NoiseSpec = option(default_factory=NoiseSpec)
    success: SuccessSpec = option(default_factory=SuccessSpec)
    oracle: OracleSpec = option(default_factory=OracleSpec)
    dis: DisSpec = option(default_factory=DisSpec)
    tracker: dict = option(default_factory=dict,
                           help="TrackerConfig fields to override (e.g. flownorm_levels)")
    features: str = option("descriptor_fields", "feature extractor of the feature-metric "
                           "methods fm_* (make_feature_extractor)",
                           choices=FEATURE_EXTRACTORS)
    plot: bool = option(True, "write convergence.png (needs matplotlib)")


def validate_spec(spec: PairBenchmarkSpec, source: str = "") -> None:
    """Checks from_dict cannot make: ranges of two, method names, unmoved-start successes.

    Raises ConfigError naming the key and ``source``.
    """
    where = f" (from {source})" if source else ""
    for key in ("rotation_deg", "translation_m"):
        r = getattr(spec.pairs, key)
        if len(r) != 2 or r[0] > r[1]:
            raise ConfigError(f"'pairs.{key}'{where} must be [low, high] with low ≤ high, "
                              f"got {list(r)}")
    if not spec.noise.levels:
        raise ConfigError(f"'noise.levels'{where} must hold at least one level")
    if not spec.methods:
        raise ConfigError(f"'methods'{where} must name at least one method")
    known = available_methods()
    for i, name in enumerate(spec.methods):
        if _resolve(name) is None:
            raise ConfigError(f"'methods[{i}]'{where} is {name!r}; known methods: "
                              + ", ".join(known))
    if len(set(spec.methods)) != len(spec.methods):
        raise ConfigError(f"'methods'{where} lists a method twice: {spec.methods}")
    s = spec.success
    for i, lv in enumerate(spec.noise.levels):
        if (lv.rot_deg > 0 or lv.trans > 0) and lv.rot_deg <= s.max_rotation_deg \
                and lv.trans <= s.max_translation:
            raise ConfigError(
                f"'noise.levels[{i}]'{where} ({lv.rot_deg}°, {lv.trans}) lies inside the "
                f"success threshold ({s.max_rotation_deg}°, {s.max_translation}): an "
                "unmoved start would count as converged")
    try:
        TrackerConfig(**spec.tracker)
    except TypeError as exc:
        raise ConfigError(f"'tracker'{where}: {exc}") from exc


# --------------------------------------------------------------------------------------
# pairs, perturbations, errors
# --------------------------------------------------------------------------------------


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
            if name not in _FLOW_SOURCES:
                raise KeyError(f"unknown flow source {name!r}; known: {sorted(_FLOW_SOURCES)}")
            self._flows[name] = _FLOW_SOURCES[name](self)
        return self._flows[name]


def _sub_seed(*words: int) -> int:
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
        selector = PixelSelector(seed=_sub_seed(spec.seed, index, 1, attempt))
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


# --------------------------------------------------------------------------------------
# methods and flow sources (pluggable by name)
# --------------------------------------------------------------------------------------


@dataclass
class MethodOutcome:
    """What a method returns: the aligned T_target_host and whether the tracker succeeded."""

    T_target_host: np.ndarray
    tracker_success: bool
    trial_index: int = 0


MethodFn = Callable[[PairContext, np.ndarray], MethodOutcome]
FlowFn = Callable[[PairContext], FlowField]

_METHODS: dict[str, MethodFn] = {}
_FLOW_SOURCES: dict[str, FlowFn] = {}
_PATTERN = re.compile(r"^(flownorm|flowinit)_(\w+)$")
_FM_PATTERN = re.compile(r"^fm_(flownorm|flowinit)_(\w+)$")


def register_method(name: str, fn: MethodFn) -> None:
    """Make ``fn(context, T_start) -> MethodOutcome`` runnable as ``methods: [name]``."""
    _METHODS[name] = fn


def register_flow_source(name: str, fn: FlowFn) -> None:
    """Make ``fn(context) -> FlowField`` usable as ``flownorm_<name>`` / ``flowinit_<name>``."""
    _FLOW_SOURCES[name] = fn


def _resolve(name: str) -> MethodFn | None:
    if name in _METHODS:
        return _METHODS[name]
    fm = _FM_PATTERN.match(name)
    if fm and fm.group(2) in _FLOW_SOURCES:
        maker = fm_flownorm_method if fm.group(1) == "flownorm" else fm_flowinit_method
        return maker(fm.group(2))
    m = _PATTERN.match(name)
    if m and m.group(2) in _FLOW_SOURCES:
        maker = flownorm_method if m.group(1) == "flownorm" else flowinit_method
        return maker(m.group(2))
    return None


def get_method(name: str) -> MethodFn:
    """The method registered (or generated from a flow source) under ``name``."""
    fn = _resolve(name)
    if fn is None:
        raise KeyError(f"unknown method {name!r}; known: {', '.join(available_methods())}")
    return fn


def available_methods() -> list[str]:
    """Registered methods plus flownorm_/flowinit_ for every registered flow source."""
    names = set(_METHODS)
    for src in _FLOW_SOURCES:
        names.update({f"flownorm_{src}", f"flowinit_{src}"})
        names.update({f"fm_flownorm_{src}", f"fm_flowinit_{src}"})
    return sorted(names)


def _plain(ctx: PairContext, T_start: np.ndarray) -> MethodOutcome:
    """DSO's tracker with the Huber weights only (no flow)."""
    res = ctx.tracker.track(ctx.target, [(T_start, ZERO_AFFINE)])
    return MethodOutcome(res.T_target_host, res.success, res.trial_index)


def flownorm_method(source: str) -> MethodFn:
    """The tracker with FlowNorm on its coarsest levels, flow from ``source``."""

    def run(ctx: PairContext, T_start: np.ndarray) -> MethodOutcome:
        res = ctx.tracker.track(ctx.target, [(T_start, ZERO_AFFINE)], flow=ctx.flow(source))
        return MethodOutcome(res.T_target_host, res.success, res.trial_index)

    return run


def flowinit_method(source: str) -> MethodFn:
    """FlowInit (flownorm.md §4): the pose fitted to the flow joins the start in the queue.

    FlowInit starts its fit from T_start (the same information every method gets); the
    tracker then runs plain (no FlowNorm) from [T_start, T_flowinit] and keeps the try with
    the lowest level-0 RMSE, as DSO's trial ladder does.
    """

    def run(ctx: PairContext, T_start: np.ndarray) -> MethodOutcome:
        fi = flowinit_from_field(ctx.flow(source), ctx.points_host, ctx.idepth, ctx.K,
                                 ctx.image_size, T_init=T_start)
        queue = [(T_start, ZERO_AFFINE)]
        if fi.success:
            queue.append((fi.T_target_host, ZERO_AFFINE))
        res = ctx.tracker.track(ctx.target, queue)
        return MethodOutcome(res.T_target_host, res.success, res.trial_index)

    return run


def _oracle_flow(ctx: PairContext) -> FlowField:
    o = ctx.spec.oracle
    src = OracleFlowSource(sigma=o.sigma, noise_px=o.noise_px, bias_px=o.bias_px,
                           seed=_sub_seed(ctx.spec.seed, ctx.index, 2))
    p = ctx.pair
    src.set_from_depth(p.depth_a, p.K, p.T_b_a, p.depth_b)
    return src.predict(p.image_a, p.image_b)


def _dis_flow(ctx: PairContext) -> FlowField:
    d = ctx.spec.dis
    src = ctx.shared.get("dis")
    if src is None:
        src = DisFlowSource(preset=d.preset, working_size=(d.working_width, d.working_height),
                            sigma=d.sigma)
        ctx.shared["dis"] = src
    return src.predict(ctx.pair.image_a, ctx.pair.image_b)


def _network_flow(ctx: PairContext) -> FlowField:
    """The shipped flow network (flownorm_vo/flow/weights), loaded once per benchmark."""
    src = ctx.shared.get("network")
    if src is None:
        from flownorm_vo.flow.network_source import NetworkFlowSource

        src = NetworkFlowSource()
        ctx.shared["network"] = src
    return src.predict(ctx.pair.image_a, ctx.pair.image_b)


def feature_context(ctx: PairContext) -> tuple[FeatureTracker, FeaturePyramid]:
    """The pair's feature-metric tracker (reference set) and target feature pyramid.

    Built on first use and cached in the pair context, so every fm_* method of a pair shares one
    feature extraction; the extractor (``spec.features``) is made once per benchmark (in
    ``ctx.shared``). ``ctx._features["extract_s"]`` records the extraction time of both frames.
    """
    if "tracker" not in ctx._features:
        name = ctx.spec.features
        key = f"feature_extractor:{name}"
        if key not in ctx.shared:
            ctx.shared[key] = make_feature_extractor(name)
        extractor = ctx.shared[key]
        t0 = time.perf_counter()
        host = FeaturePyramid(ctx.host, extractor)
        target = FeaturePyramid(ctx.target, extractor)
        ctx._features["extract_s"] = time.perf_counter() - t0
        tracker = FeatureTracker(TrackerConfig(**ctx.spec.tracker))
        tracker.set_reference(host, ctx.u, ctx.v, ctx.idepth)
        ctx._features.update(tracker=tracker, target=target)
    return ctx._features["tracker"], ctx._features["target"]


def _fm_plain(ctx: PairContext, T_start: np.ndarray) -> MethodOutcome:
    """Feature-metric alignment (BA-Net-style), Huber weights only (no flow)."""
    tracker, target = feature_context(ctx)
    res = tracker.track(target, [(T_start, ZERO_AFFINE)])
    return MethodOutcome(res.T_target_host, res.success, res.trial_index)


def fm_flownorm_method(source: str) -> MethodFn:
    """Feature-metric alignment with FlowNorm on its coarsest levels, flow from ``source``."""

    def run(ctx: PairContext, T_start: np.ndarray) -> MethodOutcome:
        tracker, target = feature_context(ctx)
        res = tracker.track(target, [(T_start, ZERO_AFFINE)], flow=ctx.flow(source))
        return MethodOutcome(res.T_target_host, res.success, res.trial_index)

    return run


def fm_flowinit_method(source: str) -> MethodFn:
    """Feature-metric FlowInit: as :func:`flowinit_method`, the feature tracker aligning."""

    def run(ctx: PairContext, T_start: np.ndarray) -> MethodOutcome:
        tracker, target = feature_context(ctx)
        fi = flowinit_from_field(ctx.flow(source), ctx.points_host, ctx.idepth, ctx.K,
                                 ctx.image_size, T_init=T_start)
        queue = [(T_start, ZERO_AFFINE)]
        if fi.success:
            queue.append((fi.T_target_host, ZERO_AFFINE))
        res = tracker.track(target, queue)
        return MethodOutcome(res.T_target_host, res.success, res.trial_index)

    return run


def _dis_prior_flow(ctx: PairContext, T_start: np.ndarray) -> FlowField:
    """DIS seeded by the start pose (the VO's motion prior, flow/prior.py): the flow the
    start pose implies over the host points' inverse depths, then DIS on the residual and
    the phase-correlation shift search. Computed per trial: the start differs per trial."""
    from flownorm_vo.flow.prior import MotionPrior

    d = ctx.spec.dis
    src = ctx.shared.get("dis_prior")
    if src is None:
        src = DisFlowSource(preset=d.preset, working_size=(d.working_width, d.working_height),
                            sigma=d.sigma, shift_search=True)
        ctx.shared["dis_prior"] = src
    prior = MotionPrior(ctx.u, ctx.v, ctx.idepth, np.asarray(T_start, np.float64), ctx.K,
                        ctx.image_size)
    return src.predict(ctx.pair.image_a, ctx.pair.image_b, prior=prior)


def _flownorm_dis_prior(ctx: PairContext, T_start: np.ndarray) -> MethodOutcome:
    """FlowNorm with DIS seeded by the start pose, FlowInit's pose second (the VO's
    flownorm defaults: flow.motion_prior, flow.shift_search, tracking.flownorm_flowinit)."""
    flow = _dis_prior_flow(ctx, T_start)
    fi = flowinit_from_field(flow, ctx.points_host, ctx.idepth, ctx.K, ctx.image_size,
                             T_init=T_start)
    queue = [(T_start, ZERO_AFFINE)]
    if fi.success:
        queue.append((fi.T_target_host, ZERO_AFFINE))
    res = ctx.tracker.track(ctx.target, queue, flow=flow)
    return MethodOutcome(res.T_target_host, res.success, res.trial_index)


register_method("dso", _plain)
register_method("flownorm_disprior", _flownorm_dis_prior)
register_method("fm_dso", _fm_plain)
register_flow_source("oracle", _oracle_flow)
register_flow_source("dis", _dis_flow)
register_flow_source("network", _network_flow)


# --------------------------------------------------------------------------------------
# running and aggregation
# --------------------------------------------------------------------------------------


@dataclass
class BenchmarkResult:
    """Counts per (method, level) and per-trial records.

    trials / successes: (M, L) int64 over ``methods`` × ``spec.noise.levels``;
    seconds: (M,) total time spent in each method; records: one dict per trial
    (pair, level, k, method, rot_err_deg, trans_err, tracker_success, success);
    pair_stats: one dict per pair (rotation_deg, translation_m, overlap, points, depth_scale).
    """

    spec: PairBenchmarkSpec
    methods: list[str]
    trials: np.ndarray
    successes: np.ndarray
    seconds: np.ndarray
    records: list[dict[str, Any]]
    pair_stats: list[dict[str, Any]]
    wall_s: float = 0.0

    def rate(self, method: str, level: int | None = None) -> float:
        """Success rate of ``method`` at level index ``level`` (None: over all levels)."""
        m = self.methods.index(method)
        if level is None:
            n, s = self.trials[m].sum(), self.successes[m].sum()
        else:
            n, s = self.trials[m, level], self.successes[m, level]
        return float(s / n) if n > 0 else math.nan


def run_benchmark(spec: PairBenchmarkSpec, progress: Callable[[int, int], None] | None = None
                  ) -> BenchmarkResult:
    """Run every method of ``spec`` on the same pairs from the same start poses.

    Per pair, ``spec.noise.perturbations`` random (axis, direction) draws are scaled to every
    level, so the levels differ only in size (common random numbers).
    """
    validate_spec(spec)
    methods = list(spec.methods)
    fns = [get_method(m) for m in methods]
    levels = spec.noise.levels
    M, L, P = len(methods), len(levels), spec.noise.perturbations
    trials = np.zeros((M, L), np.int64)
    successes = np.zeros((M, L), np.int64)
    seconds = np.zeros(M)
    records: list[dict[str, Any]] = []
    pair_stats: list[dict[str, Any]] = []
    shared: dict[str, Any] = {}
    max_rot = spec.success.max_rotation_deg
    max_tr = spec.success.max_translation
    t_wall = time.perf_counter()
    for i in range(spec.pairs.count):
        ctx = prepare_pair(spec, i, shared)
        p = ctx.pair
        pair_stats.append({"pair": i, "rotation_deg": p.rotation_deg,
                           "translation_m": p.translation_m, "overlap": p.overlap,
                           "points": len(ctx.u), "depth_scale": ctx.depth_scale,
                           "redraws": ctx.redraws})
        drng = np.random.default_rng(np.random.SeedSequence([spec.seed, i, 3]))
        axes = drng.standard_normal((P, 3))
        dirs = drng.standard_normal((P, 3))
        for j, lv in enumerate(levels):
            for k in range(P):
                T_start = perturb_pose(p.T_b_a, axes[k], dirs[k], lv.rot_deg,
                                       lv.trans * ctx.depth_scale)
                for m, fn in enumerate(fns):
                    t0 = time.perf_counter()
                    out = fn(ctx, T_start)
                    seconds[m] += time.perf_counter() - t0
                    e_rot, e_tr = pose_errors(out.T_target_host, p.T_b_a)
                    e_tr /= ctx.depth_scale
                    ok = bool(out.tracker_success and e_rot <= max_rot and e_tr <= max_tr)
                    trials[m, j] += 1
                    successes[m, j] += ok
                    records.append({"pair": i, "level": j, "k": k, "method": methods[m],
                                    "rot_err_deg": e_rot, "trans_err": e_tr,
                                    "tracker_success": out.tracker_success, "success": ok})
        if progress is not None:
            progress(i + 1, spec.pairs.count)
    return BenchmarkResult(spec, methods, trials, successes, seconds, records, pair_stats,
                           time.perf_counter() - t_wall)


# --------------------------------------------------------------------------------------
# outputs
# --------------------------------------------------------------------------------------


def _level_extremes(levels: Sequence[NoiseLevel]) -> tuple[int, int]:
    """Indices of the lowest and highest level by rot/max_rot + trans/max_trans."""
    mr = max(max(lv.rot_deg for lv in levels), 1e-12)
    mt = max(max(lv.trans for lv in levels), 1e-12)
    size = [lv.rot_deg / mr + lv.trans / mt for lv in levels]
    return int(np.argmin(size)), int(np.argmax(size))


def targets(result: BenchmarkResult) -> dict[str, Any]:
    """The brief's targets for ``spec.compare`` against ``spec.baseline`` (None if absent).

    high: rate(compare) ≥ 1.3·rate(baseline) at the highest level; low: rate(compare) ≥
    rate(baseline) at the lowest level; overall: rates over all levels and their ratio.
    """
    spec = result.spec
    if spec.compare not in result.methods or spec.baseline not in result.methods:
        return {}
    lo, hi = _level_extremes(spec.noise.levels)
    c, b = spec.compare, spec.baseline

    def ratio(x: float, y: float) -> float:
        return x / y if y > 0 else (math.inf if x > 0 else math.nan)

    out: dict[str, Any] = {"compare": c, "baseline": b, "lowest_level": lo, "highest_level": hi}
    out["high"] = {"compare": result.rate(c, hi), "baseline": result.rate(b, hi)}
    out["high"]["ratio"] = ratio(out["high"]["compare"], out["high"]["baseline"])
    out["high"]["pass"] = bool(out["high"]["compare"] >= 1.3 * out["high"]["baseline"]
                               and out["high"]["compare"] > 0)
    out["low"] = {"compare": result.rate(c, lo), "baseline": result.rate(b, lo)}
    out["low"]["pass"] = bool(out["low"]["compare"] >= out["low"]["baseline"])
    out["overall"] = {"compare": result.rate(c), "baseline": result.rate(b)}
    out["overall"]["ratio"] = ratio(out["overall"]["compare"], out["overall"]["baseline"])
    return out


def _pct(s: int, n: int) -> str:
    return f"{100.0 * s / n:.1f} % ({s}/{n})" if n else "–"


def results_rows(result: BenchmarkResult) -> list[dict[str, Any]]:
    """Rows of results.csv: method, rot_noise_deg, trans_noise, trials, successes."""
    rows = []
    for m, name in enumerate(result.methods):
        for j, lv in enumerate(result.spec.noise.levels):
            rows.append({"method": name, "rot_noise_deg": lv.rot_deg, "trans_noise": lv.trans,
                         "trials": int(result.trials[m, j]),
                         "successes": int(result.successes[m, j])})
    return rows


def markdown_table(result: BenchmarkResult) -> str:
    """Success rates per noise level (rows) and method (columns), the paper beside ours."""
    spec = result.spec
    lines = [
        "# Pair-convergence benchmark",
        "",
        f"{spec.pairs.count} pairs ({spec.pairs.width}×{spec.pairs.height}, relative rotation "
        f"{spec.pairs.rotation_deg[0]:g}–{spec.pairs.rotation_deg[1]:g}°, translation "
        f"{spec.pairs.translation_m[0]:g}–{spec.pairs.translation_m[1]:g} m, overlap ≥ "
        f"{spec.pairs.min_overlap:g}), {spec.noise.perturbations} start poses per pair and "
        f"level, seed {spec.seed}. Success: rotation error ≤ {spec.success.max_rotation_deg:g}° "
        f"and translation error ≤ {spec.success.max_translation:g} × scene depth.",
        "",
        "| rot noise (°) | trans noise (× depth) | " + " | ".join(result.methods) + " |",
        "|---:|---:|" + "---:|" * len(result.methods),
    ]
    for j, lv in enumerate(spec.noise.levels):
        cells = [_pct(int(result.successes[m, j]), int(result.trials[m, j]))
                 for m in range(len(result.methods))]
        lines.append(f"| {lv.rot_deg:g} | {lv.trans:g} | " + " | ".join(cells) + " |")
    tot = [_pct(int(result.successes[m].sum()), int(result.trials[m].sum()))
           for m in range(len(result.methods))]
    lines.append("| **all levels** | | " + " | ".join(tot) + " |")
    ms = [f"{1e3 * result.seconds[m] / max(int(result.trials[m].sum()), 1):.1f}"
          for m in range(len(result.methods))]
    lines.append("| ms per trial | | " + " | ".join(ms) + " |")
    lines += ["", *view_change_table(result)]
    t = targets(result)
    if t:
        pf, pn = PAPER_RESULT["flownorm"]
        of, on = PAPER_RESULT["original"]
        lo, hi = spec.noise.levels[t["lowest_level"]], spec.noise.levels[t["highest_level"]]
        ov = t["overall"]
        lines += [
            "",
            "## The paper beside ours",
            "",
            f"| | paper (BA-Net experiment) | ours, all levels (`{t['compare']}` vs "
            f"`{t['baseline']}`) |",
            "|---|---:|---:|",
            f"| FlowNorm | {100 * pf / pn:.1f} % ({pf}/{pn}) | {100 * ov['compare']:.1f} % |",
            f"| original | {100 * of / on:.1f} % ({of}/{on}) | {100 * ov['baseline']:.1f} % |",
            f"| ratio | {pf / of:.2f} | {ov['ratio']:.2f} |",
            "",
            "## Targets",
            "",
            f"- highest level ({hi.rot_deg:g}°, {hi.trans:g}): `{t['compare']}` "
            f"{100 * t['high']['compare']:.1f} % vs `{t['baseline']}` "
            f"{100 * t['high']['baseline']:.1f} %, ratio {t['high']['ratio']:.2f} "
            f"(target ≥ 1.30): **{'met' if t['high']['pass'] else 'NOT met'}**",
            f"- lowest level ({lo.rot_deg:g}°, {lo.trans:g}): `{t['compare']}` "
            f"{100 * t['low']['compare']:.1f} % vs `{t['baseline']}` "
            f"{100 * t['low']['baseline']:.1f} % (target: no worse): "
            f"**{'met' if t['low']['pass'] else 'NOT met'}**",
        ]
    lines += ["", f"Wall time {result.wall_s:.0f} s."]
    return "\n".join(lines) + "\n"


def view_change_table(result: BenchmarkResult, edges: Sequence[float] = (0.0, 10.0, 20.0, 90.0)
                      ) -> list[str]:
    """Markdown lines: success over all levels per bucket of the pair's own rotation."""
    rot = np.array([ps["rotation_deg"] for ps in result.pair_stats])
    ov = np.array([ps["overlap"] for ps in result.pair_stats])
    bucket = np.digitize(rot, edges[1:-1])
    n_b = len(edges) - 1
    counts = np.zeros((len(result.methods), n_b, 2), np.int64)
    index = {m: i for i, m in enumerate(result.methods)}
    for r in result.records:
        c = counts[index[r["method"]], bucket[r["pair"]]]
        c[0] += 1
        c[1] += r["success"]
    lines = ["Success over all levels by the pair's own view change:", "",
             "| pair rotation | pairs | overlap (min–median) | " + " | ".join(result.methods)
             + " |", "|---|---:|---:|" + "---:|" * len(result.methods)]
    for b in range(n_b):
        sel = bucket == b
        if not sel.any():
            continue
        top = edges[b + 1] if b < n_b - 1 else max(result.spec.pairs.rotation_deg[1], edges[b])
        hi = f"{top:g}°"
        cells = [_pct(int(counts[m, b, 1]), int(counts[m, b, 0]))
                 for m in range(len(result.methods))]
        lines.append(f"| {edges[b]:g}°–{hi} | {int(sel.sum())} | {ov[sel].min():.2f}–"
                     f"{np.median(ov[sel]):.2f} | " + " | ".join(cells) + " |")
    return lines


def _sweeps(levels: Sequence[NoiseLevel]) -> dict[str, list[int]]:
    """Level indices per sweep: rotation only, translation only, both (the origin in each)."""
    zero = [j for j, lv in enumerate(levels) if lv.rot_deg == 0 and lv.trans == 0]
    out = {
        "rotation": [j for j, lv in enumerate(levels) if lv.rot_deg > 0 and lv.trans == 0],
        "translation": [j for j, lv in enumerate(levels) if lv.rot_deg == 0 and lv.trans > 0],
        "combined": [j for j, lv in enumerate(levels) if lv.rot_deg > 0 and lv.trans > 0],
    }
    return {k: zero + v for k, v in out.items() if v}


def write_plot(result: BenchmarkResult, path: Path) -> None:
    """Convergence rate versus noise, one panel per sweep (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = result.spec.noise.levels
    sweeps = _sweeps(levels) or {"all": list(range(len(levels)))}
    fig, axes = plt.subplots(1, len(sweeps), figsize=(4.6 * len(sweeps), 3.8), squeeze=False)
    for ax, (kind, idx) in zip(axes[0], sweeps.items()):
        idx = sorted(idx, key=lambda j: (levels[j].rot_deg, levels[j].trans))
        if kind == "translation":
            x = [100 * levels[j].trans for j in idx]
            ax.set_xlabel("translation noise (% of scene depth)")
        else:
            x = [levels[j].rot_deg for j in idx]
            ax.set_xlabel("rotation noise (°)" + (" + translation noise" if kind == "combined"
                                                  else ""))
        if kind == "combined":
            ax.set_xticks(x, [f"{levels[j].rot_deg:g}°\n{100 * levels[j].trans:g}%" for j in idx],
                          fontsize=7)
        for name in result.methods:
            y = [100 * result.rate(name, j) for j in idx]
            ax.plot(x, y, marker="o", ms=3, label=name)
        ax.set_ylim(-2, 102)
        ax.set_ylabel("success rate (%)")
        ax.set_title(f"{kind} noise")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8, loc="lower left")
    fig.suptitle(f"pair convergence ({result.spec.pairs.count} pairs × "
                 f"{result.spec.noise.perturbations} starts per level)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _write_csv(path: Path, rows: Iterable[dict[str, Any]], columns: Sequence[str]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def write_outputs(result: BenchmarkResult, out_dir: str | Path) -> dict[str, str]:
    """Write results.csv, results.md, trials.csv, pairs.csv, spec.yaml (+ convergence.png).

    Returns {name: path} of the files written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"results_csv": out / "results.csv", "table_md": out / "results.md",
             "trials_csv": out / "trials.csv", "pairs_csv": out / "pairs.csv",
             "spec": out / "spec.yaml"}
    _write_csv(paths["results_csv"], results_rows(result),
               ("method", "rot_noise_deg", "trans_noise", "trials", "successes"))
    paths["table_md"].write_text(markdown_table(result))
    _write_csv(paths["trials_csv"], result.records,
               ("pair", "level", "k", "method", "rot_err_deg", "trans_err", "tracker_success",
                "success"))
    _write_csv(paths["pairs_csv"], result.pair_stats,
               ("pair", "rotation_deg", "translation_m", "overlap", "points", "depth_scale",
                "redraws"))
    dump_config(result.spec, paths["spec"])
    if result.spec.plot:
        paths["plot"] = out / "convergence.png"
        write_plot(result, paths["plot"])
    return {k: str(v) for k, v in paths.items()}


def run_pair_benchmark(spec_path: str | Path, out_dir: str | Path,
                       overrides: Sequence[str] = ()) -> dict[str, Any]:
    """Load the spec (YAML ← ``--set`` overrides), run it, write the outputs to ``out_dir``.

    Returns {"paths": {...}, "targets": {...}, "rates": {method: overall rate},
    "wall_s": seconds}. Bad spec → ConfigError naming the key and the file.
    """
    overrides = list(overrides)
    spec = load_config(spec_path, overrides, cls=PairBenchmarkSpec)
    validate_spec(spec, "--set" if overrides else str(spec_path))

    def progress(done: int, total: int) -> None:
        if done % 10 == 0 or done == total:
            log.info("pair benchmark: %d/%d pairs", done, total)

    result = run_benchmark(spec, progress)
    paths = write_outputs(result, out_dir)
    return {"paths": paths, "targets": targets(result),
            "rates": {m: result.rate(m) for m in result.methods}, "wall_s": result.wall_s}


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m flownorm_vo.evaluation.pairs SPEC --out DIR [--set key=value ...]``."""
    ap = argparse.ArgumentParser(prog="python -m flownorm_vo.evaluation.pairs",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("spec", help="benchmark spec (YAML), e.g. configs/experiments/pairs.yaml")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="dotted override of the spec (repeatable)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        out = run_pair_benchmark(args.spec, args.out, args.overrides)
    except ConfigError as exc:
        print(f"pairs: error: {exc}", file=sys.stderr)
        return 2
    print(Path(out["paths"]["table_md"]).read_text(), end="")
    return 0


def spec_from_dict(data: dict[str, Any], source: str = "") -> PairBenchmarkSpec:
    """Validated spec from a plain mapping (tests, notebooks)."""
    spec = from_dict(PairBenchmarkSpec, data, source=source)
    validate_spec(spec, source)
    return spec


if __name__ == "__main__":
    sys.exit(main())
