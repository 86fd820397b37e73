"""Where numba's compile cache lives, and the message a first run shows while it compiles.

The kernels are ``cache=True``: a run compiles each on first use and later processes load
it from disk. numba writes the cache beside the sources (``__pycache__``); for an install
whose package folder is not writable (a system or read-only site-packages),
:func:`configure_cache_dir` points ``NUMBA_CACHE_DIR`` at a per-user folder
(``$XDG_CACHE_HOME/flownorm-vo/numba``, default ``~/.cache/flownorm-vo/numba``) so the
cache still persists. :func:`reduce_compile_costs` drops the most expensive part of a
cold compile that buys nothing (see there). Standard library only at import: it must run
before numba is imported.
"""

from __future__ import annotations

import os
import sys
import tempfile
import threading
import time
from collections.abc import MutableMapping
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent


def user_cache_dir(environ: MutableMapping[str, str] = os.environ) -> Path:
    """The per-user numba cache folder of flownorm-vo."""
    base = environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "flownorm-vo" / "numba"


def package_writable(package_dir: Path = PACKAGE_DIR) -> bool:
    """Whether numba can write ``__pycache__`` beside the sources (tries a file there)."""
    cache = package_dir / "__pycache__"
    try:
        cache.mkdir(exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=cache, prefix=".write-test-"):
            pass
    except OSError:
        return False
    return True


def configure_cache_dir(environ: MutableMapping[str, str] = os.environ,
                        package_dir: Path = PACKAGE_DIR) -> str | None:
    """Set ``NUMBA_CACHE_DIR`` to the per-user folder when the package folder is read-only.

    A ``NUMBA_CACHE_DIR`` the user set is kept. Returns the cache folder in use, None for
    numba's default (beside the sources). Call before numba is imported.
    """
    if environ.get("NUMBA_CACHE_DIR"):
        return environ["NUMBA_CACHE_DIR"]
    if package_writable(package_dir):
        return None
    folder = user_cache_dir(environ)
    folder.mkdir(parents=True, exist_ok=True)
    environ["NUMBA_CACHE_DIR"] = str(folder)
    return str(folder)


class CompileNotice:
    """Prints one line when numba starts compiling (a cold cache) and, at :meth:`close`,
    how long compiling took; silent when every kernel comes from the cache."""

    def __init__(self, stream: object = None) -> None:
        self.stream = stream
        self.seconds = 0.0
        self.count = 0
        self._depth = 0
        self._t0 = 0.0
        self._lock = threading.Lock()
        self._listener: object = None

    def install(self) -> CompileNotice:
        import numba.core.event as ev

        notice = self

        class _Listener(ev.Listener):
            def on_start(self, event: ev.Event) -> None:
                notice._start()

            def on_end(self, event: ev.Event) -> None:
                notice._end()

        self._listener = _Listener()
        ev.register("numba:compile", self._listener)  # type: ignore[arg-type]
        return self

    def _write(self, text: str) -> None:
        stream = self.stream or sys.stderr
        try:
            from tqdm import tqdm

            tqdm.write(text, file=stream)  # above a progress bar, if one is drawn
        except ImportError:
            print(text, file=stream, flush=True)

    def _start(self) -> None:
        with self._lock:
            if self._depth == 0:
                if self.count == 0:
                    folder = os.environ.get("NUMBA_CACHE_DIR")
                    where = f"to {folder}" if folder else "beside the package sources"
                    self._write("flownorm-vo: compiling the numba kernels on first use (once; "
                                f"the cache goes {where}) ...")
                self._t0 = time.perf_counter()
                self.count += 1
            self._depth += 1

    def _end(self) -> None:
        with self._lock:
            self._depth -= 1
            if self._depth == 0:
                self.seconds += time.perf_counter() - self._t0

    def close(self, report: bool = True) -> None:
        """Unregister; with ``report``, say how long compiling took if anything compiled
        (a failed command leaves its one-line error the last line)."""
        if self._listener is not None:
            import numba.core.event as ev

            ev.unregister("numba:compile", self._listener)  # type: ignore[arg-type]
            self._listener = None
        if report and self.count:
            self._write(f"flownorm-vo: compiled {self.count} kernels in {self.seconds:.0f} s "
                        "(later runs load them from the cache)")


_patched = False


def reduce_compile_costs() -> bool:
    """Make numba's slice-assignment shape error cheap to compile (idempotent).

    Every kernel that assigns an array into a slice (``a[i, :3] = v``) makes numba compile
    its CPU error path for a shape mismatch, an f-string with ``str.join`` over the shapes:
    the unicode machinery it pulls in cost ~10 s of a cold compile per process (measured
    11.0 s → 0.9 s for one such function on the loaded 2-core machine). The generic-target
    version raises the same ValueError with a fixed message
    ("cannot assign slice from input of different size"). Must run before the first
    compile; returns False (and changes nothing) if numba's internals differ.
    """
    global _patched
    if _patched:
        return True
    try:
        from numba.core.registry import cpu_target
        from numba.np import arrayobj

        ctx = cpu_target.typing_context
        ctx.refresh()
        fnty = ctx.resolve_value_type(arrayobj.raise_with_shape_context)
        for template in fnty.templates:
            func = getattr(template, "_overload_func", None)
            if getattr(func, "__name__", "") == "ol_raise_with_shape_context_cpu":
                template._overload_func = staticmethod(
                    arrayobj.ol_raise_with_shape_context_generic)
                _patched = True
    except Exception:  # an optimisation only: never break a run
        return False
    return _patched
