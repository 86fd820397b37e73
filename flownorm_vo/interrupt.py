"""Clean Ctrl-C: SIGINT sets a flag, the frame loop raises at a safe point.

Python's default SIGINT handler raises ``KeyboardInterrupt`` at whatever bytecode the main
thread runs next; when that is inside a numba dispatcher's boxing code or a thread hand-off
the exception surfaces as ``SystemError: CPUDispatcher(...) returned a result with an
exception set`` and the run ends as "failed". Inside :func:`deferred_interrupts` the first
SIGINT only records the request; :func:`checkpoint` (called between frames and between BA
iterations) raises ``KeyboardInterrupt`` there. A second SIGINT raises at once, for a user
who insists.

Test hooks: ``FLOWNORM_VO_TEST_SIGINT=POINT[:N]`` makes the N-th (default first) call of
:func:`sigint_test_point` with that point name send SIGINT to the own process (the ``kernel`` point
sends it from a helper thread while the main thread runs the kernel that follows).
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

_requested = threading.Event()
_active = False
_hook_counts: dict[str, int] = {}


def _handler(signum: int, frame: Any) -> None:
    if _requested.is_set():
        raise KeyboardInterrupt
    _requested.set()


@contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Within the block, SIGINT is turned into a request that :func:`checkpoint` raises.

    Does nothing outside the main thread (signal handlers can only be set there) or when
    a handler other than Python's default one is installed (an embedding application's).
    """
    global _active
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return
    _requested.clear()
    previous = signal.signal(signal.SIGINT, _handler)
    _active = True
    try:
        yield
        checkpoint()
    finally:
        _active = False
        signal.signal(signal.SIGINT, previous)
        _requested.clear()


def interrupt_requested() -> bool:
    """True once SIGINT arrived inside :func:`deferred_interrupts`."""
    return _requested.is_set()


def checkpoint() -> None:
    """Raise ``KeyboardInterrupt`` if SIGINT was requested (main thread only; no-op else)."""
    if _requested.is_set() and threading.current_thread() is threading.main_thread():
        raise KeyboardInterrupt


def sigint_test_point(point: str) -> None:
    """Ask for SIGINT at the call of ``point`` named by ``FLOWNORM_VO_TEST_SIGINT`` (tests).

    With ``FLOWNORM_VO_TEST_SIGINT_FILE`` set, the hook creates that file and carries on:
    the test process watching for it sends SIGINT from outside, as a terminal's Ctrl-C
    arrives, while this process is already in the code after the point. Without it the
    process signals itself (from a helper thread for the ``kernel`` point).
    """
    spec = os.environ.get("FLOWNORM_VO_TEST_SIGINT")
    if not spec:
        return
    name, _, nth = spec.partition(":")
    if name != point:
        return
    count = _hook_counts.get(point, 0) + 1
    _hook_counts[point] = count
    if count != (int(nth) if nth else 1):
        return
    marker = os.environ.get("FLOWNORM_VO_TEST_SIGINT_FILE")
    if marker:
        with open(marker, "w") as f:
            f.write(point)
    elif point == "kernel":
        threading.Thread(target=os.kill, args=(os.getpid(), signal.SIGINT), daemon=True).start()
    else:
        os.kill(os.getpid(), signal.SIGINT)


def caused_by_interrupt(exc: BaseException) -> bool:
    """True when ``exc`` is, or was raised while handling, a ``KeyboardInterrupt``.

    The safety net for a SIGINT that arrived outside :func:`deferred_interrupts`: Python
    reports it inside a C call as ``SystemError`` with the interrupt as its cause.
    """
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False
