"""Benchmark of CoarseTracker.track(): numba kernels vs their numpy twins.

A 640×480 textured plane (smoothed noise), ~2000 reference points (one per 12×12 block at the
largest gradient, then projected and dilated per level as DSO's makeCoarseDepthL0), 4 levels,
one trial pose (identity) against a target moved by a typical frame-to-frame motion. Prints
the median ms per ``track()`` after JIT warm-up for both backends and their ratio.

    python scripts/bench_tracker.py [--repeats 30] [--numpy-repeats 5] [--flow]
"""

from __future__ import annotations

import argparse
import statistics
import time

import cv2
import numpy as np

from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.frontend.tracker import CoarseTracker
from flownorm_vo.geometry.lie import se3_exp, se3_inverse

K = np.array([[400.0, 0.0, 319.5], [0.0, 400.0, 239.5], [0.0, 0.0, 1.0]])
PLANE_N = np.array([0.0, -0.2, 1.0]) / np.linalg.norm([0.0, -0.2, 1.0])
PLANE_D = 2.0


def texture(w: int, h: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w))
    for sigma, amp in ((2.0, 0.6), (5.0, 1.0), (12.0, 1.4)):
        n = cv2.GaussianBlur(rng.standard_normal((h, w)), (0, 0), sigma)
        img += amp * n / n.std()
    return np.clip(128.0 + 30.0 * img, 0, 255).astype(np.float32)


def warp_plane(host: np.ndarray, T_target_host: np.ndarray) -> np.ndarray:
    h, w = host.shape
    T_ht = se3_inverse(T_target_host)
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
    rh = rays @ T_ht[:3, :3].T
    lam = (PLANE_D - PLANE_N @ T_ht[:3, 3]) / (rh @ PLANE_N)
    X = lam[..., None] * rh + T_ht[:3, 3]
    mx = (K[0, 0] * X[..., 0] / X[..., 2] + K[0, 2]).astype(np.float32)
    my = (K[1, 1] * X[..., 1] / X[..., 2] + K[1, 2]).astype(np.float32)
    return cv2.remap(host, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def select_points(grad_sq: np.ndarray, block: int = 12, margin: int = 8):
    h, w = grad_sq.shape
    us, vs = [], []
    for y0 in range(margin, h - margin - block + 1, block):
        for x0 in range(margin, w - margin - block + 1, block):
            k = int(np.argmax(grad_sq[y0:y0 + block, x0:x0 + block]))
            us.append(x0 + k % block)
            vs.append(y0 + k // block)
    return np.array(us, float), np.array(vs, float)


class PlaneFlow:
    """Ground-truth flow positions (σ = 1 px at level 0), to time the FlowNorm path."""

    def __init__(self, T: np.ndarray) -> None:
        self.T = T

    def positions_at_level(self, u, v, level, image_size):
        s = 0.5**level
        u0, v0 = (u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5
        rays = np.stack([(u0 - K[0, 2]) / K[0, 0], (v0 - K[1, 2]) / K[1, 1], np.ones_like(u0)])
        idp = PLANE_N @ rays / PLANE_D
        q = self.T[:3, :3] @ rays + self.T[:3, 3:4] * idp
        pu, pv = K[0, 0] * q[0] / q[2] + K[0, 2], K[1, 1] * q[1] / q[2] + K[1, 2]
        return (pu + 0.5) * s - 0.5, (pv + 0.5) * s - 0.5

    def sigma_at_level(self, level, image_size):
        return 0.5**level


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
    target_img = warp_plane(host, T)
    t0 = time.perf_counter()
    P = Pyramid(host, K)
    t_pyr_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    Q = Pyramid(target_img, K)
    t_pyr = 1e3 * (time.perf_counter() - t0)
    u, v = select_points(P.grad_sq[0])
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)])
    idepth = PLANE_N @ rays / PLANE_D
    flow = PlaneFlow(T) if args.flow else None

    results = {}
    for backend, reps in (("numba", args.repeats), ("numpy", args.numpy_repeats)):
        tr = CoarseTracker(backend=backend)
        tr.set_reference(P, u, v, idepth)
        t0 = time.perf_counter()
        res = tr.track(Q, [(np.eye(4), (0.0, 0.0))], flow=flow)  # JIT warm-up (numba)
        warm = time.perf_counter() - t0
        times = time_track(tr, Q, reps, flow)
        results[backend] = statistics.median(times)
        print(f"{backend:5s}: median {results[backend]:8.2f} ms/track  (min {min(times):.2f}, "
              f"max {max(times):.2f}, n={reps}; first call {warm:.2f} s)")
    print(f"input points {len(u)}, per-level points {[len(p) for p in tr.points]}, "
          f"iterations per level {res.iterations}, rmse {np.round(res.rmse, 3).tolist()}")
    print(f"pyramid build {t_pyr:.2f} ms (first call incl. JIT/cache load {t_pyr_first:.2f} s)")
    print(f"speed-up numba vs numpy twins: {results['numpy'] / results['numba']:.1f}x")


if __name__ == "__main__":
    main()
