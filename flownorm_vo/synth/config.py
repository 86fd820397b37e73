"""Typed renderer configuration and YAML presets (``configs/synth/*.yaml``).

Defaults live in the dataclasses; a preset only overrides what it names. Unknown keys and
wrongly typed values raise ``ConfigError`` naming the key and the file.
"""

from __future__ import annotations

import copy
import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from flownorm_vo.errors import ConfigError
from flownorm_vo.yaml_io import yaml_load

PRESET_DIRS: tuple[Path, ...] = (
    Path(__file__).resolve().parents[2] / "configs" / "synth",  # source checkout
    Path(__file__).resolve().parents[1] / "configs" / "synth",  # installed package data
)


@dataclass
class CameraSpec:
    """Pinhole camera: fx = fy = focal_ratio·width, principal point at the image centre."""

    width: int = 640
    height: int = 480
    focal_ratio: float = 0.75


@dataclass
class SceneSpec:
    """Room layout (see ``scene.build_room_scene``)."""

    room_size: list[float] = field(default_factory=lambda: [8.0, 3.0, 6.0])
    n_boxes: int = 4
    n_planes: int = 2
    camera_margin: float = 1.2
    photo_fraction: float = 0.5
    texel_min_m: float = 0.004
    texel_max_m: float = 0.016
    lod_bias: float = 0.0


@dataclass
class SegmentSpec:
    """One stretch of a scripted trajectory (``synth/scripted.py``).

    speed_mps along the waypoint path and the turn rates hold for ``duration`` seconds after a
    smoothstep ramp from the previous segment's values; ``look_at`` [x, y, z] (world m)
    replaces the rates by the constant ones that face that point at the segment's end.
    """

    duration: float = 1.0
    speed_mps: float = 0.5
    yaw_rate_dps: float = 0.0
    pitch_rate_dps: float = 0.0
    look_at: list[float] = field(default_factory=list)


@dataclass
class TrajectorySpec:
    """Camera motion: kind ∈ {handheld, fast_rotation, loop, scripted}.

    handheld/fast_rotation/loop are random sinusoids (speed_mps, angular_speed_dps,
    loop_laps); scripted follows ``waypoints`` (world m, room centred at the origin, y down)
    with the speed and turn-rate profile of ``segments``, starting at start_yaw_deg /
    start_pitch_deg, ramps of ramp_s seconds between segments.
    """

    kind: str = "handheld"
    speed_mps: float = 0.7
    angular_speed_dps: float = 35.0
    clearance_m: float = 0.5
    loop_laps: int = 1
    waypoints: list[list[float]] = field(default_factory=list)
    closed: bool = False
    start_yaw_deg: float = 0.0
    start_pitch_deg: float = 0.0
    ramp_s: float = 0.5
    segments: list[SegmentSpec] = field(default_factory=list)


@dataclass
class PhotometricSpec:
    """Image model I = G(t/t_ref · V · B) + noise, then 8-bit quantisation.

    response ∈ {linear, gamma, filmic}; vignette: relative fall-off at the image corner (0 = none);
    exposure_stops: ± range of the exposure time in stops around exposure_ms (0 = constant);
    noise_std: read noise (grey levels); shot_noise: variance per grey level of signal;
    blur_samples: sub-frame renders averaged over shutter_fraction·exposure (1 = no blur).
    """

    response: str = "linear"
    gamma: float = 2.2
    filmic_a: float = 3.0
    vignette: float = 0.0
    exposure_ms: float = 10.0
    exposure_stops: float = 0.0
    exposure_period_s: float = 4.0
    noise_std: float = 0.0
    shot_noise: float = 0.0
    blur_samples: int = 1
    shutter_fraction: float = 1.0


@dataclass
class OutputSpec:
    """What ``render_sequence`` writes besides images/times/camera/groundtruth."""

    write_depth: bool = False
    depth_dtype: str = "float16"
    flow_pairs: list[list[int]] = field(default_factory=list)
    flow_skip: int = 0
    flow_stride: int = 0
    flow_tol: float = 0.02
    png_compression: int = 1


@dataclass
class SynthConfig:
    """Full renderer configuration (a preset)."""

    name: str = "custom"
    seed: int = 0
    frames: int = 300
    fps: float = 30.0
    start_time: float = 0.0
    threads: int = 1
    camera: CameraSpec = field(default_factory=CameraSpec)
    scene: SceneSpec = field(default_factory=SceneSpec)
    trajectory: TrajectorySpec = field(default_factory=TrajectorySpec)
    photometric: PhotometricSpec = field(default_factory=PhotometricSpec)
    output: OutputSpec = field(default_factory=OutputSpec)

    def to_dict(self) -> dict:
        """Plain nested dict (safe for ``yaml.safe_dump`` / json)."""
        return dataclasses.asdict(self)


_CHOICES = {
    ("trajectory", "kind"): ("handheld", "fast_rotation", "loop", "scripted"),
    ("photometric", "response"): ("linear", "gamma", "filmic"),
    ("output", "depth_dtype"): ("float16", "float32"),
}


def _check_scalar(value, typ, key: str, src: str):
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{src}: key '{key}' must be true/false, got {value!r}")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{src}: key '{key}' must be an integer, got {value!r}")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{src}: key '{key}' must be a number, got {value!r}")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{src}: key '{key}' must be a string, got {value!r}")
        return value
    raise ConfigError(f"{src}: key '{key}' has unsupported type {typ}")  # pragma: no cover


def _convert(value, typ, key: str, src: str):
    origin = typing.get_origin(typ)
    if origin is list:
        (inner,) = typing.get_args(typ)
        if not isinstance(value, list):
            raise ConfigError(f"{src}: key '{key}' must be a list, got {value!r}")
        if dataclasses.is_dataclass(inner):
            items = []
            for i, v in enumerate(value):
                item = inner()
                _apply(item, v, src, f"{key}[{i}].")
                items.append(item)
            return items
        return [_convert(v, inner, f"{key}[{i}]", src) for i, v in enumerate(value)]
    return _check_scalar(value, typ, key, src)


def _apply(obj, data: dict, src: str, prefix: str = "") -> None:
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    if not isinstance(data, dict):
        raise ConfigError(f"{src}: section '{prefix.rstrip('.') or '<top>'}' must be a mapping")
    for key, value in data.items():
        full = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(f"{src}: unknown key '{full}' (known: {', '.join(sorted(names))})")
        typ = hints[key]
        if dataclasses.is_dataclass(typ):
            _apply(getattr(obj, key), value, src, f"{full}.")
            continue
        val = _convert(value, typ, full, src)
        section = prefix.rstrip(".")
        choices = _CHOICES.get((section, key))
        if choices and val not in choices:
            raise ConfigError(f"{src}: key '{full}' must be one of {choices}, got {val!r}")
        setattr(obj, key, val)


def validate(cfg: SynthConfig, src: str = "<config>") -> SynthConfig:
    """Range checks that the type system cannot express; returns ``cfg``."""
    checks = [
        (cfg.frames >= 1, "frames must be ≥ 1"),
        (cfg.fps > 0, "fps must be > 0"),
        (cfg.camera.width >= 8 and cfg.camera.height >= 8, "camera size must be ≥ 8"),
        (len(cfg.scene.room_size) == 3, "scene.room_size needs 3 values"),
        (0 < cfg.scene.texel_min_m <= cfg.scene.texel_max_m, "need 0 < texel_min_m ≤ texel_max_m"),
        (cfg.photometric.exposure_ms > 0, "photometric.exposure_ms must be > 0"),
        (cfg.photometric.blur_samples >= 1, "photometric.blur_samples must be ≥ 1"),
        (0 <= cfg.photometric.vignette < 1, "photometric.vignette must be in [0, 1)"),
        (cfg.trajectory.clearance_m > 0, "trajectory.clearance_m must be > 0"),
        (all(len(p) == 2 for p in cfg.output.flow_pairs), "output.flow_pairs entries are [i, j]"),
    ]
    tr = cfg.trajectory
    checks += [
        (all(len(w) == 3 for w in tr.waypoints), "trajectory.waypoints entries are [x, y, z]"),
        (tr.ramp_s >= 0, "trajectory.ramp_s must be ≥ 0"),
        (tr.kind != "scripted" or len(tr.waypoints) >= 2,
         "trajectory kind 'scripted' needs ≥ 2 trajectory.waypoints"),
        (tr.kind != "scripted" or len(tr.segments) >= 1,
         "trajectory kind 'scripted' needs trajectory.segments"),
    ]
    for i, seg in enumerate(tr.segments):
        checks += [
            (seg.duration > 0, f"trajectory.segments[{i}].duration must be > 0"),
            (seg.speed_mps >= 0, f"trajectory.segments[{i}].speed_mps must be ≥ 0"),
            (len(seg.look_at) in (0, 3), f"trajectory.segments[{i}].look_at is [x, y, z]"),
        ]
    for ok, msg in checks:
        if not ok:
            raise ConfigError(f"{src}: {msg}")
    return cfg


def config_from_dict(data: dict, src: str = "<dict>", base: SynthConfig | None = None
                     ) -> SynthConfig:
    """SynthConfig from a nested dict of overrides (unknown key → ConfigError)."""
    cfg = copy.deepcopy(base) if base is not None else SynthConfig()
    _apply(cfg, data or {}, src)
    return validate(cfg, src)


def available_presets() -> list[str]:
    """Names of the YAML presets found in the preset folders."""
    names: set[str] = set()
    for d in PRESET_DIRS:
        if d.is_dir():
            names.update(p.stem for p in d.glob("*.yaml"))
    return sorted(names)


def load_preset(name_or_path: str | Path) -> SynthConfig:
    """Load a preset by name (``configs/synth/NAME.yaml``) or by path to a YAML file.

    Raises ConfigError for an unknown preset, invalid YAML, unknown keys or bad values.
    """
    p = Path(name_or_path)
    if p.suffix not in (".yaml", ".yml") or not p.is_file():
        found = [d / f"{name_or_path}.yaml" for d in PRESET_DIRS]
        found = [f for f in found if f.is_file()]
        if not found:
            raise ConfigError(
                f"unknown synth preset '{name_or_path}' (available: "
                f"{', '.join(available_presets()) or 'none'})")
        p = found[0]
    try:
        data = yaml_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: invalid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: top level must be a mapping")
    data.setdefault("name", p.stem)
    return config_from_dict(data, str(p))
