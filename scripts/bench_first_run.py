"""First run after a fresh install: how much longer than a warm run, and what compiles.

    python scripts/bench_first_run.py [--frames 80] [--width 640] [--height 480] [--repeats 1]
                                      [--profile]

Renders a ``handheld_room`` sequence once (outside the timing), then runs
``flownorm-vo run SEQ`` in a fresh process with an empty ``NUMBA_CACHE_DIR`` (cold: every
kernel compiles) and again with the cache it left (warm), ``--repeats`` times each, and
prints the wall times and the extra time of the cold run (median). ``--profile`` also
lists the functions that took longest to compile in the first cold run (numba's
``numba:compile`` events). The machine's load is printed: compare only on an idle one.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PROFILE_CHILD = r"""
import json, sys, time
import numba.core.event as ev
from collections import defaultdict
totals = defaultdict(float)
class L(ev.Listener):
    def __init__(self):
        self.t0 = {}
    def on_start(self, event):
        self.t0[id(event.data['dispatcher']), str(event.data['args'])] = time.perf_counter()
    def on_end(self, event):
        k = (id(event.data['dispatcher']), str(event.data['args']))
        if k in self.t0:
            d = event.data['dispatcher']
            totals[getattr(d, '__qualname__', None) or d.py_func.__qualname__ + ' ' +
                   d.py_func.__module__] += time.perf_counter() - self.t0.pop(k)
ev.register('numba:compile', L())
import os
if os.environ.get("BENCH_NO_PATCH"):  # measure without flownorm_vo.jit_cache's patch
    import flownorm_vo.jit_cache as jc
    jc._patched = True
from flownorm_vo.cli import main
rc = main(sys.argv[2:])
json.dump(sorted(totals.items(), key=lambda kv: -kv[1]), open(sys.argv[1], 'w'))
sys.exit(rc)
"""


def _run(seq: Path, out: Path, cache: Path, profile: Path | None = None
         ) -> tuple[float, float]:
    """(wall s, CPU s of the child: user + system, less sensitive to a loaded machine)."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    args = ["run", str(seq), "--out", str(out), "--no-progress"]
    cmd = ([sys.executable, "-c", PROFILE_CHILD, str(profile), *args] if profile else
           [sys.executable, "-m", "flownorm_vo.cli", *args])
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if res.returncode != 0:
        sys.exit(f"run failed ({res.returncode}): {res.stderr[-2000:]}")
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    from flownorm_vo.synth import config_from_dict, load_preset, render_sequence

    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        seq = base / "seq"
        cfg = config_from_dict({"camera": {"width": args.width, "height": args.height}},
                               base=load_preset("handheld_room"))
        render_sequence(cfg, seq, frames=args.frames, seed=0)
        cold, warm, cold_cpu, warm_cpu = [], [], [], []
        for r in range(args.repeats):
            cache = base / f"cache{r}"
            cache.mkdir()
            prof = base / "profile.json" if args.profile and r == 0 else None
            w, c = _run(seq, base / f"cold{r}", cache, prof)
            cold.append(w)
            cold_cpu.append(c)
            w, c = _run(seq, base / f"warm{r}", cache)
            warm.append(w)
            warm_cpu.append(c)
            print(f"repeat {r}: cold {cold[-1]:.1f} s (CPU {cold_cpu[-1]:.1f} s), warm "
                  f"{warm[-1]:.1f} s (CPU {warm_cpu[-1]:.1f} s), extra {cold[-1] - warm[-1]:.1f}"
                  f" s wall / {cold_cpu[-1] - warm_cpu[-1]:.1f} s CPU (load "
                  f"{os.getloadavg()[0]:.1f})", flush=True)
        extra = statistics.median(c - w for c, w in zip(cold, warm, strict=True))
        extra_cpu = statistics.median(c - w for c, w in zip(cold_cpu, warm_cpu, strict=True))
        print(f"{args.frames} frames {args.width}x{args.height}: cold {statistics.median(cold):.1f}"
              f" s, warm {statistics.median(warm):.1f} s, extra {extra:.1f} s wall, "
              f"{extra_cpu:.1f} s CPU (median of {args.repeats}; {os.cpu_count()} CPUs, load "
              f"{os.getloadavg()[0]:.1f})")
        if args.profile:
            rows = json.loads((base / "profile.json").read_text())
            print(f"compile time {sum(t for _, t in rows):.1f} s in {len(rows)} functions; top:")
            for name, t in rows[:25]:
                print(f"  {t:6.2f} s  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
