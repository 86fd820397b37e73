"""The pair benchmark's result: counts per method and noise level, per-trial records and
per-pair statistics; the targets derived from them; and the result read back from the
folder the runner wrote (``results.csv``, ``trials.csv``, ``pairs.csv``, ``spec.yaml``,
``summary.json``), which is what ``flownorm-vo report DIR`` tabulates.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flownorm_vo.config import load_config
from flownorm_vo.errors import ConfigError, InputError
from flownorm_vo.experiments.pairs.spec import NoiseLevel, PairBenchmarkSpec

RESULT_COLUMNS = ("method", "rot_noise_deg", "trans_noise", "trials", "successes")
TRIAL_COLUMNS = ("pair", "level", "k", "method", "rot_err_deg", "trans_err", "tracker_success",
                 "success")
PAIR_COLUMNS = ("pair", "rotation_deg", "translation_m", "overlap", "points", "depth_scale",
                "redraws")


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


def results_rows(result: BenchmarkResult) -> list[dict[str, Any]]:
    """Rows of results.csv: method, rot_noise_deg, trans_noise, trials, successes."""
    rows = []
    for m, name in enumerate(result.methods):
        for j, lv in enumerate(result.spec.noise.levels):
            rows.append({"method": name, "rot_noise_deg": lv.rot_deg, "trans_noise": lv.trans,
                         "trials": int(result.trials[m, j]),
                         "successes": int(result.successes[m, j])})
    return rows


def is_pairs_folder(path: Path) -> bool:
    """Whether ``path`` is a pair-benchmark folder or its results.csv (by the header)."""
    csv_path = path / "results.csv" if path.is_dir() else path
    if csv_path.suffix != ".csv" or not csv_path.is_file():
        return False
    with open(csv_path, newline="") as f:
        header = next(csv.reader(f), [])
    return set(RESULT_COLUMNS) <= set(header)


def _read_csv(path: Path, types: dict[str, Any]) -> list[dict[str, Any]]:
    """Typed rows of a CSV the runner wrote; InputError naming the bad line."""
    rows = []
    with open(path, newline="") as f:
        for i, r in enumerate(csv.DictReader(f), start=2):
            try:
                rows.append({k: conv(r[k]) for k, conv in types.items()})
            except (TypeError, ValueError, KeyError) as exc:
                raise InputError(path, f"bad row ({exc})", line=i) from exc
    return rows


def _bool(text: str) -> bool:
    if text not in ("True", "False"):
        raise ValueError(f"not True/False: {text!r}")
    return text == "True"


def load_benchmark(path: str | Path) -> BenchmarkResult:
    """The result in the folder the runner wrote (or the folder of its results.csv).

    Needs ``results.csv`` and ``spec.yaml``; ``trials.csv``, ``pairs.csv`` and
    ``summary.json`` (times) are read when present. Bad files raise InputError naming them.
    """
    p = Path(path)
    folder = p if p.is_dir() else p.parent
    spec_path = folder / "spec.yaml"
    if not spec_path.is_file():
        raise InputError(spec_path, "a pair-benchmark report needs the spec.yaml written "
                         "beside results.csv")
    try:
        spec = load_config(spec_path, cls=PairBenchmarkSpec)
    except ConfigError as exc:
        raise InputError(spec_path, str(exc)) from exc
    res_path = folder / "results.csv"
    rows = _read_csv(res_path, {"method": str, "rot_noise_deg": float, "trans_noise": float,
                                "trials": int, "successes": int})
    if not rows:
        raise InputError(res_path, "no rows")
    methods = list(dict.fromkeys(r["method"] for r in rows))
    levels = [(lv.rot_deg, lv.trans) for lv in spec.noise.levels]
    trials = np.zeros((len(methods), len(levels)), np.int64)
    successes = np.zeros_like(trials)
    for i, r in enumerate(rows, start=2):
        key = (r["rot_noise_deg"], r["trans_noise"])
        # the CSV holds levels as %.6g: match them to the spec's at that precision
        j = next((j for j, lv in enumerate(levels)
                  if math.isclose(lv[0], key[0], rel_tol=1e-5, abs_tol=1e-9)
                  and math.isclose(lv[1], key[1], rel_tol=1e-5, abs_tol=1e-9)), None)
        if j is None:
            raise InputError(res_path, f"noise level {key} is not in spec.yaml", line=i)
        m = methods.index(r["method"])
        trials[m, j], successes[m, j] = r["trials"], r["successes"]
    records: list[dict[str, Any]] = []
    if (folder / "trials.csv").is_file():
        records = _read_csv(folder / "trials.csv", {
            "pair": int, "level": int, "k": int, "method": str, "rot_err_deg": float,
            "trans_err": float, "tracker_success": _bool, "success": _bool})
    pair_stats: list[dict[str, Any]] = []
    if (folder / "pairs.csv").is_file():
        pair_stats = _read_csv(folder / "pairs.csv", {
            "pair": int, "rotation_deg": float, "translation_m": float, "overlap": float,
            "points": int, "depth_scale": float, "redraws": int})
    seconds = np.full(len(methods), np.nan)
    wall_s = math.nan
    summary = folder / "summary.json"
    if summary.is_file():
        try:
            data = json.loads(summary.read_text())
            seconds = np.array([float(data["seconds"].get(m, math.nan)) for m in methods])
            wall_s = float(data["wall_s"])
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise InputError(summary, f"not a pair-benchmark summary ({exc})") from exc
    return BenchmarkResult(spec, methods, trials, successes, seconds, records, pair_stats,
                           wall_s)
