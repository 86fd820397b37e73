"""The benchmark's methods and flow sources, pluggable by name.

A method is ``fn(context, T_start) -> MethodOutcome`` (:func:`register_method`); a flow
source ``fn(context) -> FlowField`` (:func:`register_flow_source`) makes
``flownorm_<source>``, ``flowinit_<source>`` and their feature-metric ``fm_`` twins.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from flownorm_vo.experiments.pairs.pair import FLOW_SOURCES, PairContext, sub_seed
from flownorm_vo.features import make_feature_extractor
from flownorm_vo.features.pyramid import FeaturePyramid
from flownorm_vo.flow.base import FlowField
from flownorm_vo.flow.dis import DisFlowSource
from flownorm_vo.flow.oracle import OracleFlowSource
from flownorm_vo.frontend.feature_tracker import FeatureTracker
from flownorm_vo.frontend.flowinit import flowinit_from_field
from flownorm_vo.frontend.tracker import TrackerConfig

ZERO_AFFINE = (0.0, 0.0)


@dataclass
class MethodOutcome:
    """What a method returns: the aligned T_target_host and whether the tracker succeeded."""

    T_target_host: np.ndarray
    tracker_success: bool
    trial_index: int = 0


MethodFn = Callable[[PairContext, np.ndarray], MethodOutcome]
FlowFn = Callable[[PairContext], FlowField]

_METHODS: dict[str, MethodFn] = {}
_PATTERN = re.compile(r"^(flownorm|flowinit)_(\w+)$")
_FM_PATTERN = re.compile(r"^fm_(flownorm|flowinit)_(\w+)$")


def register_method(name: str, fn: MethodFn) -> None:
    """Make ``fn(context, T_start) -> MethodOutcome`` runnable as ``methods: [name]``."""
    _METHODS[name] = fn


def register_flow_source(name: str, fn: FlowFn) -> None:
    """Make ``fn(context) -> FlowField`` usable as ``flownorm_<name>`` / ``flowinit_<name>``."""
    FLOW_SOURCES[name] = fn


def resolve(name: str) -> MethodFn | None:
    """The method called ``name``, or None when there is none."""
    if name in _METHODS:
        return _METHODS[name]
    fm = _FM_PATTERN.match(name)
    if fm and fm.group(2) in FLOW_SOURCES:
        maker = fm_flownorm_method if fm.group(1) == "flownorm" else fm_flowinit_method
        return maker(fm.group(2))
    m = _PATTERN.match(name)
    if m and m.group(2) in FLOW_SOURCES:
        maker = flownorm_method if m.group(1) == "flownorm" else flowinit_method
        return maker(m.group(2))
    return None


def get_method(name: str) -> MethodFn:
    """The method registered (or generated from a flow source) under ``name``."""
    fn = resolve(name)
    if fn is None:
        raise KeyError(f"unknown method {name!r}; known: {', '.join(available_methods())}")
    return fn


def available_methods() -> list[str]:
    """Registered methods plus flownorm_/flowinit_ for every registered flow source."""
    names = set(_METHODS)
    for src in FLOW_SOURCES:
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
    """FlowInit (docs/flow.md): the pose fitted to the flow joins the start in the queue.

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
                           seed=sub_seed(ctx.spec.seed, ctx.index, 2))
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
