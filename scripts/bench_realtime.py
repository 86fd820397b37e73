"""Camera-rate playback against the issue's targets: drops, latency, ATE, losses.

    python scripts/bench_realtime.py SEQUENCE [--methods flownorm dso] [--speed 1]
                                     [--busy] [--runs 1] [--set key=value ...]

For each method: one deterministic run (speed 0, the reference ATE), then ``--runs``
realtime runs at ``system.playback_speed=--speed``; prints frames dropped, tracking latency
p50/p95/max, ATE, losses, the degradation levels used and where the time goes (per-frame
stage means of the tracking thread, mapping-thread means), then the targets of issue 16:
no loss, ATE ≤ max(2× deterministic, deterministic + 0.1 %), dropped ≤ 10 %, p95 ≤ 33 ms.
``--busy`` keeps one Python process spinning during the realtime runs (the issue's load).
The machine load (``os.getloadavg``) is printed before every run: quote it with the numbers.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import tempfile
from pathlib import Path
from typing import Any

from flownorm_vo.config import load_config
from flownorm_vo.run import run_sequence


def _spin() -> None:
    while True:
        pass


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load {one:.2f} {five:.2f} {fifteen:.2f}"


def _run(seq: Path, out: Path, method: str, mode: str, speed: float,
         overrides: list[str]) -> dict[str, Any]:
    cfg = load_config(None, [f"method={method}", f"system.mode={mode}",
                             f"system.playback_speed={speed}", *overrides])
    print(f"  {mode} speed {speed} ({_load()})", flush=True)
    return run_sequence(seq, cfg, out, progress=False)


def _line(s: dict[str, Any]) -> str:
    lat = s["latency_ms"]
    ate = s.get("metrics", {}).get("ate_percent", float("nan"))
    n = s["frames"] + s["frames_dropped"]
    deg = s.get("degradation", {}).get("frames_at_level")
    return (f"frames {s['frames']}/{n}, dropped {s['frames_dropped']} "
            f"({100 * s['frames_dropped'] / max(n, 1):.1f} %), latency p50/p95/max "
            f"{lat['p50']:.1f}/{lat['p95']:.1f}/{lat['max']:.1f} ms, ATE {ate:.3f} %, "
            f"losses {s['losses']}, keyframes {s['keyframes']}, flow late {s['flow_late']}, "
            f"degradation levels {deg}")


def _profile(s: dict[str, Any]) -> str:
    t = " ".join(f"{k} {v:.1f}" for k, v in s["timing_ms_per_frame"].items())
    m = " ".join(f"{k} {v['mean']:.0f} (n {v['n']})" for k, v in s.get("mapping_ms", {}).items())
    return f"    tracking thread ms/frame: {t}\n    mapping ms: {m}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequence", type=Path)
    ap.add_argument("--methods", nargs="+", default=["flownorm", "dso"])
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--busy", action="store_true", help="spin one process during realtime runs")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_realtime_"))
    for method in args.methods:
        print(f"\n{method}")
        det = _run(args.sequence, out / f"{method}_det", method, "deterministic", 0.0,
                   args.overrides)
        det_ate = det.get("metrics", {}).get("ate_percent", float("nan"))
        print(f"  deterministic: {_line(det)}")
        print(_profile(det))
        for r in range(args.runs):
            busy = mp.Process(target=_spin, daemon=True) if args.busy else None
            if busy is not None:
                busy.start()
            try:
                s = _run(args.sequence, out / f"{method}_rt{r}", method, "realtime",
                         args.speed, args.overrides)
            finally:
                if busy is not None:
                    busy.terminate()
                    busy.join()
            print(f"  realtime run {r}: {_line(s)}")
            print(_profile(s))
            n = s["frames"] + s["frames_dropped"]
            ate = s.get("metrics", {}).get("ate_percent", float("nan"))
            checks = {
                "no loss": s["losses"] == 0,
                f"ATE <= {max(2 * det_ate, det_ate + 0.1):.3f} %":
                    ate <= max(2 * det_ate, det_ate + 0.1),
                "dropped <= 10 %": s["frames_dropped"] <= 0.1 * n,
                "p95 latency <= 33 ms": s["latency_ms"]["p95"] <= 33.0,
            }
            print("    targets: " + ", ".join(f"{k}: {'yes' if v else 'NO'}"
                                              for k, v in checks.items()))
    print(f"\nrun folders in {out} ({_load()})")


if __name__ == "__main__":
    main()
