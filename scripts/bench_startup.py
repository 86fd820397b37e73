"""Numba compile cache: how long a fresh process needs until its first tracked frame.

    python scripts/bench_startup.py

Runs the same child process twice: import, build two pyramids, set a reference, track
once. The first child may compile (cold cache); the second must load every kernel from
the on-disk cache (``cache=True``) — the target is under 3 s to the first track.
"""

from __future__ import annotations

import subprocess
import sys
import time

CHILD = r"""
import time
t0 = time.perf_counter()
import numpy as np
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.frontend.tracker import CoarseTracker
rng = np.random.default_rng(0)
img = (rng.random((480, 640)) * 255).astype(np.float32)
import cv2
img = cv2.GaussianBlur(img, (0, 0), 3)
K = np.array([[480.0, 0, 319.5], [0, 480.0, 239.5], [0, 0, 1]])
host, target = Pyramid(img, K), Pyramid(img, K)
ys, xs = np.mgrid[8:472:12, 8:632:12]
tr = CoarseTracker()
tr.set_reference(host, xs.ravel().astype(float), ys.ravel().astype(float), np.ones(xs.size))
res = tr.track(target, [(np.eye(4), (0.0, 0.0))])
print(f"{time.perf_counter() - t0:.3f} {res.success}")
"""


def main() -> None:
    for label in ("first process", "second process"):
        t0 = time.perf_counter()
        out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True,
                             check=True)
        inner, ok = out.stdout.split()
        print(f"{label}: {time.perf_counter() - t0:.2f} s wall, {float(inner):.2f} s from "
              f"start of imports to the first track (success={ok})")


if __name__ == "__main__":
    main()
