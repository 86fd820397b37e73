"""Caller-side cost of the rerun sink: how much a frame slows down when it is watched.

Simulates a tracking loop with a fixed amount of numpy work per frame (calibrated to
about ``--frame-ms``) and feeds a RerunSink with a 640×480 image, tracked points,
a full-resolution flow field and FlowNorm factors, as the VO would. Reports, each as a
median over the frames:

* ``on_frame``: time spent inside the sink callback on the tracking thread;
* ``frame overhead``: frame time with the sink minus frame time without it (includes
  CPU and GIL contention from the logging thread);
* what the logging thread managed (frames logged / dropped).

Target: on_frame ≤ 5 ms (10 % of a 50 ms frame).

    python scripts/bench_viewer.py --frames 100 --mode save --out /tmp/bench.rrd
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from flownorm_vo.output.base import FrameResult, KeyframeRecord
from flownorm_vo.output.viewer import RerunSink

W, H = 640, 480
K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def _work(buf: np.ndarray, reps: int) -> float:
    """Fixed numpy work standing in for tracking (releases the GIL like the kernels do)."""
    acc = 0.0
    for _ in range(reps):
        np.multiply(buf, 1.0001, out=buf)
        np.add(buf, 0.5, out=buf)
        acc += float(buf[0])
    return acc


def _calibrate(buf: np.ndarray, frame_ms: float) -> int:
    t = time.perf_counter()
    _work(buf, 20)
    per_rep = (time.perf_counter() - t) / 20
    return max(1, int(frame_ms * 1e-3 / per_rep))


def _frames(n: int, rng: np.random.Generator) -> list[FrameResult]:
    out = []
    for i in range(n):
        T = np.eye(4)
        T[:3, 3] = [0.01 * i, 0.0, 0.002 * i]
        extra = {
            "image": rng.uniform(0, 255, (H, W)).astype(np.float32),
            "points_uv": rng.uniform(0, [W - 1, H - 1], (2000, 2)),
            "residuals": rng.normal(0, 8, 2000),
            "flow": rng.normal(0, 3, (H, W, 2)).astype(np.float32),
            "flownorm_factors": rng.uniform(0, 1, 2000),
            "flownorm_uv": rng.uniform(0, [W - 1, H - 1], (2000, 2)),
        }
        out.append(FrameResult(i, 0.05 * i, T, "tracked", rmse=5.0, inlier_ratio=0.9,
                               timings_ms={"total": 50.0, "flow": 20.0}, extra=extra))
    return out


def _loop(frames: list[FrameResult], buf: np.ndarray, reps: int,
          sink: RerunSink | None) -> tuple[np.ndarray, np.ndarray]:
    frame_ms, call_ms = [], []
    for i, fr in enumerate(frames):
        t0 = time.perf_counter()
        _work(buf, reps)
        t1 = time.perf_counter()
        if sink is not None:
            sink.on_frame(fr)
            if i % 5 == 4:
                kfs = [KeyframeRecord(j, 0.05 * j, fr.T_world_cam) for j in range(i - 4, i + 1)]
                sink.on_keyframes(kfs, np.random.default_rng(i).normal(0, 1, (2000, 3)))
        t2 = time.perf_counter()
        frame_ms.append((t2 - t0) * 1e3)
        call_ms.append((t2 - t1) * 1e3)
    return np.array(frame_ms), np.array(call_ms)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--frame-ms", type=float, default=50.0, help="simulated tracking time")
    ap.add_argument("--mode", default="save", choices=["save", "connect", "spawn", "serve"])
    ap.add_argument("--out", default=None, help=".rrd path for --mode save (default: temp)")
    ap.add_argument("--queue", type=int, default=8)
    args = ap.parse_args()

    rng = np.random.default_rng(0)
    frames = _frames(args.frames, rng)
    buf = np.ones(1 << 20)
    reps = _calibrate(buf, args.frame_ms)

    base_ms, _ = _loop(frames, buf, reps, None)
    with tempfile.TemporaryDirectory() as tmp:
        target = args.out or str(Path(tmp) / "bench.rrd")
        sink = RerunSink(args.mode, target if args.mode == "save" else None,
                         queue_size=args.queue)
        sink.on_start({"K": K, "width": W, "height": H})
        # warm-up (imports, JPEG encoder, first chunks) is not part of the steady state
        _loop(frames[:5], buf, reps, sink)
        time.sleep(1.0)
        frame_ms, call_ms = _loop(frames, buf, reps, sink)
        t = time.perf_counter()
        sink.close("finished")
        close_s = time.perf_counter() - t
        size = Path(target).stat().st_size if args.mode == "save" else 0

    print(f"baseline frame      median {np.median(base_ms):6.2f} ms")
    print(f"watched frame       median {np.median(frame_ms):6.2f} ms")
    print(f"frame overhead      median {np.median(frame_ms) - np.median(base_ms):6.2f} ms")
    print(f"on_frame(+kf) call  median {np.median(call_ms):6.3f} ms  "
          f"p90 {np.percentile(call_ms, 90):6.3f}  max {call_ms.max():6.3f}")
    s = sink.stats
    print(f"frames: {s.frames_received} received, {s.frames_logged} logged, "
          f"{s.frames_dropped} dropped, {s.errors} errors; close {close_s:.2f} s"
          + (f"; rrd {size / 1e6:.1f} MB" if size else ""))
    ok = np.median(call_ms) <= 0.1 * args.frame_ms
    print(f"target on_frame <= {0.1 * args.frame_ms:.1f} ms: {'OK' if ok else 'MISSED'}")


if __name__ == "__main__":
    main()
