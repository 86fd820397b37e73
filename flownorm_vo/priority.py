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


def spare_core(own_threads: float = 1.0) -> bool:
    """True when the machine's 1-minute load, less this process's ``own_threads`` busy
    thread(s), leaves at least one of the usable cores idle (Unix load averages;
    elsewhere False). The window BA then spreads its linearisation over numba's threads;
    on a busy machine those threads would wait for cores (mapping 112 against 63 ms per
    frame with two sweep workers beside it, docs/results.md)."""
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        return False
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    return cores >= 2 and load - own_threads <= cores - 1.5
