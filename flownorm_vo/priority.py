"""Thread scheduling: the mapping thread yields the CPU to the tracking thread, and the BA
uses numba's threads only while a core is spare.

On a loaded machine the tracking and mapping threads share a core; with equal priority the
scheduler splits it evenly, so a frame that arrives during a 150 ms bundle adjustment is
tracked at half speed. Linux schedules threads individually (each has its own nice value,
addressed by its native id), so the mapping thread lowers its own priority and the
scheduler then runs the tracker first whenever both are ready. Elsewhere ``setpriority``
on a thread id would change the whole process, so nothing is done.
"""

from __future__ import annotations

import logging
import os
import sys
import threading

log = logging.getLogger(__name__)


def lower_thread_priority(steps: int) -> bool:
    """Raise the calling thread's nice value by ``steps`` (Linux only; 0: nothing).

    Returns True when the priority was changed. Raising one's own nice value needs no
    privileges; a failure is logged, never raised (the run goes on at equal priority).
    """
    if steps <= 0 or not sys.platform.startswith("linux"):
        return False
    tid = threading.get_native_id()
    try:
        now = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, min(19, now + steps))
    except OSError as exc:
        log.debug("could not lower the priority of thread %d: %s", tid, exc)
        return False
    return True


def spare_core() -> bool:
    """True when a usable core is idle right now, besides the calling thread: the count of
    runnable threads the kernel reports (``/proc/loadavg``, the caller included) is below
    the number of usable cores. Elsewhere the 1-minute load average stands in (this
    process's thread counted as one). The window BA then spreads its linearisation over
    numba's threads; on a busy machine those threads would wait for cores (mapping 112
    against 63 ms per frame with two sweep workers beside it, docs/results.md). Whatever
    it answers, the BA's result is the same (docs/backend.md)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    if cores < 2:
        return False
    try:
        with open("/proc/loadavg") as f:
            running = int(f.read().split()[3].split("/")[0])
        return running <= cores - 1
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.getloadavg()[0] - 1.0 <= cores - 1.5
    except (AttributeError, OSError):
        return False
