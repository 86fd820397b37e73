"""Typed experiment spec: the paper's frame-skip sweep as a YAML file (flownorm.md §6).

A spec names the datasets (TUM-MonoVO / ICL-NUIM folders, or renderer presets rendered
once into the output folder), the methods, flow sources, skips and repetitions, and
the VO configuration every run starts from. It is validated with the project's config
machinery (:func:`flownorm_vo.config.from_dict`), so unknown keys and wrong types are
``ConfigError`` naming the dotted key and the file, and dotted ``--set`` overrides work
(``--set skips=[1,4] --set repetitions=1``).

The top-level ``experiment`` key says which runner a spec belongs to: ``skip_sweep``
(this package) or ``pairs`` (:mod:`flownorm_vo.experiments.pairs`); :func:`spec_kind`
reads it without validating the rest, so a CLI can dispatch.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flownorm_vo.config import (
    Config,
    apply_overrides,
    from_dict,
    merge_dicts,
    option,
    read_yaml,
    to_dict,
)
from flownorm_vo.errors import ConfigError

METHODS = ("dso", "flowinit", "flownorm", "dso-cpp")
FLOW_SOURCES = ("dis", "oracle", "network")
KINDS = ("skip_sweep", "pairs")


@dataclass
class DatasetEntry:
    """One dataset line of a spec: a folder (``path``) or a renderer preset (``preset``).

    ``path`` may hold a glob (``sequence_*``): every matching folder becomes a dataset,
    in sorted order. Relative paths are taken against the spec's ``data_root``.
    """

    path: str | None = option(None, "dataset folder (TUM-MonoVO, ICL-NUIM, plain); glob allowed")
    preset: str | None = option(None, "renderer preset name or YAML path (configs/synth/)")
    name: str | None = option(None, "name in tables (default: folder name or preset-seed)")
    seed: int = option(0, "renderer seed (preset datasets)", low=0)
    frames: int | None = option(None, "rendered frame count (None: the preset's)", low=2)
    width: int | None = option(None, "rendered image width (None: the preset's)", low=16)
    height: int | None = option(None, "rendered image height (None: the preset's)", low=16)
    render: dict[str, Any] = option(
        default_factory=dict, help="further renderer overrides, nested like a synth preset"
    )

    def validate(self) -> None:
        """Exactly one of ``path`` and ``preset``."""
        if (self.path is None) == (self.preset is None):
            raise ConfigError("a dataset entry needs exactly one of 'path' and 'preset'")


@dataclass
class DsoCppSettings:
    """The external DSO baseline (method ``dso-cpp``): a user-supplied ``dso_dataset``."""

    binary: str | None = option(None, "path of DSO's dso_dataset executable")
    preset: int = option(0, "DSO preset= (0: default settings, real-time off)", low=0, high=3)
    mode: int | None = option(
        None, "DSO mode= (0 photometric calibration, 1 none, 2 perfect images); "
        "None: 0 when the sequence has pcalib.txt and vignette.png, else 1", low=0, high=2,
    )
    timeout_s: float = option(3600.0, "kill the binary after this many seconds", low=1.0)
    extra_args: list[str] = option(default_factory=list, help="more key=value arguments")
    copy_images: bool = option(
        False, "copy the skipped images instead of symlinking them (for zip datasets and "
        "file systems without links the images are always written)",
    )


@dataclass
class ExperimentSpec:
    """A frame-skip sweep (``configs/experiments/skip_sweep_*.yaml`` mirror it)."""

    experiment: str = option("skip_sweep", "spec kind (pairs specs go to the pair "
                             "benchmark)", choices=("skip_sweep",))
    name: str = option("skip_sweep", "experiment name (report titles)")
    data_root: str = option("", "folder relative dataset paths are taken against "
                            "(~ and $VARS expanded); empty: the working directory")
    datasets: list[DatasetEntry] = option(default_factory=list, help="the sequences")
    max_sequences: int | None = option(None, "use only the first N datasets", low=1)
    methods: list[str] = option(
        default_factory=lambda: ["dso", "flowinit", "flownorm"], help="methods to compare",
        choices=None,
    )
    flow_sources: list[str] = option(
        default_factory=lambda: ["dis"], help="flow sources of flowinit / flownorm runs"
    )
    skips: list[int] = option(
        default_factory=lambda: list(range(1, 14)), help="frame skips k (keep every k-th)",
        low=1,
    )
    repetitions: int = option(2, "runs per (dataset, method, flow source, skip)", low=1)
    seed: int = option(0, "VO seed of repetition 0; repetition r uses seed + r", low=0)
    base_config: str | None = option(None, "VO config YAML the runs start from "
                                     "(relative to the spec file); None: defaults")
    config: dict[str, Any] = option(
        default_factory=dict, help="VO config overrides (nested mapping, like a config file)"
    )
    acceptable_factor: float = option(
        3.0, "a run is acceptable when e_align < factor × e_align at skip 1", low=1.0
    )
    retry_failed: bool = option(False, "re-run runs the store holds as failed")
    threads_per_run: int | None = option(
        None, "OpenCV threads of each run (cv2.setNumThreads in the worker); None: OpenCV's "
        "default (all cores). 1 lets N parallel workers use N cores without contention",
        low=1,
    )
    dso_cpp: DsoCppSettings = option(default_factory=DsoCppSettings)

    def validate(self) -> None:
        """Cross-field checks: known methods / flow sources, a skip 1 for error_0."""
        for m in self.methods:
            if m not in METHODS:
                raise ConfigError(f"'methods' has {m!r}; allowed values: {', '.join(METHODS)}")
        for s in self.flow_sources:
            if s not in FLOW_SOURCES:
                raise ConfigError(
                    f"'flow_sources' has {s!r}; allowed values: {', '.join(FLOW_SOURCES)}")
        if not self.methods:
            raise ConfigError("'methods' is empty")
        if not self.skips:
            raise ConfigError("'skips' is empty")
        if len(set(self.skips)) != len(self.skips):
            raise ConfigError(f"'skips' has duplicates: {self.skips}")
        if 1 not in self.skips:
            raise ConfigError("'skips' must contain 1: error_0 (the reference of acceptable "
                              "accuracy) is the error at skip 1")
        if any(m in ("flowinit", "flownorm") for m in self.methods) and not self.flow_sources:
            raise ConfigError("'flow_sources' is empty but flowinit/flownorm need one")
        if "dso-cpp" in self.methods and not self.dso_cpp.binary:
            raise ConfigError("method dso-cpp needs 'dso_cpp.binary' (path of dso_dataset)")


@dataclass
class LoadedSpec:
    """A validated spec with what was resolved around it.

    spec: the dataclass; source: the file; vo_config: the VO config dict every run starts
    from (validated); spec_hash: 12 hex digits of the resolved spec.
    """

    spec: ExperimentSpec
    source: Path
    vo_config: dict[str, Any]
    spec_hash: str


def spec_kind(path: str | Path) -> str:
    """The ``experiment`` (or ``kind``) key of a spec file: ``skip_sweep`` or ``pairs``.

    Why: one CLI command runs both kinds of spec; only this key is read here.
    """
    data = read_yaml(path)
    kind = data.get("experiment", data.get("kind", "skip_sweep"))
    if kind not in KINDS:
        raise ConfigError(f"'experiment' (from {path}) is {kind!r}; allowed values: "
                          f"{', '.join(KINDS)}")
    return str(kind)


def stable_hash(obj: Any, n: int = 12) -> str:
    """First ``n`` hex digits of the SHA-256 of ``obj`` as canonical JSON."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:n]


def load_spec(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> LoadedSpec:
    """Read, override and validate an experiment spec; also validate its VO config.

    Errors from the file name the file; errors from overrides say ``--set``.
    """
    p = Path(path)
    data = read_yaml(p)
    data.pop("kind", None)  # accepted as a synonym of 'experiment' by spec_kind
    from_dict(ExperimentSpec, data, source=str(p))
    overrides = list(overrides)
    source = "--set" if overrides else str(p)
    spec = from_dict(ExperimentSpec, apply_overrides(data, overrides), source=source)
    base: dict[str, Any] = {}
    if spec.base_config:
        base_path = Path(os.path.expandvars(os.path.expanduser(spec.base_config)))
        if not base_path.is_absolute():
            base_path = p.parent / base_path
        base = read_yaml(base_path)
        from_dict(Config, base, source=str(base_path))
    merged = merge_dicts(base, spec.config)
    try:
        cfg = from_dict(Config, merged, source=f"{source} (config)")
    except ConfigError as exc:
        raise ConfigError(f"{exc}; the VO keys go under 'config:'") from exc
    vo = to_dict(cfg)
    spec_hash = stable_hash({"spec": to_dict(spec), "vo": vo})
    return LoadedSpec(spec, p, vo, spec_hash)


def resolve_folders(spec: ExperimentSpec, entry: DatasetEntry) -> list[Path]:
    """The folders a ``path`` entry stands for (glob expanded, sorted); ConfigError if none."""
    assert entry.path is not None
    raw = os.path.expandvars(os.path.expanduser(entry.path))
    root_text = os.path.expandvars(os.path.expanduser(spec.data_root))
    for text in (raw, root_text):
        if "$" in text:
            raise ConfigError(f"dataset path '{text}' names an environment variable that is "
                              "not set (set it, or --set data_root=/path/to/sequences)")
    root = Path(root_text) if root_text else None
    full = Path(raw) if Path(raw).is_absolute() or root is None else root / raw
    if any(ch in raw for ch in "*?["):
        found = sorted(Path(m) for m in glob.glob(str(full)) if Path(m).is_dir())
        if not found:
            raise ConfigError(f"dataset path '{full}' matches no folder "
                              "(set data_root or the path with --set)")
        return found
    if not full.is_dir():
        raise ConfigError(f"dataset folder '{full}' not found "
                          "(set data_root or the path with --set)")
    return [full]
