"""Speed and accuracy beside the original DSO on the same rendered 640×480 sequences (#16).

    python scripts/bench_vs_dso.py --dso /path/to/dso_dataset [SEQUENCE ...]
        [--render 3] [--rounds 1] [--runs dso-cpp dso flownorm flownorm-rt dso-st
        flownorm-st] [--out DIR]

Without SEQUENCE folders the first ``--render`` sequences of
configs/experiments/precision_sweep.yaml are rendered (cached in OUT/datasets). Per sequence
and round the runs alternate (DSO C++, ours dso, ours flownorm, ours flownorm in
``system.mode=realtime``; each round starts one run later in that list), so a change of
machine load hits every method alike. Every run is its own child process, so the max RSS
(GNU time's ``%M`` of that child, see ``run_child``) and the wall time include start-up:

* wall ms / input frame: the child's wall time / frames given (ours includes Python start,
  imports and loading cached numba code, about 2–4 s; DSO's includes reading the images);
* CPU ms / input frame: the child's user + system CPU time (GNU time) / frames given, all
  its threads together: on a loaded machine the fairer speed comparison, since the wall
  time then mostly measures waiting for a core;
* loop ms / frame (not comparable between the two, so no ratio): ours 1000 /
  summary.json ``fps`` (wall clock of the frame loop only), DSO C++ the
  "ms per frame (single core)" it prints itself: the process's CPU time (clock(), all its
  threads) over its frame loop, the only loop figure it gives in this mode (its "multi
  core" one prints inf with playbackSpeed=0);
* tracking ms / frame: ours the mean ``track`` stage of summary.json; DSO prints no
  per-stage timing, so none is given for it;
* ATE: every tracked frame, Sim(3)-aligned, % of the GT length (ours trajectory.txt, DSO
  the per-frame poses of ``sampleoutput=1``), scored by the same code;
* losses: ours the resets after a lost track, DSO LOST or any reset.

Ratios are ours / DSO C++ of the same sequence and round; the last table gives their
medians. Warm-up runs of 20 frames per method go first (numba cache), not counted.
The load average before and after is printed: quote it with the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from flownorm_vo.config import Config
from flownorm_vo.evaluation.metrics import score_trajectory
from flownorm_vo.experiments.dso_cpp import (
    dso_arguments,
    frame_trajectory,
    parse_dso_stdout,
    run_child,
    write_skipped_sequence,
)
from flownorm_vo.trajectory import read_tum

ROOT = Path(__file__).resolve().parents[1]
SPEC = ROOT / "configs" / "experiments" / "precision_sweep.yaml"
RUNS = ("dso-cpp", "dso", "flownorm", "flownorm-rt", "dso-st", "flownorm-st")
LABELS = {"dso-cpp": "DSO C++", "dso": "ours dso", "flownorm": "ours flownorm",
          "flownorm-rt": "ours flownorm realtime", "dso-st": "ours dso, BA on one core",
          "flownorm-st": "ours flownorm, BA on one core"}
DEFAULT_RUNS = ("dso-cpp", "dso", "flownorm", "flownorm-rt")


def _n_images(seq: Path) -> int:
    return len([ln for ln in (seq / "times.txt").read_text().splitlines() if ln.strip()])


def run_dso(binary: Path, seq: Path, out: Path, timeout_s: float) -> dict[str, Any]:
    """One DSO C++ run (preset 0, mode 0 when pcalib + vignette exist) on ``seq``."""
    out.mkdir(parents=True, exist_ok=True)
    n = _n_images(seq)
    files = write_skipped_sequence(seq, np.arange(n), out / "sequence")
    args, _ = dso_arguments(str(binary), files, {"preset": 0})
    child = run_child(args, out, out / "dso_stdout.txt", out / "dso_stderr.txt", timeout_s)
    log = parse_dso_stdout((out / "dso_stdout.txt").read_text(errors="replace"),
                           out / "dso_stdout.txt")
    frames = frame_trajectory(log, out / "sequence" / "times.txt", out / "dso_stdout.txt")
    ate = math.nan
    if len(frames) >= 3 and (seq / "groundtruth.txt").is_file():
        gt = read_tum(seq / "groundtruth.txt")
        ate = float(score_trajectory(frames, gt, Config().evaluation).get("ate_percent",
                                                                          math.nan))
    return {"rc": child.rc, "frames": n, "wall_s": child.wall_s,
            "max_rss_mb": child.max_rss_mb, "cpu_s": child.cpu_s,
            "loop_ms": log.ms_per_frame.get("single", math.nan), "track_ms": math.nan,
            "ate_percent": ate, "losses": log.losses, "tracked": len(frames)}


def run_ours(method: str, seq: Path, out: Path, timeout_s: float,
             extra: list[str] | None = None) -> dict[str, Any]:
    """One flownorm-vo run in a child process (the CLI), scored by its own summary.json.
    Defaults otherwise (the BA takes numba's threads while a core is idle);
    ``METHOD-rt``: real-time mode; ``METHOD-st``: ``mapping.ba_parallel=false`` (the BA
    on one core: the same results, the serial speed)."""
    realtime = method.endswith("-rt")
    serial = method.endswith("-st")
    sets = [f"method={method.removesuffix('-rt').removesuffix('-st')}",
            f"system.mode={'realtime' if realtime else 'deterministic'}",
            *(["mapping.ba_parallel=false"] if serial else []), *(extra or [])]
    args = [sys.executable, "-m", "flownorm_vo.cli", "run", str(seq), "--out", str(out),
            "--no-progress", *[a for s in sets for a in ("--set", s)]]
    out.mkdir(parents=True, exist_ok=True)
    child = run_child(args, out, out / "stdout.txt", out / "stderr.txt", timeout_s)
    summary = json.loads((out / "summary.json").read_text()) if (
        out / "summary.json").is_file() else {}
    fps = summary.get("fps") or math.nan
    return {"rc": child.rc, "frames": _n_images(seq), "wall_s": child.wall_s,
            "max_rss_mb": child.max_rss_mb, "cpu_s": child.cpu_s,
            "loop_ms": 1e3 / fps if fps and fps > 0 else math.nan,
            "track_ms": (summary.get("timing_ms_per_frame") or {}).get("track", math.nan),
            "ate_percent": (summary.get("metrics") or {}).get("ate_percent", math.nan),
            "losses": summary.get("losses", math.nan), "tracked": summary.get("frames_tracked")}


def _f(v: Any, digits: int = 1) -> str:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return "–"
    return "–" if not math.isfinite(x) else f"{x:.{digits}f}"


def _ratio(a: Any, b: Any) -> float:
    try:
        a, b = float(a), float(b)
    except (TypeError, ValueError):
        return math.nan
    return a / b if math.isfinite(a) and math.isfinite(b) and b > 0 else math.nan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequences", nargs="*", type=Path, help="rendered sequence folders")
    ap.add_argument("--dso", type=Path, default=os.environ.get("DSO_DATASET"),
                    help="DSO's dso_dataset (default: $DSO_DATASET)")
    ap.add_argument("--render", type=int, default=3,
                    help="without SEQUENCE: render this many sequences of the precision sweep")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--runs", nargs="+", default=list(DEFAULT_RUNS), choices=RUNS,
                    help="-st: deterministic with mapping.ba_parallel=false")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: temp)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per run")
    ap.add_argument("--json", type=Path, help="also write every run's numbers here")
    args = ap.parse_args()
    if "dso-cpp" in args.runs and not (args.dso and os.access(args.dso, os.X_OK)):
        ap.error("--dso (or $DSO_DATASET) must name DSO's dso_dataset executable")
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_vs_dso_"))
    # the children import this checkout's code, not an installed copy
    env_path = os.environ.get("PYTHONPATH", "")
    os.environ["PYTHONPATH"] = f"{ROOT}{os.pathsep}{env_path}" if env_path else str(ROOT)
    seqs = list(args.sequences)
    if not seqs:
        from flownorm_vo.experiments.grid import prepare_datasets
        from flownorm_vo.experiments.spec import load_spec

        loaded = load_spec(SPEC, [f"max_sequences={args.render}", "methods=[dso]"])
        seqs = [d.path for d in prepare_datasets(loaded, out)]
    load0 = os.getloadavg()
    print(f"machine: {os.cpu_count()} cores, load average {load0[0]:.2f} / {load0[1]:.2f} / "
          f"{load0[2]:.2f} (1/5/15 min) at the start", flush=True)
    ours = [r for r in args.runs if r != "dso-cpp"]
    for method in ours:  # warm-up: numba's cache is loaded/compiled outside the timing
        run_ours(method, seqs[0], out / "warmup" / method, args.timeout, ["dataset.max_frames=20"])
    results: list[dict[str, Any]] = []
    for rnd in range(args.rounds):
        for si, seq in enumerate(seqs):
            k = (rnd + si) % len(args.runs)
            for run in args.runs[k:] + args.runs[:k]:
                dest = out / "runs" / f"{seq.name}__{run}__r{rnd}"
                if run == "dso-cpp":
                    res = run_dso(args.dso, seq, dest, args.timeout)
                else:
                    res = run_ours(run, seq, dest, args.timeout)
                res.update(sequence=seq.name, run=run, round=rnd)
                results.append(res)
                print(f"  {seq.name} {LABELS[run]}: {res['wall_s']:.1f} s, ATE "
                      f"{_f(res['ate_percent'], 3)} %, {_f(res['max_rss_mb'], 0)} MB",
                      flush=True)
    load1 = os.getloadavg()
    print(f"load average {load1[0]:.2f} / {load1[1]:.2f} / {load1[2]:.2f} at the end\n")
    ref = {(r["sequence"], r["round"]): r for r in results if r["run"] == "dso-cpp"}
    print("| sequence | run | exit | frames (tracked) | wall s | wall ms / input frame | "
          "CPU ms / input frame | loop ms / frame | tracking ms / frame | max RSS MB | ATE % | "
          "losses | wall ÷ DSO | CPU ÷ DSO | RSS ÷ DSO | ATE ÷ DSO |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    ratios: dict[str, dict[str, list[float]]] = {}
    for r in results:
        d = ref.get((r["sequence"], r["round"]), {})
        wall_ms = 1e3 * r["wall_s"] / max(r["frames"], 1)
        rw = _ratio(wall_ms, 1e3 * d["wall_s"] / max(d["frames"], 1)) if d else math.nan
        cpu_ms = 1e3 * r["cpu_s"] / max(r["frames"], 1)
        rc_ = _ratio(cpu_ms, 1e3 * d["cpu_s"] / max(d["frames"], 1)) if d else math.nan
        rr = _ratio(r["max_rss_mb"], d.get("max_rss_mb"))
        ra = _ratio(r["ate_percent"], d.get("ate_percent"))
        if r["run"] != "dso-cpp":
            q = ratios.setdefault(r["run"], {"wall": [], "cpu": [], "rss": [], "ate": []})
            q["wall"].append(rw)
            q["cpu"].append(rc_)
            q["rss"].append(rr)
            q["ate"].append(ra)
        status = "ok" if r["rc"] == 0 else ("timeout" if r["rc"] is None else str(r["rc"]))
        print(f"| {r['sequence']} | {LABELS[r['run']]} | {status} | {r['frames']} "
              f"({r['tracked']}) | {r['wall_s']:.1f} | "
              f"{wall_ms:.1f} | {_f(cpu_ms)} | {_f(r['loop_ms'])} | {_f(r['track_ms'])} | "
              f"{_f(r['max_rss_mb'], 0)} | {_f(r['ate_percent'], 3)} | {r['losses']} | "
              f"{_f(rw, 2)} | {_f(rc_, 2)} | {_f(rr, 2)} | {_f(ra, 2)} |")
    if ratios:
        print("\nmedian ratio ours / DSO C++ over sequences and rounds:\n")
        print("| run | wall ms / input frame | CPU ms / input frame | max RSS | ATE |")
        print("|---|---:|---:|---:|---:|")
        for run, q in ratios.items():
            med = {k: statistics.median([v for v in vs if math.isfinite(v)] or [math.nan])
                   for k, vs in q.items()}
            print(f"| {LABELS[run]} | {_f(med['wall'], 2)} | {_f(med['cpu'], 2)} | "
                  f"{_f(med['rss'], 2)} | {_f(med['ate'], 2)} |")
    if args.json:
        args.json.write_text(json.dumps({"load_start": load0, "load_end": load1,
                                         "runs": results}, indent=1, default=str))
    print(f"\nrun folders: {out / 'runs'}")


if __name__ == "__main__":
    main()
