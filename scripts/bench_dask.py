"""Wall time of one small skip-sweep grid on a Dask LocalCluster with 1 and with N workers.

Renders a short 320×240 sequence once, writes a spec with `threads_per_run: 1` (OpenCV
single-threaded, so each run keeps about one core busy), then runs the same grid in a
fresh output folder per configuration and prints wall times and the speed-up. Cluster
start-up is excluded. Run it on a quiet machine: other jobs on the cores make two
concurrent runs slower and the ratio meaningless.

    python scripts/bench_dask.py --workers 2 --frames 120 --skips 1 2 3 4 5 6
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import yaml


def _run_grid(spec: Path, out: Path, n_workers: int) -> tuple[float, float]:
    from distributed import LocalCluster

    from flownorm_vo.experiments.store import ResultStore
    from flownorm_vo.experiments.sweep import run_experiment

    with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        t0 = time.perf_counter()
        run_experiment(spec, out, scheduler=cluster.scheduler_address)
        wall = time.perf_counter() - t0
    rows = ResultStore(out).rows()
    return wall, sum(float(r.get("wall_time_s") or 0.0) for r in rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--skips", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6])
    ap.add_argument("--method", default="flownorm")
    ap.add_argument("--work", type=Path, default=None, help="folder for sequence and runs")
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_dask_"))
    seq = work / "sequence"
    if not (seq / "times.txt").is_file():
        from flownorm_vo.synth import config_from_dict, load_preset, render_sequence

        cfg = config_from_dict({"camera": {"width": 320, "height": 240},
                                "frames": args.frames}, base=load_preset("handheld_room"))
        render_sequence(cfg, seq, seed=0)
    spec = work / "spec.yaml"
    spec.write_text(yaml.safe_dump({
        "experiment": "skip_sweep", "name": "bench_dask", "datasets": [{"path": str(seq)}],
        "methods": [args.method], "skips": args.skips, "repetitions": 1,
        "threads_per_run": 1, "config": {"dataset": {"prefetch": 0}},
    }, sort_keys=False))
    results = {}
    for n in (1, args.workers):
        wall, summed = _run_grid(spec, work / f"runs_{n}_{time.time_ns()}", n)
        results[n] = wall
        print(f"{n} worker(s): grid wall {wall:6.1f} s, sum of run wall times {summed:6.1f} s")
    print(f"speed-up with {args.workers} workers: {results[1] / results[args.workers]:.2f}x")


if __name__ == "__main__":
    main()
