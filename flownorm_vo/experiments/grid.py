"""Run grid: datasets (rendered once, cached) × methods × flow sources × skips × repetitions.

Every run is a :class:`RunTask`, a plain picklable record that a worker process or a
Dask worker can execute with nothing but the shared file system. Its ``run_id`` is
readable and stable; its ``run_hash`` covers everything that changes the result (the
dataset identity, the full VO config, the method, the flow source, the skip, the seed), so
a store row is reused only when it is the same run.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flownorm_vo.config import merge_dicts, to_dict
from flownorm_vo.errors import ConfigError
from flownorm_vo.experiments.spec import DatasetEntry, LoadedSpec, resolve_folders, stable_hash

log = logging.getLogger(__name__)

RENDER_MARKER = ".rendered"


@dataclass
class PreparedDataset:
    """A dataset ready to run: ``name`` (tables), ``path`` (folder), ``key`` (identity)."""

    name: str
    path: Path
    key: str
    rendered: bool = False


@dataclass
class RunTask:
    """One run = dataset × method × flow source × skip × repetition.

    vo_config: the complete VO config dict of this run (method, flow.source, dataset.skip
    and seed already set). out_dir: the run's own output folder; store_dir: where the
    worker writes its row (``<store_dir>/<run_id>.json``).
    """

    run_id: str
    run_hash: str
    spec_hash: str
    dataset: str
    dataset_path: str
    method: str
    flow_source: str
    skip: int
    repetition: int
    seed: int
    vo_config: dict[str, Any]
    out_dir: str
    store_dir: str
    dso_cpp: dict[str, Any] = field(default_factory=dict)
    threads: int | None = None


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-") or "x"


def _render_dataset(entry: DatasetEntry, out_root: Path, needs_depth: bool) -> PreparedDataset:
    """Render a preset entry into ``out_root/datasets`` unless an identical one is there."""
    from flownorm_vo.synth import config_from_dict, load_preset, render_sequence

    assert entry.preset is not None
    base = load_preset(entry.preset)
    over: dict[str, Any] = merge_dicts({}, entry.render)
    cam: dict[str, Any] = {}
    if entry.width is not None:
        cam["width"] = entry.width
    if entry.height is not None:
        cam["height"] = entry.height
    if cam:
        over = merge_dicts(over, {"camera": cam})
    if needs_depth:
        over = merge_dicts(over, {"output": {"write_depth": True}})
    cfg = config_from_dict(over, src=f"dataset preset '{entry.preset}'", base=base)
    frames = entry.frames if entry.frames is not None else cfg.frames
    ident = {"config": cfg.to_dict(), "frames": frames, "seed": entry.seed}
    h = stable_hash(ident, 8)
    name = entry.name or f"{Path(entry.preset).stem}-s{entry.seed}"
    folder = out_root / "datasets" / f"{_slug(name)}-{h}"
    if not (folder / RENDER_MARKER).is_file():
        tmp = folder.with_name(folder.name + f".tmp{os.getpid()}")
        if tmp.exists():
            shutil.rmtree(tmp)
        log.info("rendering %s (%d frames, %dx%d) into %s", name, frames, cfg.camera.width,
                 cfg.camera.height, folder)
        render_sequence(cfg, tmp, frames=frames, seed=entry.seed)
        (tmp / RENDER_MARKER).write_text(stable_hash(ident, 64) + "\n")
        if folder.exists():
            shutil.rmtree(folder)
        tmp.rename(folder)
    return PreparedDataset(name=name, path=folder, key=f"render:{h}", rendered=True)


def prepare_datasets(loaded: LoadedSpec, out_root: str | Path) -> list[PreparedDataset]:
    """Resolve folder entries and render preset entries (cached by preset+seed+overrides).

    ``max_sequences`` keeps the first N datasets after glob expansion. Names are made
    unique (``name``, ``name-2``, …) so tables never merge two sequences.
    """
    spec = loaded.spec
    if not spec.datasets:
        raise ConfigError(f"'datasets' (from {loaded.source}) is empty")
    out = Path(out_root).resolve()
    needs_depth = "oracle" in spec.flow_sources
    items: list[tuple[DatasetEntry, Path | None]] = []
    for entry in spec.datasets:
        if entry.path is not None:
            items.extend((entry, p) for p in resolve_folders(spec, entry))
        else:
            items.append((entry, None))
    if spec.max_sequences is not None:
        items = items[: spec.max_sequences]
    prepared: list[PreparedDataset] = []
    seen: dict[str, int] = {}
    for entry, folder in items:
        if folder is None:
            ds = _render_dataset(entry, out, needs_depth)
        else:
            name = entry.name if entry.name and len(resolve_folders(spec, entry)) == 1 \
                else folder.name
            ds = PreparedDataset(name=name, path=folder.resolve(),
                                 key=f"path:{folder.resolve()}")
        n = seen.get(ds.name, 0) + 1
        seen[ds.name] = n
        if n > 1:
            ds.name = f"{ds.name}-{n}"
        prepared.append(ds)
    return prepared


def method_flow_pairs(loaded: LoadedSpec) -> list[tuple[str, str]]:
    """(method, flow source) combinations: dso and dso-cpp use no flow ("none").

    Convention: dso only runs per flow source when the VO config initialises from flow
    (``initializer.method: flow``), because then the flow source changes its result.
    """
    spec = loaded.spec
    dso_uses_flow = loaded.vo_config.get("initializer", {}).get("method") == "flow"
    pairs: list[tuple[str, str]] = []
    for m in spec.methods:
        if m == "dso-cpp" or (m == "dso" and not dso_uses_flow):
            pairs.append((m, "none"))
        else:
            pairs.extend((m, s) for s in spec.flow_sources)
    return pairs


def _result_relevant(vo: dict[str, Any], method: str) -> dict[str, Any]:
    """The VO config without keys that cannot change a result (output, read-ahead). The
    original DSO (``dso-cpp``) reads only the dataset and evaluation sections, so its runs
    stay valid (cached) when our VO's settings change."""
    out = {k: v for k, v in vo.items() if k != "output"}
    out["dataset"] = {k: v for k, v in vo["dataset"].items() if k != "prefetch"}
    if method == "dso-cpp":
        out = {k: out[k] for k in ("dataset", "evaluation") if k in out}
    return out


def expand_grid(loaded: LoadedSpec, datasets: list[PreparedDataset], out_root: str | Path
                ) -> list[RunTask]:
    """Every run of the spec, ordered dataset → method → flow → skip → repetition."""
    spec = loaded.spec
    out = Path(out_root).resolve()
    store_dir = out / "store"
    tasks: list[RunTask] = []
    dso_cpp = to_dict(spec.dso_cpp)
    for ds in datasets:
        for method, flow in method_flow_pairs(loaded):
            for skip in spec.skips:
                for rep in range(spec.repetitions):
                    seed = spec.seed + rep
                    vo = merge_dicts(loaded.vo_config, {
                        "method": "dso" if method == "dso-cpp" else method,
                        "flow": {"source": flow},
                        "dataset": {"skip": skip},
                        "seed": seed,
                    })
                    if "save_points" not in spec.config.get("output", {}):
                        vo["output"]["save_points"] = False
                    vo["output"]["out_dir"] = ""
                    ident = {"dataset": ds.key, "method": method, "flow": flow, "skip": skip,
                             "rep": rep, "vo": _result_relevant(vo, method),
                             "dso_cpp": dso_cpp if method == "dso-cpp" else None}
                    run_hash = stable_hash(ident)
                    run_id = (f"{_slug(ds.name)}__{method}__{flow}__k{skip:02d}__r{rep}"
                              f"__{run_hash[:6]}")
                    tasks.append(RunTask(
                        run_id=run_id, run_hash=run_hash, spec_hash=loaded.spec_hash,
                        dataset=ds.name, dataset_path=str(ds.path), method=method,
                        flow_source=flow, skip=skip, repetition=rep, seed=seed, vo_config=vo,
                        out_dir=str(out / "runs" / run_id), store_dir=str(store_dir),
                        dso_cpp=dso_cpp if method == "dso-cpp" else {},
                        threads=spec.threads_per_run,
                    ))
    return tasks
