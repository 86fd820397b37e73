"""Typed configuration: dataclass trees loaded from YAML with dotted CLI overrides.

Defaults live in the dataclasses, a YAML file overrides them, ``--set key=value``
overrides last (the DPVO/nerfstudio habit). Every value is validated against its
declared type, range and choices; an error names the key, the file it came from and
what is allowed. ``to_dict`` / ``dump_config`` write the resolved tree with
``yaml.safe_dump`` so every run can store the exact configuration it used.

A field declares its constraints with :func:`option`::

    max_iterations: int = option(8, "LM iterations per level", low=1)
    method: str = option("flownorm", "tracking method", choices=("dso", "flowinit", "flownorm"))
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import yaml

from flownorm_vo.degrade import SHED_STEPS
from flownorm_vo.errors import ConfigError
from flownorm_vo.frontend.initializer import InitializerConfig
from flownorm_vo.frontend.keyframes import KeyframePolicyConfig
from flownorm_vo.frontend.tracker import TrackerConfig
from flownorm_vo.yaml_io import YamlLoader, yaml_load

T = TypeVar("T")

_MISSING = dataclasses.MISSING


def option(
    default: Any = _MISSING,
    help: str = "",
    *,
    low: float | None = None,
    high: float | None = None,
    choices: Sequence[Any] | None = None,
    default_factory: Any = _MISSING,
) -> Any:
    """A dataclass field with help text and validation metadata.

    ``low``/``high`` are inclusive bounds (applied to every element of a tuple or list);
    ``choices`` lists the allowed values.
    """
    meta = {"help": help, "low": low, "high": high, "choices": tuple(choices) if choices else None}
    if default_factory is not _MISSING:
        return field(default_factory=default_factory, metadata=meta)
    if isinstance(default, (list, dict, set)):
        value = default
        return field(default_factory=lambda: type(value)(value), metadata=meta)
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------------------
# the project's configuration tree
# --------------------------------------------------------------------------------------


@dataclass
class DatasetConfig:
    """Which frames of a sequence are read, and how images are corrected."""

    start: int = option(0, "first frame index to use", low=0)
    end: int | None = option(None, "stop before this frame index (None: to the end)", low=1)
    skip: int = option(1, "keep every k-th frame (the paper's frame-skip protocol)", low=1)
    max_frames: int | None = option(None, "stop after this many frames", low=1)
    photometric: str = option(
        "auto",
        "photometric correction: auto (use what the dataset has), full (G⁻¹ and vignette), "
        "response (G⁻¹ only), none",
        choices=("auto", "full", "response", "none"),
    )
    prefetch: int = option(4, "frames read and corrected ahead in a background thread", low=0)


@dataclass
class EvaluationConfig:
    """How trajectories are scored against ground truth."""

    align: str = option("sim3", "alignment before ATE", choices=("sim3", "se3", "none"))
    max_time_diff: float = option(0.01, "timestamp association tolerance in seconds", low=0.0)
    segment_fraction: float = option(
        0.15,
        "for full-GT datasets: share of frames at the start and the end used as the "
        "TUM-MonoVO alignment segments",
        low=0.01,
        high=0.5,
    )


@dataclass
class OutputConfig:
    """What a run writes beside its trajectory."""

    out_dir: str = option("runs/latest", "folder the run writes into")
    save_points: bool = option(True, "write the final point cloud as points.ply")
    rmse_warn_ratio: float = option(
        2.5, "warn (summary.json warnings, printed) when a tracked frame's RMSE exceeds "
        "this many times the median of its map's first 20 frames: a map that thins out "
        "drifts without a loss (docs/usage.md)", low=1.0)
    scale_warn_ratio: float = option(
        1.1, "warn (summary.json warnings, printed) when the window BAs' running product of "
        "depth ratios (scale_drift) leaves [1/this, this]: the map's scale moved without a "
        "loss (docs/usage.md)", low=1.0)


@dataclass
class TrackingConfig:
    """Frame tracking around the tracker itself: the trial ladder."""

    rotation_tries: int = option(
        26, "DSO's small rotation perturbations added to the trial ladder", low=0, high=26
    )
    lost_rmse: float = option(
        15.0, "a track whose level-0 RMSE exceeds this and lost_rmse_factor × the last "
        "frame's RMSE is a loss (DSO only checks finiteness)", low=0.0,
    )
    lost_rmse_factor: float = option(3.0, "see lost_rmse", low=1.0)
    lost_rmse_features: float = option(
        0.5, "lost_rmse of feature-metric tracking (tracker.alignment: featuremetric), in "
        "feature units (measured: 0.1 / 0.2 on tracked frames, 0.85 / 1.2 on a black frame "
        "with descriptor fields / learned features)", low=0.0)
    flownorm_flowinit: bool = option(
        True, "method flownorm also puts FlowInit's pose second in the trial ladder (the "
        "two strategies combined: FlowNorm widens the basin, the flow's pose starts inside "
        "it when the prediction is far off); false is the paper's FlowNorm alone")


@dataclass
class MappingConfig:
    """Keyframe window and point management."""

    max_keyframes: int = option(7, "keyframes in the window (DSO maxFrames)", low=2)
    min_keyframes: int = option(
        5, "keyframes the points-remaining / brightness rules leave at least (DSO minFrames)",
        low=2
    )
    min_points_remaining: float = option(
        0.05, "a keyframe with fewer of its points still live (active + immature) than this "
        "fraction leaves the window (DSO minPointsRemaining)", low=0.0, high=1.0
    )
    max_log_affine_in_window: float = option(
        0.7, "a keyframe whose brightness |log exposure ratio| to the newest exceeds this "
        "leaves the window (DSO maxLogAffFacInWindow)", low=0.0
    )
    marginalize_after_ba: bool = option(
        False, "DSO's order: keyframes flagged to leave stay through the new keyframe's BA "
        "(max_keyframes + 1 in it) and are marginalised after it; false: before it"
    )
    immature_density: int = option(1500, "immature points selected per new keyframe", low=10)
    trace_max_pix_search: float = option(
        0.027, "longest epipolar search of an immature point's trace, as a fraction of "
        "width + height (DSO setting_maxPixSearch 0.027: 30 px at 640x480); the first "
        "trace searches this far from the point at infinity unless "
        "trace_first_max_pix_search is set", low=0.001, high=0.2)
    trace_first_max_pix_search: float = option(
        0.0, "longest search of a first trace (unbounded interval: from the point at "
        "infinity), same fraction; 0: trace_max_pix_search, as in DSO (docs/precision.md, "
        "probe 11)", low=0.0, high=0.2)
    point_density: int = option(2000, "active points wanted in the window", low=10)
    activation_gn_iterations: int = option(
        0, "Gauss-Newton steps on a candidate's inverse depth over the window before it is "
        "activated (DSO GNItsOnPointActivation: 3); 0: activate at the immature estimate "
        "(docs/precision.md, finding 3)", low=0
    )
    activation_min_idepth_h: float = option(
        0.0, "with activation_gn_iterations: inverse-depth Hessian a candidate needs to be "
        "activated, weaker ones stay immature (DSO minIdepthH_act: 100)", low=0.0
    )
    bundle_adjustment: bool = option(
        True, "windowed photometric bundle adjustment on every new keyframe"
    )
    ba_iterations: int = option(6, "LM iterations of the window BA per keyframe", low=1)
    ba_init_iterations: int = option(
        20, "LM iterations of the window BA over the initialiser's two keyframes, run "
        "before the first frame is tracked against them (DSO's makeKeyFrame optimises "
        "them too, 15 iterations below 4 keyframes; docs/precision.md, finding 5); 0: none",
        low=0)
    ba_huber: float = option(9.0, "Huber threshold of the BA residuals (intensity)", low=0.0)
    ba_affine_prior_a: float = option(1e8, "prior weight pulling each keyframe's A", low=0.0)
    ba_affine_prior_b: float = option(1e5, "prior weight pulling each keyframe's B", low=0.0)
    ba_exposure_prior_a: float = option(
        1e12, "with known exposures: prior weight pulling each keyframe's A to log(t/t0) "
        "(DSO affineOptModeA)", low=0.0
    )
    ba_exposure_prior_b: float = option(
        1e8, "with known exposures: prior weight pulling each keyframe's B to 0 (DSO "
        "affineOptModeB)", low=0.0
    )
    ba_min_good: int = option(1, "fewest good residuals a point needs to stay", low=0)
    ba_drop_stale: bool = option(
        True, "a point whose residuals into the two newest keyframes are both outliers at the "
        "end of a BA leaves the window (marginalised if an inlier elsewhere, else dropped; "
        "DSO PointHessian::isOOB)")
    reference_inliers: bool = option(
        True, "the tracking reference of a new keyframe holds only the points whose residual "
        "into it was an inlier at the end of its BA (DSO makeCoarseDepthL0); false: every "
        "active point")
    ba_max_idepth_ratio: float = option(
        100.0, "a point whose inverse depth ends a BA above this multiple of the window's "
        "median is dropped (one driven towards the epipole grows without bound until the "
        "normal equations overflow); 0: no bound", low=0.0)
    ba_lambda: float = option(1e-2, "starting LM damping of the BA", low=0.0)
    ba_parallel: bool = option(
        True, "deterministic mode: linearise the window BA in numba's threads while a core "
        "is idle (runnable threads now; DSO multi-threads it too); the same bits either way; "
        "real-time mode keeps it on one core")
    ba_step_stop: float = option(
        0.5, "the BA stops once an accepted step is below DSO's step thresholds times this "
        "factor (DSO setting_thOptIterations is 1.2: faster, ATE ~5-10 % higher over the "
        "precision sweep; docs/backend.md); 0: only the relative energy decrease stops it",
        low=0.0)
    ba_marginalize: bool = option(
        True, "fold keyframes leaving the window into a prior (first-estimate Jacobians)"
    )
    ba_marg_weight: float = option(
        0.5, "weight of marginalised residuals (DSO margWeightFac 0.5² = 0.25: p1-slowturn's "
        "scale stepped by 0.3 % on its slow-down with it; docs/precision.md, finding 7)",
        low=0.0)
    ba_marginalize_points: bool = option(
        True, "fold inlier points leaving the newest keyframe's view into the prior (DSO "
        "flagPointsForRemoval); others are dropped. Needs ba_marginalize"
    )
    ba_marg_min_res: int = option(
        3, "good residuals a leaving point needs to be marginalised (DSO "
        "minGoodActiveResForMarg)", low=1
    )
    ba_marg_min_idepth_h: float = option(
        50.0, "inverse-depth Hessian a leaving point needs to be marginalised (DSO "
        "minIdepthH_marg)", low=0.0
    )
    ba_fej: bool = option(
        True, "first-estimate Jacobians: live residuals of frames in the prior are "
        "linearised at the prior's linearisation point (keeps the gauge null space)"
    )
    ba_marg_at_state: bool = option(
        False, "a leaving keyframe's residuals are evaluated at the current state, their "
        "Jacobians at the prior's x0 and the gradient moved to x0 (DSO, and the points' "
        "path); false: evaluated at x0 outright (poses and affine of the prior frames at "
        "x0, inverse depths current)"
    )

    def on_one_core(self) -> MappingConfig:
        """This config with the BA kept on one core (real-time mode: the mapping thread
        shares the machine with tracking)."""
        return dataclasses.replace(self, ba_parallel=False)


@dataclass
class FlowConfig:
    """Where keyframe→frame flow comes from (FlowNorm, FlowInit, flow initializer)."""

    source: str = option(
        "dis", "flow source", choices=("network", "dis", "oracle", "none")
    )
    dis_preset: str = option("medium", "OpenCV DIS preset", choices=("ultrafast", "fast", "medium"))
    dis_width: int = option(320, "DIS working width (pixels)", low=16)
    dis_height: int = option(240, "DIS working height (pixels)", low=16)
    sigma: float | None = option(None, "override the source's σ (pixels of its grid)", low=0.0)
    weights: str | None = option(
        None, "flow-network weights file (default: the shipped flownorm_vo/flow/weights)"
    )
    oracle_sigma: float = option(0.5, "σ of the ground-truth oracle flow", low=0.0)
    motion_prior: bool = option(
        True, "the flow source (DIS or the network) searches only the error of the "
        "constant-motion prediction: the target (the network: its features) is warped back "
        "by the flow the predicted pose and the keyframe's depths imply (docs/flow.md)")
    shift_search: bool = option(
        True, "the flow source also starts from the global image shift (phase correlation) "
        "and from zero when its first flow's warp error is high, and keeps the flow with the "
        "lowest warp error: large rotations, first frames after an "
        "initialisation (docs/flow.md)")
    prior_cell_px: int = option(16, "cell size of the prior's inverse-depth grid (level-0 px)",
                                low=2)
    budget_ms: float = option(30.0, "longest wait for flow in real-time mode", low=0.0)


@dataclass
class SystemConfig:
    """How the frame loop runs."""

    mode: str = option(
        "deterministic",
        "deterministic: track and map every frame in order (reproducible); realtime: "
        "mapping in its own thread, tracking never waits on it or on late flow",
        choices=("deterministic", "realtime"),
    )
    playback_speed: float = option(
        0.0, "0: frames as fast as the loop takes them (nothing dropped); s > 0: frame k is "
        "released at t_k / s (1: camera rate), and the loop takes the newest released frame "
        "(older waiting ones are dropped, as a camera driver does; docs/realtime.md). A live "
        "camera is always played at its own rate", low=0.0)
    warm_up_frames: int = option(
        12, "at camera rate, frames a throw-away system runs first so the compiled kernels "
        "are loaded before the clock starts (0: none)", low=0)
    degrade_order: list[str] = option(
        list(SHED_STEPS), "when a frame's tracking latency exceeds the budget, the next of "
        f"these is given up (empty: never); steps: {', '.join(SHED_STEPS)} (docs/realtime.md)")
    degrade_budget_ms: float = option(
        0.0, "tracking latency budget of the degradation (0: one frame period of the "
        "playback)", low=0.0)
    degrade_recover: int = option(
        15, "frames in a row within the budget before the last step given up is restored",
        low=1)
    degrade_backoff: int = option(
        8, "a step shed again before it held for degrade_recover frames waits twice as "
        "long for its next try, up to this factor (1: always degrade_recover)", low=1)
    degrade_ba_iterations: int = option(
        2, "window BA iterations per keyframe while ba_iterations is given up", low=1)
    mapping_nice: int = option(
        10, "realtime mode on Linux: the mapping thread's scheduling priority is lowered by "
        "this many nice steps, so a frame that arrives while the BA runs is tracked first "
        "(lower latency, fewer keyframes; 0: same priority as tracking; docs/realtime.md)",
        low=0, high=19)

    def validate(self) -> None:
        """Raise ConfigError for an unknown or repeated degradation step."""
        for step in self.degrade_order:
            if step not in SHED_STEPS:
                raise ConfigError(f"'system.degrade_order' names {step!r}; allowed steps: "
                                  f"{', '.join(SHED_STEPS)}")
        if len(set(self.degrade_order)) != len(self.degrade_order):
            raise ConfigError(f"'system.degrade_order' repeats a step: {self.degrade_order}")


@dataclass
class Config:
    """Root of the configuration tree (``configs/default.yaml`` mirrors it)."""

    method: str = option(
        "flownorm",
        "tracking method: dso (no flow), flowinit (flow pose added to the trial ladder), "
        "flownorm (flow-weighted coarse levels)",
        choices=("dso", "flowinit", "flownorm"),
    )
    system: SystemConfig = option(default_factory=SystemConfig)
    dataset: DatasetConfig = option(default_factory=DatasetConfig)
    flow: FlowConfig = option(default_factory=FlowConfig)
    tracker: TrackerConfig = option(default_factory=TrackerConfig)
    tracking: TrackingConfig = option(default_factory=TrackingConfig)
    initializer: InitializerConfig = option(default_factory=InitializerConfig)
    keyframes: KeyframePolicyConfig = option(default_factory=KeyframePolicyConfig)
    mapping: MappingConfig = option(default_factory=MappingConfig)
    evaluation: EvaluationConfig = option(default_factory=EvaluationConfig)
    output: OutputConfig = option(default_factory=OutputConfig)
    seed: int = option(0, "seed of every random choice of a run", low=0)


# Meaning of the keys whose dataclasses live beside their algorithm (frontend/) and carry
# no ``option`` metadata; ``config_reference`` falls back to this table, and a test checks
# that every key of the tree has a meaning.
FIELD_HELP: dict[str, str] = {
    "tracker.huber_threshold": "Huber threshold of the photometric residuals, intensity units "
    "(DSO setting_huberTH)",
    "tracker.cutoff_threshold": "residuals above this saturate to it (DSO setting_coarseCutoffTH)",
    "tracker.cutoff_saturation_fraction": "while more than this share of residuals saturates, "
    "the cutoff is doubled and the level re-evaluated (DSO 0.6)",
    "tracker.max_cutoff_repeat": "most doublings of the cutoff per evaluation",
    "tracker.max_iterations": "LM iterations per pyramid level, level 0 (finest) first; a YAML "
    "list, e.g. [10, 20, 50, 50, 50]",
    "tracker.lambda_init": "starting LM damping of each level",
    "tracker.lambda_accept": "LM damping factor after an accepted step (DSO 0.5)",
    "tracker.lambda_reject": "LM damping factor after a rejected step (DSO 4)",
    "tracker.lambda_extrapolation_limit": "floor of the LM damping (DSO "
    "lambdaExtrapolationLimit)",
    "tracker.increment_break": "a level stops once the step norm is at most this",
    "tracker.abort_factor": "a trial pose is abandoned when a level's RMSE exceeds this times "
    "the best trial's RMSE on that level",
    "tracker.retrack_threshold": "stop trying further poses once the level-0 RMSE is below this "
    "times the last frame's RMSE (DSO setting_reTrackThreshold)",
    "tracker.scale_translation": "parameter scaling of the translation (DSO SCALE_XI_ROT acts on "
    "it)",
    "tracker.scale_rotation": "parameter scaling of the rotation (DSO SCALE_XI_TRANS)",
    "tracker.scale_affine_a": "parameter scaling of the affine brightness a (DSO SCALE_A)",
    "tracker.scale_affine_b": "parameter scaling of the affine brightness b (DSO SCALE_B)",
    "tracker.optimize_affine_a": "estimate the affine brightness factor a per frame",
    "tracker.optimize_affine_b": "estimate the affine brightness offset b per frame",
    "tracker.max_affine_a": "a trial fails when |a| exceeds this",
    "tracker.max_affine_b": "a trial fails when |b| exceeds this (intensity units)",
    "tracker.flownorm_levels": "FlowNorm weights this many coarsest levels when a flow is given",
    "tracker.flownorm_fallback": "when FlowNorm's trial ladder ends above retrack_threshold, "
    "run it again without the flow and keep the lower level-0 RMSE",
    "tracker.point_margin": "reference points keep at least this distance (px) from the level "
    "border",
    "initializer.method": "flow (two-view geometry from optical flow, then photometric "
    "refinement) or coarse (DSO's coarse initializer)",
    "initializer.n_levels": "pyramid levels of the initializer (null: DSO's level count)",
    "initializer.huber": "Huber threshold of the initializer's residuals (intensity units)",
    "initializer.max_frames": "frames after the first before the initializer gives up and "
    "re-seeds",
    "initializer.max_wait_frames": "flow initializer: frames it keeps waiting for enough RANSAC "
    "inliers before it reports a failure",
    "initializer.max_rmse": "level-0 pattern RMSE above which an initialisation is a failure",
    "initializer.optimize_affine": "estimate the affine brightness between the two frames "
    "(false: calibrated irradiance, as DSO mode 0)",
    "initializer.seed": "seed of the initializer's random choices (RANSAC, point selection)",
    "initializer.densities": "coarse: points per level as a fraction of W0·H0 (DSO "
    "0.03, 0.05, 0.15, 0.5, 1)",
    "initializer.min_gradient": "coarse: |∇I| floor of the coarser levels' point selection",
    "initializer.iterations": "coarse: LM iterations per level (DSO 5, 5, 10, 30, 50)",
    "initializer.alpha_w": "coarse: weight of the inverse-depth regulariser α_W (DSO 150²)",
    "initializer.alpha_k": "coarse: translation threshold α_K of the regulariser switch "
    "(DSO 2.5²)",
    "initializer.coupling_weight": "coarse: weight coupling a point to its neighbours' mean "
    "inverse depth",
    "initializer.reg_weight": "coarse: weight of the neighbour regularisation (DSO 0.8)",
    "initializer.n_neighbours": "coarse: neighbours per point in the regulariser",
    "initializer.max_pixel_step": "coarse: largest pixel step that counts as converged (px)",
    "initializer.frames_after_snap": "coarse: frames the initializer keeps refining after the "
    "translation first exceeds α_K",
    "initializer.min_good_fraction": "coarse: share of level-0 points that must stay valid",
    "initializer.flow_points": "flow: level-0 points wanted for the two-view geometry",
    "initializer.ransac_threshold_px": "flow: RANSAC inlier threshold (px)",
    "initializer.ransac_prob": "flow: RANSAC confidence",
    "initializer.min_inliers": "flow: fewest RANSAC inliers of an accepted pose",
    "initializer.min_inlier_fraction": "flow: fewest inliers as a share of the matched points",
    "initializer.min_parallax_deg": "flow: median parallax (degrees) needed before initialising",
    "initializer.refine_levels": "flow: pyramid levels of the photometric refinement, coarse to "
    "fine",
    "initializer.refine_iterations": "flow: LM iterations per refinement level",
    "initializer.flow_prior_weight": "flow: coupling of each inverse depth to its triangulated "
    "value",
    "initializer.n_candidates": "flow: best MSAC pose hypotheses refined photometrically (lowest "
    "RMSE wins; 1 trusts the geometric ranking)",
    "initializer.max_refine_change": "flow: drop points whose refined inverse depth moved more "
    "than this fraction from the triangulated seed",
    "initializer.ambiguity_margin": "flow: wait while another hypothesis within this relative "
    "MSAC margin differs by more than the two angles below",
    "initializer.ambiguity_rot_deg": "flow: rotation difference (degrees) of an ambiguous "
    "hypothesis",
    "initializer.ambiguity_tdir_deg": "flow: translation-direction difference (degrees) of an "
    "ambiguous hypothesis",
    "keyframes.weight_translation": "weight of the translation-only optical flow in the "
    "keyframe score (DSO setting_maxShiftWeightT, 0.04·(W+H))",
    "keyframes.weight_rotation": "weight of the rotation-only flow (DSO "
    "setting_maxShiftWeightR)",
    "keyframes.weight_rotation_translation": "weight of the full-motion flow (DSO "
    "setting_maxShiftWeightRT, 0.02·(W+H))",
    "keyframes.weight_affine": "weight of |log a| of the brightness change (DSO "
    "setting_maxAffineWeight)",
    "keyframes.global_weight": "multiplies the whole score (DSO setting_kfGlobalWeight; lower: "
    "fewer keyframes)",
    "keyframes.residual_factor": "a frame whose RMSE exceeds this times the keyframe's first "
    "RMSE becomes a keyframe (DSO 2)",
    "keyframes.max_interval": "a keyframe at least every this many frames (0: off)",
}


# --------------------------------------------------------------------------------------
# loading and validation
# --------------------------------------------------------------------------------------


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin in (tuple, list):
        args = typing.get_args(tp)
        inner = _type_name(args[0]) if args else "any"
        return f"list of {inner}"
    if tp is type(None):
        return "null"
    return getattr(tp, "__name__", str(tp))


def _where(key: str, source: str) -> str:
    return f"'{key}' (from {source})" if source else f"'{key}'"


def _coerce(value: Any, tp: Any, key: str, source: str) -> Any:
    """Check ``value`` against the annotation ``tp``; return it in canonical form."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key, source)
            except ConfigError as exc:
                errors.append(exc)
        raise ConfigError(
            f"{_where(key, source)} must be {_type_name(tp)}, got {value!r}"
        ) from (errors[0] if errors else None)
    if dataclasses.is_dataclass(tp):
        if isinstance(tp, type) and isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{_where(key, source)} must be a mapping of {tp.__name__} keys")
        return from_dict(tp, value, source=source, prefix=key)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            hint = f" (a YAML list, e.g. [{value}, {value}])" if isinstance(value, (int, float)) \
                else ""
            raise ConfigError(
                f"{_where(key, source)} must be {_type_name(tp)}, got {value!r}{hint}")
        args = typing.get_args(tp)
        inner = args[0] if args else Any
        items = [_coerce(v, inner, f"{key}[{i}]", source) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{_where(key, source)} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{_where(key, source)} must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{_where(key, source)} must be a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{_where(key, source)} must be a string, got {value!r}")
        return value
    if typing.get_origin(tp) is dict or tp is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{_where(key, source)} must be a mapping, got {value!r}")
        return dict(value)
    raise ConfigError(f"{_where(key, source)}: unsupported config type {tp!r}")


def _check_constraints(value: Any, meta: Mapping[str, Any], key: str, source: str) -> None:
    choices = meta.get("choices")
    if choices is not None and value is not None and value not in choices:
        allowed = ", ".join(repr(c) for c in choices)
        raise ConfigError(f"{_where(key, source)} is {value!r}; allowed values: {allowed}")
    low, high = meta.get("low"), meta.get("high")
    if (low is None and high is None) or value is None:
        return
    values = value if isinstance(value, (list, tuple)) else [value]
    for v in values:
        if not isinstance(v, (int, float)):
            continue
        if (low is not None and v < low) or (high is not None and v > high):
            lo = "-inf" if low is None else low
            hi = "inf" if high is None else high
            raise ConfigError(f"{_where(key, source)} is {v!r}; allowed range: [{lo}, {hi}]")


def _suggest(name: str, known: list[str], prefix: str) -> str:
    """``did you mean 'x'?`` for a close match, else the list of known keys."""
    import difflib

    close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
    if close:
        full = f"{prefix}.{close[0]}" if prefix else close[0]
        return f"did you mean '{full}'?"
    return "known keys here: " + ", ".join(known)


def from_dict(cls: type[T], data: Mapping[str, Any], source: str = "", prefix: str = "") -> T:
    """Build and validate the dataclass ``cls`` from a (possibly partial) mapping.

    Missing keys take the dataclass defaults; unknown keys, wrong types and values out
    of range raise :class:`ConfigError` naming the dotted key and ``source``.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{_where(prefix or '<root>', source)} must be a mapping")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in data if k not in fields]
    if unknown:
        key = f"{prefix}.{unknown[0]}" if prefix else str(unknown[0])
        raise ConfigError(f"unknown key {_where(key, source)}; "
                          + _suggest(str(unknown[0]), sorted(fields), prefix))
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name in data:
            value = _coerce(data[name], hints[name], key, source)
        elif f.default is not _MISSING:
            value = f.default
        elif f.default_factory is not _MISSING:
            value = f.default_factory()
        else:
            raise ConfigError(f"missing required key {_where(key, source)}")
        _check_constraints(value, f.metadata, key, source)
        kwargs[name] = value
    try:
        obj = cls(**kwargs)
        if hasattr(obj, "validate"):  # dataclasses with cross-field checks
            obj.validate()
    except ConfigError as exc:
        raise ConfigError(f"{exc} (in {source or 'defaults'})") from exc
    return obj


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain, YAML-safe nested dict of a config dataclass (tuples become lists)."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(cfg)


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping; a missing file or bad syntax is a ConfigError naming the file."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    try:
        data = yaml_load(p.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f":{mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{p}{line}: invalid YAML ({getattr(exc, 'problem', exc)})") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: the top level must be a mapping of keys")
    return data


def parse_override(text: str) -> tuple[list[str], Any]:
    """Split ``a.b.c=value`` into the key path and a YAML-parsed value."""
    if "=" not in text:
        raise ConfigError(f"override '{text}' must have the form key.sub=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override '{text}' has an empty key")
    try:
        value = yaml_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"override '{text}': value is not valid YAML") from exc
    return key.split("."), value


def apply_overrides(data: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Return a copy of ``data`` with each ``key.sub=value`` override set in place."""
    out = _deep_copy(data)
    for text in overrides:
        path, value = parse_override(text)
        node = out
        for part in path[:-1]:
            child = node.get(part)
            if not isinstance(child, dict):
                child = {}
                node[part] = child
            node = child
        node[path[-1]] = value
    return out


def _deep_copy(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _deep_copy(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_deep_copy(v) for v in d]
    return d


def _merge(base: dict[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = _deep_copy(base)
    for k, v in top.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = _deep_copy(v)
    return out


def load_config(
    path: str | Path | None = None,
    overrides: Iterable[str] = (),
    cls: type[T] = Config,  # type: ignore[assignment]
    flags: Sequence[tuple[str, str]] = (),
) -> T:
    """Defaults ← YAML file ← command flags ← dotted overrides, validated into ``cls``.

    ``flags``: ``(key=value, flag name)`` pairs a command derives from its own options
    (``--skip 4`` → ``("dataset.skip=4", "--skip")``). Errors from the file name the file,
    errors from a flag name that flag, errors from overrides say ``--set``.
    """
    data: dict[str, Any] = {}
    source = ""
    if path is not None:
        data = read_yaml(path)
        source = str(path)
        try:
            from_dict(cls, data, source=source)  # report file errors against the file
        except ConfigError as exc:
            raise _with_line(exc, Path(path)) from None
    for text, flag in flags:
        data = apply_overrides(data, [text])
        source = flag
        from_dict(cls, data, source=flag)  # report a bad flag value against the flag
    overrides = list(overrides)
    if overrides:
        return from_dict(cls, apply_overrides(data, overrides), source="--set")
    return from_dict(cls, data, source=source)


def key_lines(text: str) -> dict[str, int]:
    """1-based line of every dotted key of a YAML mapping (``{}`` if it does not compose)."""
    try:
        root = yaml.compose(text, Loader=YamlLoader)
    except yaml.YAMLError:
        return {}
    lines: dict[str, int] = {}

    def walk(node: Any, prefix: str) -> None:
        if not isinstance(node, yaml.MappingNode):
            return
        for k, v in node.value:
            key = f"{prefix}.{k.value}" if prefix else str(k.value)
            lines[key] = k.start_mark.line + 1
            walk(v, key)

    walk(root, "")
    return lines


def _with_line(exc: ConfigError, path: Path) -> ConfigError:
    """``exc`` with ``(from FILE)`` turned into ``(from FILE:LINE)`` of the key it names."""
    import re

    msg = str(exc)
    tag = f"(from {path})"
    m = re.search(r"'([^']+)' " + re.escape(tag), msg)
    if m is None:
        return exc
    lines = key_lines(path.read_text())
    key = re.sub(r"\[\d+\]", "", m.group(1))
    while key and key not in lines:
        key = key.rpartition(".")[0]
    if not key:
        return exc
    return ConfigError(msg.replace(tag, f"(from {path}:{lines[key]})"))


def merge_dicts(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """Recursive merge of two plain mappings (``top`` wins); used by presets."""
    return _merge(dict(base), top)


def dump_config(cfg: Any, path: str | Path) -> None:
    """Write the resolved configuration as YAML (``yaml.safe_dump`` of plain dicts)."""
    Path(path).write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False, allow_unicode=True))


def config_reference(cls: type = Config, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """Rows ``(key, type, default, help)`` describing every leaf of a config tree.

    The configuration reference in ``docs/`` is generated from this, so it cannot drift
    from the code.
    """
    rows: list[tuple[str, str, str, str]] = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            rows.extend(config_reference(tp, key))
            continue
        default = f.default if f.default is not _MISSING else f.default_factory()  # type: ignore[misc]
        help_text = f.metadata.get("help", "") or FIELD_HELP.get(key, "")
        extra = []
        if f.metadata.get("choices"):
            extra.append("one of " + ", ".join(str(c) for c in f.metadata["choices"]))
        lo, hi = f.metadata.get("low"), f.metadata.get("high")
        if lo is not None or hi is not None:
            extra.append(f"range [{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]")
        if extra:
            help_text = f"{help_text} ({'; '.join(extra)})" if help_text else "; ".join(extra)
        rows.append((key, _type_name(tp), repr(default), help_text))
    return rows
