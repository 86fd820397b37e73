"""Compile the back end's kernels in a helper process while the front end compiles its own.

A first run (cold numba cache) spends most of its extra time compiling. The front end
needs its kernels at the first frames, the window BA only at the first keyframes after
the initialisation. So when the cache is cold, :func:`start_backend_warmup` starts
``python -m flownorm_vo.backend.warmup_job CONFIG`` which runs the run's BA (optimisation,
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
from typing import Any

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
        _proc = subprocess.Popen([sys.executable, "-m", "flownorm_vo.backend.warmup_job", path],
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
