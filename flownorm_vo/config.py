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

from flownorm_vo.errors import ConfigError
from flownorm_vo.frontend.initializer import InitializerConfig
from flownorm_vo.frontend.keyframes import KeyframePolicyConfig
from flownorm_vo.frontend.tracker import TrackerConfig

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
    immature_density: int = option(1500, "immature points selected per new keyframe", low=10)
    point_density: int = option(2000, "active points wanted in the window", low=10)
    bundle_adjustment: bool = option(
        True, "windowed photometric bundle adjustment on every new keyframe"
    )
    ba_iterations: int = option(6, "LM iterations of the window BA per keyframe", low=1)
    ba_huber: float = option(9.0, "Huber threshold of the BA residuals (intensity)", low=0.0)
    ba_affine_prior_a: float = option(1e8, "prior weight pulling each keyframe's A", low=0.0)
    ba_affine_prior_b: float = option(1e5, "prior weight pulling each keyframe's B", low=0.0)
    ba_min_good: int = option(1, "fewest good residuals a point needs to stay", low=0)
    ba_lambda: float = option(1e-2, "starting LM damping of the BA", low=0.0)
    ba_marginalize: bool = option(
        True, "fold keyframes leaving the window into a prior (first-estimate Jacobians)"
    )
    ba_marg_weight: float = option(0.25, "weight of marginalised residuals (DSO 0.5²)", low=0.0)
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
            raise ConfigError(f"{_where(key, source)} must be {_type_name(tp)}, got {value!r}")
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
        allowed = ", ".join(sorted(fields))
        raise ConfigError(f"unknown key {_where(key, source)}; known keys here: {allowed}")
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
        data = yaml.safe_load(p.read_text())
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
        value = yaml.safe_load(raw) if raw.strip() else ""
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
) -> T:
    """Defaults ← YAML file ← dotted overrides, validated into ``cls``.

    Errors from the file name the file; errors from overrides say ``--set``.
    """
    data: dict[str, Any] = {}
    source = ""
    if path is not None:
        data = read_yaml(path)
        source = str(path)
        from_dict(cls, data, source=source)  # report file errors against the file
    overrides = list(overrides)
    if overrides:
        return from_dict(cls, apply_overrides(data, overrides), source="--set")
    return from_dict(cls, data, source=source)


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
        help_text = f.metadata.get("help", "")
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
