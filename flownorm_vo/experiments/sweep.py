"""``run_experiment``: spec → datasets → grid → executor → store → index.

Resume: a run whose row (same run hash) is already in the store is not run again; a
failing run is recorded and the rest go on. Pair-benchmark specs (``experiment: pairs``)
are handed to :func:`flownorm_vo.experiments.pairs.runner.run_pair_benchmark`.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from flownorm_vo.config import to_dict
from flownorm_vo.experiments.executors import execute
from flownorm_vo.experiments.grid import expand_grid, prepare_datasets
from flownorm_vo.experiments.spec import load_spec, spec_kind
from flownorm_vo.experiments.store import ResultStore, write_json_atomic

log = logging.getLogger(__name__)


def run_experiment(
    spec_path: str | Path,
    out_dir: str | Path,
    overrides: Sequence[str] = (),
    scheduler: Any = None,
    workers: int | None = None,
) -> Path:
    """Run (or resume) the experiment of ``spec_path`` into ``out_dir``; returns the store.

    The return value is the experiment folder (``make_report`` reads it); for a pairs
    spec it is the pair benchmark's ``results.csv``. scheduler: Dask address (or a
    LocalCluster); workers: local processes when no scheduler (default 1: in-process).
    """
    out = Path(out_dir)
    if spec_kind(spec_path) == "pairs":
        from flownorm_vo.experiments.pairs.runner import run_pair_benchmark

        run_pair_benchmark(spec_path, out, overrides=tuple(overrides))
        return out / "results.csv"
    loaded = load_spec(spec_path, list(overrides))
    out.mkdir(parents=True, exist_ok=True)
    (out / "spec.yaml").write_text(yaml.safe_dump(
        {**to_dict(loaded.spec), "spec_hash": loaded.spec_hash}, sort_keys=False,
        allow_unicode=True))
    datasets = prepare_datasets(loaded, out)
    tasks = expand_grid(loaded, datasets, out)
    store = ResultStore(out)
    todo = [t for t in tasks if not store.is_done(t.run_id, t.run_hash, loaded.spec.retry_failed)]
    log.info("experiment %s: %d runs, %d already in the store, %d to run",
             loaded.spec.name, len(tasks), len(tasks) - len(todo), len(todo))
    t0 = time.perf_counter()
    n_failed = 0
    for i, (task, row) in enumerate(execute(todo, scheduler=scheduler, workers=workers), 1):
        e = float(row.get("e_align", math.inf)) if not isinstance(row.get("e_align"), str) \
            else math.inf
        if row.get("status") != "finished":
            n_failed += 1
        log.info("[%d/%d] %s %s/%s k=%d r=%d: %s e_align=%.4g%s", i, len(todo), task.dataset,
                 task.method, task.flow_source, task.skip, task.repetition, row.get("status"),
                 e, f" ({row.get('error')})" if row.get("status") != "finished" else "")
        if i % 10 == 0:
            store.write_index(keep=[t.run_id for t in tasks])
    elapsed = time.perf_counter() - t0
    write_json_atomic(out / "last_invocation.json", {
        "runs_total": len(tasks), "runs_executed": len(todo), "runs_failed": n_failed,
        "wall_time_s": elapsed, "workers": workers, "scheduler": None if scheduler is None
        else str(getattr(scheduler, "scheduler_address", scheduler)),
        "spec_hash": loaded.spec_hash,
    })
    store.write_index(keep=[t.run_id for t in tasks])
    return out
