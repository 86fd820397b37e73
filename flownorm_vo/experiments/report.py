"""Reports of a skip sweep (the paper's Table I, cumulative plot, max-skip bars) and of the
pair benchmark's results.csv. Markdown + PNG (matplotlib, Agg backend).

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

import csv
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flownorm_vo.errors import InputError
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
# pair benchmark results.csv
# ------------------------------------------------------------------------------------------

PAIR_COLUMNS = ("method", "rot_noise_deg", "trans_noise", "trials", "successes")


def is_pairs_csv(path: Path) -> bool:
    """Whether ``path`` is a pair-benchmark results.csv (by its header)."""
    if path.suffix != ".csv" or not path.is_file():
        return False
    with open(path, newline="") as f:
        header = next(csv.reader(f), [])
    return set(PAIR_COLUMNS) <= set(header)


def load_pairs_csv(path: Path) -> list[dict[str, Any]]:
    """Rows of a pair-benchmark results.csv, typed; InputError naming the bad line."""
    rows = []
    with open(path, newline="") as f:
        for i, r in enumerate(csv.DictReader(f), start=2):
            try:
                rows.append({"method": r["method"], "rot": float(r["rot_noise_deg"]),
                             "trans": float(r["trans_noise"]), "trials": int(r["trials"]),
                             "successes": int(r["successes"])})
            except (TypeError, ValueError, KeyError) as exc:
                raise InputError(path, f"bad pair-benchmark row ({exc})", line=i) from exc
    if not rows:
        raise InputError(path, "no rows")
    return rows


def pairs_markdown(rows: list[dict[str, Any]]) -> str:
    """Success rate per noise level (rows) and method (columns), with the total."""
    methods = list(dict.fromkeys(r["method"] for r in rows))
    levels = list(dict.fromkeys((r["rot"], r["trans"]) for r in rows))
    cell = {(r["method"], r["rot"], r["trans"]): r for r in rows}
    lines = ["| rot noise (deg) | trans noise | " + " | ".join(methods) + " |",
             "|---:|---:|" + "---:|" * len(methods)]
    for rot, tr in levels:
        parts = []
        for m in methods:
            r = cell.get((m, rot, tr))
            if r is None:
                parts.append("–")
                continue
            pct = 100 * r["successes"] / max(r["trials"], 1)
            parts.append(f"{r['successes']}/{r['trials']} ({pct:.1f} %)")
        lines.append(f"| {rot:g} | {tr:g} | " + " | ".join(parts) + " |")
    tot = []
    for m in methods:
        s = sum(r["successes"] for r in rows if r["method"] == m)
        n = sum(r["trials"] for r in rows if r["method"] == m)
        tot.append(f"**{s}/{n} ({100 * s / max(n, 1):.1f} %)**")
    lines.append("| **all** | | " + " | ".join(tot) + " |")
    return "\n".join(lines) + "\n"


def plot_pairs(rows: list[dict[str, Any]], path: Path) -> Path:
    """Success rate against noise level (x: levels in file order), one line per method."""
    plt = _pyplot()
    methods = list(dict.fromkeys(r["method"] for r in rows))
    levels = list(dict.fromkeys((r["rot"], r["trans"]) for r in rows))
    cell = {(r["method"], r["rot"], r["trans"]): r for r in rows}
    x = np.arange(len(levels))
    fig, ax = plt.subplots(figsize=(max(6.4, 0.7 * len(levels) + 2), 4.2))
    for m in methods:
        y = [100 * cell[(m, *lv)]["successes"] / max(cell[(m, *lv)]["trials"], 1)
             if (m, *lv) in cell else np.nan for lv in levels]
        ax.plot(x, y, marker="o", label=m)
    ax.set_xticks(x, [f"{r:g}°/{t:g}" for r, t in levels], rotation=30, ha="right")
    ax.set_xlabel("start-pose noise (rotation / translation)")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-2, 102)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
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
    """Write the report of a skip sweep or of a pair-benchmark results.csv; return its files.

    results_path: an experiment folder, its results.jsonl / results.csv, or a pair
    benchmark's results.csv (recognised by its columns). out_dir: default
    ``<experiment folder>/report``. Files: report.md + PNG plots.
    """
    src = Path(results_path)
    folder = src if src.is_dir() else src.parent
    out = Path(out_dir) if out_dir is not None else folder / "report"
    out.mkdir(parents=True, exist_ok=True)
    if is_pairs_csv(src):
        prow = load_pairs_csv(src)
        md = out / "pairs_report.md"
        png = plot_pairs(prow, out / "pairs_success.png")
        md.write_text(f"# Pair benchmark\n\nFrom `{src}`.\n\n{pairs_markdown(prow)}\n"
                      f"![success rate]({png.name})\n")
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
        f"\n## Cumulative alignment error\n\n![cumulative]({cum.name})\n\n"
        f"## Max skips per sequence\n\n![max skips]({bars.name})\n")
    return [md, cum, bars]
