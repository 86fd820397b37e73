"""Running the pair benchmark: validate the spec, align every pair from every start pose with
every method, write the results folder (tables and plot through
:mod:`flownorm_vo.experiments.report`, which ``flownorm-vo report DIR`` reads back).
"""

from __future__ import annotations

import csv
import json
import logging
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flownorm_vo.config import dump_config, from_dict, load_config
from flownorm_vo.errors import ConfigError
from flownorm_vo.experiments.pairs.methods import available_methods, get_method, resolve
from flownorm_vo.experiments.pairs.pair import perturb_pose, pose_errors, prepare_pair
from flownorm_vo.experiments.pairs.result import (
    PAIR_COLUMNS,
    RESULT_COLUMNS,
    TRIAL_COLUMNS,
    BenchmarkResult,
    results_rows,
    targets,
)
from flownorm_vo.experiments.pairs.spec import PairBenchmarkSpec
from flownorm_vo.experiments.report import pair_markdown, plot_pair_convergence
from flownorm_vo.frontend.tracker import TrackerConfig

log = logging.getLogger(__name__)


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
        if resolve(name) is None:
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


def spec_from_dict(data: dict[str, Any], source: str = "") -> PairBenchmarkSpec:
    """Validated spec from a plain mapping (tests, notebooks)."""
    spec = from_dict(PairBenchmarkSpec, data, source=source)
    validate_spec(spec, source)
    return spec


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


def _write_csv(path: Path, rows: Iterable[dict[str, Any]], columns: Sequence[str]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(columns))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})


def write_outputs(result: BenchmarkResult, out_dir: str | Path) -> dict[str, str]:
    """Write results.csv, results.md, trials.csv, pairs.csv, spec.yaml, summary.json (times,
    rates, targets) and, with ``spec.plot``, convergence.png.

    Returns {name: path} of the files written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"results_csv": out / "results.csv", "table_md": out / "results.md",
             "trials_csv": out / "trials.csv", "pairs_csv": out / "pairs.csv",
             "spec": out / "spec.yaml"}
    _write_csv(paths["results_csv"], results_rows(result), RESULT_COLUMNS)
    paths["table_md"].write_text(pair_markdown(result))
    _write_csv(paths["trials_csv"], result.records, TRIAL_COLUMNS)
    _write_csv(paths["pairs_csv"], result.pair_stats, PAIR_COLUMNS)
    dump_config(result.spec, paths["spec"])
    paths["summary"] = out / "summary.json"
    paths["summary"].write_text(json.dumps({
        "wall_s": result.wall_s,
        "seconds": {m: float(s) for m, s in zip(result.methods, result.seconds)},
        "rates": {m: result.rate(m) for m in result.methods},
        "targets": targets(result)}, indent=1, allow_nan=True) + "\n")
    if result.spec.plot:
        paths["plot"] = plot_pair_convergence(result, out / "convergence.png")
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
