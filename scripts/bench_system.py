"""End-to-end speed of the VO: per-stage milliseconds per frame and frames per second.

    python scripts/bench_system.py [SEQUENCE] [--methods dso flownorm] [--frames 300]

Without SEQUENCE the demo preset is rendered (640×480) into a temporary folder. Runs in
deterministic mode (every frame tracked and mapped in order) and prints, per method, the
median of each stage over the tracked frames and the mean frame rate. JIT warm-up (the
first run's compile) is excluded by a short warm-up run first.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from flownorm_vo.config import load_config
from flownorm_vo.output.base import FrameResult, Sink
from flownorm_vo.run import run_sequence


class _Collect(Sink):
    def __init__(self) -> None:
        self.rows: list[dict[str, float]] = []

    def on_frame(self, result: FrameResult) -> None:
        if result.status in ("tracked", "keyframe") and "track" in result.timings_ms:
            self.rows.append(dict(result.timings_ms, keyframe=float(result.status == "keyframe")))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("sequence", nargs="?", help="dataset folder (default: render the demo)")
    ap.add_argument("--methods", nargs="+", default=["dso", "flownorm"])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_system_"))
    seq = Path(args.sequence) if args.sequence else tmp / "seq"
    if not args.sequence:
        from flownorm_vo.synth import load_preset, render_sequence

        render_sequence(load_preset("handheld_room"), seq, frames=args.frames, seed=0)
    for method in args.methods:
        cfg = load_config(None, [f"method={method}", *args.overrides])
        warm = load_config(None, [f"method={method}", "dataset.max_frames=20", *args.overrides])
        run_sequence(seq, warm, tmp / f"warm_{method}", progress=False)
        sink = _Collect()
        t0 = time.perf_counter()
        summary = run_sequence(seq, cfg, tmp / method, progress=False, extra_sinks=[sink])
        wall = time.perf_counter() - t0
        stages = sorted({k for r in sink.rows for k in r if k != "keyframe"})
        ate = summary.get("metrics", {}).get("ate_percent", float("nan"))
        print(f"\n{method}: {summary['frames']} frames in {wall:.1f} s = "
              f"{summary['frames'] / wall:.1f} frames/s, {summary['keyframes']} keyframes, "
              f"{summary['losses']} losses, ATE {ate:.2f} %")
        print(f"  {'stage':<12} {'median ms':>10} {'mean ms':>9}  (tracked frames)")
        for st in stages:
            vals = [r[st] for r in sink.rows if st in r]
            print(f"  {st:<12} {statistics.median(vals):>10.2f} {statistics.fmean(vals):>9.2f}")
        kf = [r["mapping"] for r in sink.rows if r["keyframe"] and "mapping" in r]
        if kf:
            print(f"  mapping on keyframes: median {statistics.median(kf):.1f} ms over {len(kf)}")


if __name__ == "__main__":
    main()
