"""Benchmark of CoarseTracker.track(): numba kernels vs their numpy twins.

A 640×480 textured plane (smoothed noise), ~2000 reference points (one per 12×12 block at the
largest gradient, then projected and dilated per level as DSO's makeCoarseDepthL0), 4 levels,
one trial pose (identity) against a target moved by a typical frame-to-frame motion. Prints
the median ms per ``track()`` after JIT warm-up for both implementations and their ratio.

    python scripts/bench_tracker.py [--repeats 30] [--numpy-repeats 5] [--flow]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.frontend.tracker import CoarseTracker
from flownorm_vo.geometry.lie import se3_exp
from flownorm_vo.synth.plane import K640 as K
from flownorm_vo.synth.plane import OracleFlow, plane_idepth, select_points, texture, warp_plane

PLANE_N = np.array([0.0, -0.2, 1.0]) / np.linalg.norm([0.0, -0.2, 1.0])
PLANE_D = 2.0


def time_track(tracker: CoarseTracker, target: Pyramid, repeats: int, flow) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = tracker.track(target, [(np.eye(4), (0.0, 0.0))], flow=flow)
        out.append(1e3 * (time.perf_counter() - t0))
        assert res.success
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--numpy-repeats", type=int, default=5)
    ap.add_argument("--flow", action="store_true", help="time the FlowNorm path (oracle flow)")
    args = ap.parse_args()

    host = texture(640, 480, 0)
    T = se3_exp(np.array([0.03, 0.01, -0.02, *np.deg2rad([0.5, -1.0, 0.3])]))
    target_img = warp_plane(host, K, PLANE_N, PLANE_D, T)
    t0 = time.perf_counter()
    P = Pyramid(host, K)
    t_pyr_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    Q = Pyramid(target_img, K)
    t_pyr = 1e3 * (time.perf_counter() - t0)
    u, v = select_points(P.grad_sq[0])
    idepth = plane_idepth(K, PLANE_N, PLANE_D, u, v)
    flow = OracleFlow(K, PLANE_N, PLANE_D, T, sigma=1.0) if args.flow else None

    results = {}
    for impl, reps in (("numba", args.repeats), ("numpy", args.numpy_repeats)):
        tr = CoarseTracker(impl=impl)
        tr.set_reference(P, u, v, idepth)
        t0 = time.perf_counter()
        res = tr.track(Q, [(np.eye(4), (0.0, 0.0))], flow=flow)  # JIT warm-up (numba)
        warm = time.perf_counter() - t0
        times = time_track(tr, Q, reps, flow)
        results[impl] = statistics.median(times)
        print(f"{impl:5s}: median {results[impl]:8.2f} ms/track  (min {min(times):.2f}, "
              f"max {max(times):.2f}, n={reps}; first call {warm:.2f} s)")
    print(f"input points {len(u)}, per-level points {[len(p) for p in tr.points]}, "
          f"iterations per level {res.iterations}, rmse {np.round(res.rmse, 3).tolist()}")
    print(f"pyramid build {t_pyr:.2f} ms (first call incl. JIT/cache load {t_pyr_first:.2f} s)")
    print(f"speed-up numba vs numpy twins: {results['numpy'] / results['numba']:.1f}x")


if __name__ == "__main__":
    main()
