"""The back-end warm-up job: ``python -m flownorm_vo.backend.warmup_job [CONFIG]``.

Runs the BA of CONFIG (optimisation, point and frame marginalisation) on a small synthetic
window so that numba compiles and caches its kernels; started by
:func:`flownorm_vo.backend.warmup.start_backend_warmup` when the cache is cold.
"""

from __future__ import annotations

import sys
from types import SimpleNamespace
from typing import Any

import numpy as np


def synthetic_window(n_frames: int = 4, n_per: int = 60, seed: int = 0
                     ) -> tuple[list[SimpleNamespace], np.ndarray]:
    """Keyframes (``system.Keyframe``-like) looking at a textured plane, and K (160×120)."""
    from flownorm_vo.frontend.pyramid import Pyramid
    from flownorm_vo.geometry.lie import se3_exp
    from flownorm_vo.state import ActivePoints

    w, h, z = 160, 120, 3.0
    K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    frames = []
    for f in range(n_frames):
        xi = np.zeros(6)
        if f:
            xi[:3] = rng.normal(0, 0.08, 3)
            xi[3:] = rng.normal(0, 0.02, 3)
        T = se3_exp(xi)
        d = np.stack([(x - K[0, 2]) / K[0, 0], (y - K[1, 2]) / K[1, 1], np.ones_like(x)], -1)
        dw = d @ T[:3, :3].T
        s = (z - T[2, 3]) / dw[..., 2]
        X, Y = T[0, 3] + s * dw[..., 0], T[1, 3] + s * dw[..., 1]
        img = (120 + 50 * np.sin(3.1 * X) * np.cos(2.7 * Y) + 30 * np.sin(9 * X - 6 * Y))
        u = rng.integers(20, w - 20, n_per).astype(np.float64)
        v = rng.integers(20, h - 20, n_per).astype(np.float64)
        dp = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
        idepth = (dp @ T[:3, :3].T)[:, 2] / (z - T[2, 3])
        frames.append(SimpleNamespace(frame_index=10 * f, T_world_cam=T, affine=np.zeros(2),
                                      pyramid=Pyramid(img.astype(np.float32), K),
                                      active=ActivePoints(u, v, idepth)))
    return frames, K


def exercise_backend(cfg: Any) -> None:
    """Run the BA of ``cfg`` on a synthetic window: optimise, marginalise points and a frame."""
    from flownorm_vo.backend.optimizer import WindowBA

    frames, K = synthetic_window()
    ba = WindowBA(cfg, K)
    ba.optimize(frames)
    m = cfg.mapping
    if m.ba_marginalize and m.ba_marginalize_points:
        mask = np.zeros(len(frames[0].active), bool)
        mask[:10] = True
        ba.marginalize_points(frames, {frames[0].frame_index: mask})
    if m.ba_marginalize:
        ba.marginalize_frame(frames, frames[1], fej=m.ba_fej)
        ba.optimize([f for f in frames if f is not frames[1]])


def main(argv: list[str]) -> int:
    """Compile the BA kernels of CONFIG (default configuration without one)."""
    from flownorm_vo.config import load_config
    from flownorm_vo.jit_cache import reduce_compile_costs

    reduce_compile_costs()
    exercise_backend(load_config(argv[0] if argv else None))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
