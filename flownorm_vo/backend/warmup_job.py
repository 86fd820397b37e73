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
    """Keyframes looking at a textured plane (:func:`flownorm_vo.synth.plane.plane_keyframes`,
    the back-end tests' scene), and K (160×120)."""
    from flownorm_vo.synth.plane import plane_keyframes

    K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])
    return plane_keyframes(np.random.default_rng(seed), K, 160, 120, n_frames, n_per), K


def exercise_backend(cfg: Any) -> None:
    """Run the BA of ``cfg`` on a synthetic window: optimise, marginalise points and a frame."""
    from flownorm_vo.backend.optimizer import WindowBA

    frames, K = synthetic_window()
    ba = WindowBA(cfg.mapping, K)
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
