"""Compile the back end's kernels in a helper process while the front end compiles its own.

A first run (cold numba cache) spends most of its extra time compiling. The front end
needs its kernels at the first frames, the window BA only at the first keyframes after
the initialisation. So when the cache is cold, :func:`start_backend_warmup` starts
``python -m flownorm_vo.backend.warmup CONFIG`` which runs the run's BA (optimisation,
point and frame marginalisation) on a small synthetic window, and so compiles and caches
those kernels on the second core; :class:`~flownorm_vo.backend.optimizer.WindowBA` waits
for it (:func:`wait_for_backend_warmup`) before its first use and then loads them from
the cache instead of compiling them again. Warm cache: nothing starts. A helper that fails
only costs its time: the run compiles what is missing itself.
"""

from __future__ import annotations

import atexit
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

_proc: subprocess.Popen[bytes] | None = None
_config_file: str | None = None
WAIT_LIMIT_S = 600.0


def backend_cache_is_cold() -> bool:
    """True when ``linearize_window`` has no compiled version on disk (the BA's largest
    kernel: a cold cache compiles it first)."""
    try:
        from flownorm_vo.backend.linearize import linearize_window

        # numba's FunctionCache of a cache=True dispatcher, and its index file
        index = Path(linearize_window._cache._cache_file._index_path)
    except (ImportError, AttributeError):
        return False
    return not index.is_file()


def start_backend_warmup(cfg: Any) -> bool:
    """Start the helper process if the cache is cold and none runs; True if started."""
    global _proc, _config_file
    if _proc is not None or os.environ.get("FLOWNORM_VO_NO_WARMUP") or not backend_cache_is_cold():
        return False
    from flownorm_vo.config import dump_config

    fd, path = tempfile.mkstemp(prefix="flownorm-vo-warmup-", suffix=".yaml")
    os.close(fd)
    dump_config(cfg, path)
    _config_file = path
    try:
        _proc = subprocess.Popen([sys.executable, "-m", "flownorm_vo.backend.warmup", path],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except OSError as exc:
        log.debug("backend warm-up not started: %s", exc)
        return False
    atexit.register(_stop)
    return True


def wait_for_backend_warmup(timeout_s: float = WAIT_LIMIT_S) -> None:
    """Block until the helper finished (compiled what the BA needs); no-op without one."""
    global _proc
    if _proc is None:
        return
    from flownorm_vo.interrupt import checkpoint

    deadline = time.monotonic() + timeout_s
    try:
        while _proc.poll() is None and time.monotonic() < deadline:
            checkpoint()  # Ctrl-C while waiting: stop (the helper is killed on the way out)
            time.sleep(0.05)
    finally:
        _stop()


def _stop() -> None:
    global _proc
    if _proc is not None and _proc.poll() is None:
        _proc.kill()
    _proc = None
    _cleanup_config()


def _cleanup_config() -> None:
    global _config_file
    if _config_file is not None:
        Path(_config_file).unlink(missing_ok=True)
        _config_file = None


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
    """``python -m flownorm_vo.backend.warmup CONFIG``: compile the BA kernels of CONFIG."""
    from flownorm_vo.config import load_config
    from flownorm_vo.jit_cache import reduce_compile_costs

    reduce_compile_costs()
    exercise_backend(load_config(argv[0] if argv else None))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
