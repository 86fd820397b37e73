"""Reports of a skip sweep (the paper's Table I, cumulative plot, max-skip bars) and of the
pair benchmark (success per noise level and method, the paper beside ours, the targets,
convergence plot). Markdown + PNG (matplotlib, Agg backend). The pair benchmark's runner
writes its results.md and convergence.png with the same functions.

Table I, per sequence and method (flownorm.md §6; reference.md §0):

* **avg err (k 1–5)**: mean e_align of the runs with skip 1…5 whose e_align is finite;
  runs without a finite e_align are counted beside it (``✗n``), not averaged in.
* **max acc. skip**: error_0 = mean e_align of the skip-1 runs (inf if any failed); a run
  is acceptable if it finished and e_align < factor · error_0 (factor 3, the spec's
  ``acceptable_factor``). The column is the largest skip k of the sweep such that every
  run at every skip ≤ k is acceptable (0 if a skip-1 run is not).
* **max skip w/o loss**: the largest k such that no run at a skip ≤ k lost tracking
  (``lost``: a tracking loss, a failed run, or no finite e_align); the sweep's largest
  skip (13 in the paper) means none was lost.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flownorm_vo.errors import InputError
from flownorm_vo.experiments.pairs.result import (
    BenchmarkResult,
    is_pairs_folder,
    load_benchmark,
    targets,
)
from flownorm_vo.experiments.pairs.spec import PAPER_RESULT, NoiseLevel
from flownorm_vo.experiments.store import as_float, load_rows

METHOD_ORDER = ("dso", "dso-cpp", "flowinit", "flownorm")


@dataclass
class SequenceScore:
    """Table I cell group of one (sequence, method label)."""

    dataset: str
    label: str
    avg_err_1_5: float
    failed_1_5: int
    runs_1_5: int
    error_0: float
    max_acceptable_skip: int
    max_skip_without_loss: int
    runs: int


def _truthy(v: Any) -> bool:
    if isinstance(v, str):
        return v.strip().lower() in ("true", "1", "yes")
    return bool(v)


def normalise_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows with typed fields (CSV rows hold strings): skip int, e_align float, lost bool."""
    out = []
    for r in rows:
        e = as_float(r.get("e_align"))
        out.append({**r, "skip": int(float(r["skip"])), "e_align": e,
                    "lost": _truthy(r.get("lost")) or not math.isfinite(e),
                    "status": r.get("status") or "finished",
                    "flow_source": r.get("flow_source") or "none"})
    return out


def method_labels(rows: list[dict[str, Any]]) -> dict[tuple[str, str], str]:
    """(method, flow source) → label: the method alone if it ran with one flow source."""
    flows: dict[str, set[str]] = defaultdict(set)
    for r in rows:
        flows[r["method"]].add(r["flow_source"])
    return {(m, f): (m if len(fs) == 1 else f"{m}+{f}") for m, fs in flows.items() for f in fs}


def _label_key(label: str) -> tuple[int, str]:
    base = label.split("+")[0]
    return (METHOD_ORDER.index(base) if base in METHOD_ORDER else len(METHOD_ORDER), label)


def score_sequences(rows: list[dict[str, Any]], acceptable_factor: float = 3.0
                    ) -> list[SequenceScore]:
    """Table I numbers of every (sequence, method label) in ``rows`` (see module doc)."""
    rows = normalise_rows(rows)
    labels = method_labels(rows)
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[(r["dataset"], labels[(r["method"], r["flow_source"])])].append(r)
    scores = []
    for (dataset, label), rs in sorted(groups.items(), key=lambda kv: (kv[0][0],
                                                                       _label_key(kv[0][1]))):
        by_skip: dict[int, list[dict[str, Any]]] = defaultdict(list)
        for r in rs:
            by_skip[r["skip"]].append(r)
        skips = sorted(by_skip)
        base = by_skip.get(1, [])
        e0 = [r["e_align"] for r in base]
        error_0 = float(np.mean(e0)) if e0 and all(math.isfinite(e) for e in e0) else math.inf

        def acceptable(r: dict[str, Any], error_0: float = error_0) -> bool:
            return (r["status"] == "finished" and math.isfinite(r["e_align"])
                    and r["e_align"] < acceptable_factor * error_0)

        max_acc = max_nl = 0
        acc_ok = nl_ok = True
        for k in skips:
            acc_ok = acc_ok and math.isfinite(error_0) and all(acceptable(r) for r in by_skip[k])
            nl_ok = nl_ok and not any(r["lost"] for r in by_skip[k])
            if acc_ok:
                max_acc = k
            if nl_ok:
                max_nl = k
        low = [r for k in skips if 1 <= k <= 5 for r in by_skip[k]]
        finite = [r["e_align"] for r in low if math.isfinite(r["e_align"])]
        scores.append(SequenceScore(
            dataset=dataset, label=label,
            avg_err_1_5=float(np.mean(finite)) if finite else math.inf,
            failed_1_5=len(low) - len(finite), runs_1_5=len(low), error_0=error_0,
            max_acceptable_skip=max_acc, max_skip_without_loss=max_nl, runs=len(rs),
        ))
    return scores


def _fmt(v: float, digits: int = 4) -> str:
    if not math.isfinite(v):
        return "∞"
    return f"{v:.{digits}g}"


def table_i_markdown(scores: list[SequenceScore]) -> str:
    """The paper's Table I: one row per sequence, three columns per method, a mean row."""
    labels = sorted({s.label for s in scores}, key=_label_key)
    datasets = sorted({s.dataset for s in scores})
    cell = {(s.dataset, s.label): s for s in scores}
    head = "| sequence | " + " | ".join(
        f"{lab} avg err (k 1–5) | {lab} max acc. skip | {lab} max skip w/o loss"
        for lab in labels) + " |"
    sep = "|---|" + "---:|" * (3 * len(labels))
    lines = [head, sep]
    for d in datasets:
        parts = []
        for lab in labels:
            s = cell.get((d, lab))
            if s is None:
                parts += ["–", "–", "–"]
                continue
            err = _fmt(s.avg_err_1_5) + (f" ✗{s.failed_1_5}" if s.failed_1_5 else "")
            parts += [err, str(s.max_acceptable_skip), str(s.max_skip_without_loss)]
        lines.append(f"| {d} | " + " | ".join(parts) + " |")
    parts = []
    for lab in labels:
        ss = [s for s in scores if s.label == lab]
        fin = [s.avg_err_1_5 for s in ss if math.isfinite(s.avg_err_1_5)]
        parts += [_fmt(float(np.mean(fin))) if fin else "∞",
                  f"{np.mean([s.max_acceptable_skip for s in ss]):.2f}",
                  f"{np.mean([s.max_skip_without_loss for s in ss]):.2f}"]
    lines.append("| **mean** | " + " | ".join(parts) + " |")
    return "\n".join(lines) + "\n"


def runs_markdown(rows: list[dict[str, Any]]) -> str:
    """Per method: runs, failed, lost, median e_align, median wall time per run."""
    rows = normalise_rows(rows)
    labels = method_labels(rows)
    by: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by[labels[(r["method"], r["flow_source"])]].append(r)
    lines = ["| method | runs | failed | lost tracking | median e_align | median wall s/run |",
             "|---|---:|---:|---:|---:|---:|"]
    for lab in sorted(by, key=_label_key):
        rs = by[lab]
        e = [r["e_align"] for r in rs]
        walls = [as_float(r.get("wall_time_s")) for r in rs]
        walls = [w for w in walls if math.isfinite(w)]
        lines.append(
            f"| {lab} | {len(rs)} | {sum(r['status'] != 'finished' for r in rs)} | "
            f"{sum(r['lost'] for r in rs)} | {_fmt(float(np.median(e)))} | "
            f"{_fmt(float(np.median(walls)), 3) if walls else '–'} |")
    return "\n".join(lines) + "\n"


_DISPLAY = {"dso-cpp": "DSO C++", "dso": "ours dso", "flownorm": "ours flownorm",
            "flowinit": "ours flowinit"}


def _display(label: str) -> str:
    base, _, flow = label.partition("+")
    return _DISPLAY.get(base, base) + (f" ({flow})" if flow else "")


def _reference_first(label: str) -> tuple[int, tuple[int, str]]:
    """Precision tables list DSO C++ (the reference) first, then Table I's order."""
    return (0 if label.split("+")[0] == "dso-cpp" else 1, _label_key(label))


def _median(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.median(finite)) if len(finite) == len(values) and finite else math.inf


def precision_markdown(rows: list[dict[str, Any]]) -> str:
    """A table per sequence and skip: one line per method (issue #13's precision sweep).

    Columns: ATE of every tracked frame (% of the GT path length; ours: trajectory.txt,
    DSO C++: the per-frame poses it prints), its ratio to DSO C++'s, ATE of the keyframes
    (ours: keyframes.txt, DSO: result.txt), e_align, scale drift (e_s with segments of
    20 % of the path; 1 = none), losses (ours: resets after a lost track; DSO: LOST or
    any reset), frames tracked / given. Repetitions: medians (∞ if any run has no value),
    losses summed.
    """
    rows = normalise_rows(rows)
    labels = method_labels(rows)
    cells: dict[tuple[str, int], dict[str, list[dict[str, Any]]]] = defaultdict(
        lambda: defaultdict(list))
    for r in rows:
        cells[(r["dataset"], r["skip"])][labels[(r["method"], r["flow_source"])]].append(r)
    out = []
    for (dataset, skip) in sorted(cells):
        by = cells[(dataset, skip)]
        ref = by.get("dso-cpp")
        ref_ate = _median([as_float(r.get("ate_percent")) for r in ref]) if ref else math.nan
        out += [f"#### {dataset}, skip {skip}", "",
                "| method | ATE % (frames) | ÷ DSO C++ | ATE % (keyframes) | e_align | "
                "scale drift | losses | tracked / frames |",
                "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for lab in sorted(by, key=_reference_first):
            rs = by[lab]
            ate_p = _median([as_float(r.get("ate_percent")) for r in rs])
            ratio = (ate_p / ref_ate if math.isfinite(ate_p) and math.isfinite(ref_ate)
                     and ref_ate > 0 else math.nan)
            tracked = "/".join(str(r.get("frames_tracked")) for r in rs)
            frames = rs[0].get("frames")
            failed = sum(r["status"] != "finished" for r in rs)
            out.append(
                f"| {_display(lab)}{' (' + str(len(rs)) + ' runs)' if len(rs) > 1 else ''} | "
                f"{_fmt(ate_p, 3)} | {'–' if not math.isfinite(ratio) else f'{ratio:.2f}'} | "
                f"{_fmt(_median([as_float(r.get('kf_ate_percent')) for r in rs]), 3)} | "
                f"{_fmt(_median([r['e_align'] for r in rs]), 3)} | "
                f"{_fmt(_median([as_float(r.get('scale_drift')) for r in rs]), 4)} | "
                f"{sum(int(r.get('losses') or 0) for r in rs)}"
                f"{f' ({failed} failed)' if failed else ''} | {tracked} / {frames} |")
        out.append("")
    return "\n".join(out)


def precision_overview_markdown(rows: list[dict[str, Any]]) -> str:
    """One line per (sequence, skip): ATE % of every method with its ratio to DSO C++'s,
    scale drift and losses side by side (the targets of issue #13 at a glance)."""
    rows = normalise_rows(rows)
    labels = method_labels(rows)
    labs = sorted({labels[(r["method"], r["flow_source"])] for r in rows}, key=_reference_first)
    cell: dict[tuple[str, int, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        cell[(r["dataset"], r["skip"], labels[(r["method"], r["flow_source"])])].append(r)
    keys = sorted({(d, k) for d, k, _ in cell})
    head = ("| sequence | skip | " + " | ".join(f"{_display(lab)} ATE %" for lab in labs)
            + " | " + " | ".join(f"{_display(lab)} scale drift" for lab in labs)
            + " | losses (" + " / ".join(_display(lab) for lab in labs) + ") |")
    lines = [head, "|---|---:|" + "---:|" * (2 * len(labs) + 1)]
    for d, k in keys:
        ref = cell.get((d, k, "dso-cpp"))
        ref_ate = _median([as_float(r.get("ate_percent")) for r in ref]) if ref else math.nan
        ates, drifts, losses = [], [], []
        for lab in labs:
            rs = cell.get((d, k, lab), [])
            if not rs:
                ates.append("–")
                drifts.append("–")
                losses.append("–")
                continue
            a = _median([as_float(r.get("ate_percent")) for r in rs])
            ratio = (f" (×{a / ref_ate:.2g})" if lab != "dso-cpp" and math.isfinite(a)
                     and math.isfinite(ref_ate) and ref_ate > 0 else "")
            ates.append(_fmt(a, 3) + ratio)
            drifts.append(_fmt(_median([as_float(r.get("scale_drift")) for r in rs]), 4))
            losses.append(str(sum(int(r.get("losses") or 0) for r in rs)
                              + sum(r["status"] != "finished" for r in rs)))
        lines.append(f"| {d} | {k} | " + " | ".join(ates) + " | " + " | ".join(drifts)
                     + " | " + " / ".join(losses) + " |")
    return "\n".join(lines) + "\n"


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_cumulative(rows: list[dict[str, Any]], path: Path) -> Path:
    """Number of runs with e_align below e, per method (log-scaled e), as in the paper."""
    plt = _pyplot()
    rows = normalise_rows(rows)
    labels = method_labels(rows)
    by: dict[str, list[float]] = defaultdict(list)
    for r in rows:
        by[labels[(r["method"], r["flow_source"])]].append(r["e_align"])
    finite = [e for es in by.values() for e in es if math.isfinite(e) and e > 0]
    lo = min(finite) if finite else 1e-3
    hi = max(finite) if finite else 1.0
    grid = np.geomspace(lo * 0.8, hi * 1.25, 400)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for lab in sorted(by, key=_label_key):
        es = np.sort(np.asarray([e for e in by[lab] if math.isfinite(e)]))
        counts = np.searchsorted(es, grid, side="left")  # runs with e_align < e
        ax.step(grid, counts, where="post", label=f"{lab} ({len(by[lab])} runs)")
    ax.set_xscale("log")
    ax.set_xlabel("alignment error e")
    ax.set_ylabel("number of runs with e_align < e")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_max_skips(scores: list[SequenceScore], path: Path) -> Path:
    """Per-sequence grouped bars of the two max-skip columns, one group per sequence."""
    plt = _pyplot()
    labels = sorted({s.label for s in scores}, key=_label_key)
    datasets = sorted({s.dataset for s in scores})
    cell = {(s.dataset, s.label): s for s in scores}
    x = np.arange(len(datasets))
    width = 0.8 / max(len(labels), 1)
    fig, axes = plt.subplots(2, 1, figsize=(max(6.4, 1.2 * len(datasets) + 2), 6.0),
                             sharex=True)
    for ax, field, title in ((axes[0], "max_acceptable_skip", "max skip with acceptable "
                              "accuracy"), (axes[1], "max_skip_without_loss",
                                            "max skip without losing tracking")):
        for j, lab in enumerate(labels):
            vals = [getattr(cell[(d, lab)], field) if (d, lab) in cell else 0 for d in datasets]
            ax.bar(x + (j - (len(labels) - 1) / 2) * width, vals, width, label=lab)
        ax.set_ylabel("skip")
        ax.set_title(title)
        ax.grid(True, axis="y", alpha=0.3)
    axes[1].set_xticks(x, datasets, rotation=30, ha="right")
    axes[0].legend(loc="upper right", fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------------------
# the pair benchmark
# ------------------------------------------------------------------------------------------


def _pct(s: int, n: int) -> str:
    return f"{100.0 * s / n:.1f} % ({s}/{n})" if n else "–"


def pair_markdown(result: BenchmarkResult) -> str:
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
          if math.isfinite(result.seconds[m]) else "–" for m in range(len(result.methods))]
    lines.append("| ms per trial | | " + " | ".join(ms) + " |")
    if result.records and result.pair_stats:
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
    if math.isfinite(result.wall_s):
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


def plot_pair_convergence(result: BenchmarkResult, path: Path) -> Path:
    """Convergence rate versus noise, one panel per sweep (matplotlib, Agg backend)."""
    plt = _pyplot()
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
    return path


def _acceptable_factor(results: Path) -> float:
    folder = results if results.is_dir() else results.parent
    spec = folder / "spec.yaml"
    if spec.is_file():
        import yaml

        try:
            data = yaml.safe_load(spec.read_text()) or {}
            return float(data.get("acceptable_factor", 3.0))
        except (yaml.YAMLError, TypeError, ValueError):
            return 3.0
    return 3.0


def make_report(results_path: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Write the report of a skip sweep or of a pair benchmark; return its files.

    results_path: an experiment folder, its results.jsonl / results.csv, or a pair
    benchmark's folder or results.csv (recognised by its columns; needs the spec.yaml
    beside it). out_dir: default ``<experiment folder>/report``. Files: report.md + PNG
    plots.
    """
    src = Path(results_path)
    folder = src if src.is_dir() else src.parent
    out = Path(out_dir) if out_dir is not None else folder / "report"
    out.mkdir(parents=True, exist_ok=True)
    if is_pairs_folder(src):
        result = load_benchmark(src)
        md = out / "report.md"
        png = plot_pair_convergence(result, out / "convergence.png")
        md.write_text(pair_markdown(result) + f"\n![convergence]({png.name})\n")
        return [md, png]
    rows = load_rows(src)
    if not rows:
        raise InputError(src, "no runs in the results")
    factor = _acceptable_factor(src)
    scores = score_sequences(rows, factor)
    cum = plot_cumulative(rows, out / "cumulative_e_align.png")
    bars = plot_max_skips(scores, out / "max_skips.png")
    skips = sorted({int(float(r["skip"])) for r in rows})
    md = out / "report.md"
    md.write_text(
        f"# Skip sweep report\n\nFrom `{src}`: {len(rows)} runs, skips {skips}, "
        f"acceptable = e_align < {factor:g} × error_0.\n\n"
        "## Table I (per sequence)\n\n" + table_i_markdown(scores) +
        "\n`✗n`: runs at skips 1–5 without a finite e_align (not averaged in).\n\n"
        "## Runs per method\n\n" + runs_markdown(rows) +
        "\n## Per sequence and skip\n\nATE in % of the GT path length (Sim(3)-aligned); "
        "scale drift: e_s of the TUM-MonoVO alignment with segments of 20 % of the path "
        "(1 = none); losses: ours a reset after a lost track, DSO C++ LOST or any reset.\n\n"
        + "### Overview\n\n" + precision_overview_markdown(rows) + "\n"
        "(×r: ATE ÷ DSO C++'s on the same sequence and skip; a failed run counts as a "
        "loss here.)\n\n" + precision_markdown(rows) +
        f"\n## Cumulative alignment error\n\n![cumulative]({cum.name})\n\n"
        f"## Max skips per sequence\n\n![max skips]({bars.name})\n")
    return [md, cum, bars]
