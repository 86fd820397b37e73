"""Real-time mode's mapping thread: it lowers its own scheduling priority (Linux), never the
caller's, and its bundle adjustment stays on one core."""

from __future__ import annotations

import os
import pathlib
import sys
import threading

import pytest

from flownorm_vo import priority
from flownorm_vo.backend.mapper import MappingThread
from flownorm_vo.priority import lower_thread_priority

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="per-thread nice values are Linux's")


def _nice_of_this_thread() -> int:
    return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


@linux_only
def test_lowers_only_the_calling_thread() -> None:
    main_before = _nice_of_this_thread()
    seen: dict[str, int | bool] = {}

    def body() -> None:
        before = _nice_of_this_thread()
        seen["changed"] = lower_thread_priority(5)
        seen["delta"] = _nice_of_this_thread() - before

    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert seen["changed"] is True
    assert seen["delta"] == min(5, 19 - main_before)
    assert _nice_of_this_thread() == main_before
    assert lower_thread_priority(0) is False


@linux_only
def test_mapping_thread_runs_its_jobs_at_the_lower_priority() -> None:
    main_nice = _nice_of_this_thread()
    nices: list[int] = []
    mt = MappingThread(lambda job: nices.append(_nice_of_this_thread()), nice=7)
    mt.put(object())  # any job: the handler only records its thread's nice value
    mt.drain()
    assert mt.close() is None
    assert nices == [min(19, main_nice + 7)]
    plain: list[int] = []
    mt = MappingThread(lambda job: plain.append(_nice_of_this_thread()))
    mt.put(object())
    mt.drain()
    mt.close()
    assert plain == [main_nice]


def test_the_parallel_ba_is_kept_to_deterministic_mode() -> None:
    import numpy as np

    from flownorm_vo.config import load_config
    from flownorm_vo.system import System

    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    for mode, expected in (("deterministic", True), ("realtime", False)):
        cfg = load_config(None, ["method=dso", f"system.mode={mode}",
                                 "mapping.ba_parallel=true"])
        system = System(cfg, K, 160, 120)
        try:
            assert system.mapper.cfg.ba_parallel is expected
            assert cfg.mapping.ba_parallel is True  # the run's config itself is untouched
        finally:
            system.finish()


@pytest.mark.parametrize(("running", "cores", "spare"), [
    (1, 2, True),    # only the caller runs: the second core is idle
    (2, 2, False),   # one more runnable thread: both cores busy
    (3, 4, True),
    (4, 4, False),
    (1, 1, False),   # one core: nothing to spread over
])
def test_spare_core_counts_runnable_threads_against_cores(
        running: int, cores: int, spare: bool, monkeypatch: pytest.MonkeyPatch,
        tmp_path: pathlib.Path) -> None:
    fake = tmp_path / "loadavg"
    fake.write_text(f"0.50 0.40 0.30 {running}/321 4242\n")
    real_open = open
    monkeypatch.setattr("builtins.open",
                        lambda f, *a, **k: real_open(fake if f == "/proc/loadavg" else f, *a, **k))
    monkeypatch.setattr(priority.os, "sched_getaffinity", lambda pid: set(range(cores)))
    assert priority.spare_core() is spare


@pytest.mark.parametrize(("load", "spare"), [(1.2, True), (2.2, False)])
def test_spare_core_falls_back_to_the_load_average(load: float, spare: bool,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    def no_proc(f: str, *a: object, **k: object) -> None:
        raise OSError("no /proc here")

    monkeypatch.setattr("builtins.open", no_proc)
    monkeypatch.setattr(priority.os, "getloadavg", lambda: (load, load, load))
    monkeypatch.setattr(priority.os, "sched_getaffinity", lambda pid: {0, 1})
    assert priority.spare_core() is spare
