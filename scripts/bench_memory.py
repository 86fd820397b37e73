"""Memory over a long rendered sequence: resident set size every N frames, and the peak.

    python scripts/bench_memory.py [--frames 5000] [--size 320 240] [--every 500]

Renders a long hand-held sequence (the loop preset's camera motion repeated by the
renderer) and runs the VO in deterministic mode, printing the process RSS as it goes.
Keyframes that leave the window release their images, so RSS should stay flat after
the window fills.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
from pathlib import Path

import psutil

from flownorm_vo.config import load_config
from flownorm_vo.output.base import FrameResult, Sink
from flownorm_vo.run import run_sequence


class _Rss(Sink):
    def __init__(self, every: int) -> None:
        self.every = every
        self.proc = psutil.Process()
        self.samples: list[tuple[int, float]] = []

    def on_frame(self, result: FrameResult) -> None:
        if result.index % self.every == 0:
            rss = self.proc.memory_info().rss / 2**20
            self.samples.append((result.index, rss))
            print(f"frame {result.index:6d}: RSS {rss:8.1f} MiB", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--size", type=int, nargs=2, default=(320, 240))
    ap.add_argument("--every", type=int, default=500)
    ap.add_argument("--method", default="dso")
    args = ap.parse_args()
    from flownorm_vo.synth import config_from_dict, load_preset, render_sequence

    tmp = Path(tempfile.mkdtemp(prefix="bench_memory_"))
    w, h = args.size
    cfg = config_from_dict({"camera": {"width": w, "height": h}}, base=load_preset("loop"))
    render_sequence(cfg, tmp / "seq", frames=args.frames, seed=0)
    sink = _Rss(args.every)
    vo = load_config(None, [f"method={args.method}", "output.save_points=false"])
    s = run_sequence(tmp / "seq", vo, tmp / "run", progress=False, extra_sinks=[sink])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    first = [r for i, r in sink.samples if i >= args.every]
    print(f"{s['frames']} frames, {s['keyframes']} keyframes, {s['losses']} losses; "
          f"peak RSS {peak:.0f} MiB; RSS after the first {args.every} frames "
          f"{first[0]:.0f} MiB, at the end {sink.samples[-1][1]:.0f} MiB")


if __name__ == "__main__":
    main()
