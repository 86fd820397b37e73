"""Graceful degradation: the shedding level, and each step acting in the frame loop.

The level rules are tested on :class:`LoadShedder` alone; every step is then forced on a
:class:`System` run over the rendered sequence and its effect checked against a run that
sheds nothing (a spy on the work the step should skip). The realtime runs show tracking
going on while a slow mapper or a slow flow source falls behind, with bounded queues.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flownorm_vo.backend.mapper import Mapper
from flownorm_vo.config import load_config
from flownorm_vo.datasets import DatasetOptions, open_dataset
from flownorm_vo.degrade import SHED_STEPS, LoadShedder, apply
from flownorm_vo.errors import ConfigError
from flownorm_vo.flow.base import FlowField
from flownorm_vo.run import make_flow_source
from flownorm_vo.system import System


def test_level_rises_over_budget_and_falls_after_calm_frames() -> None:
    sh = LoadShedder(budget_ms=30.0, recover_frames=3)
    assert sh.shed == frozenset()
    sh.update(45.0)
    assert sh.shed == {"viewer"}
    sh.update(31.0)
    assert sh.shed == {"viewer", "immature_tracing"}
    for _ in range(10):
        sh.update(100.0)
    assert sh.level == len(SHED_STEPS) and sh.shed == set(SHED_STEPS)  # capped
    sh.update(20.0)
    sh.update(29.0)
    sh.update(31.0)  # over again: the calm streak starts anew
    sh.update(10.0)
    sh.update(10.0)
    assert sh.level == len(SHED_STEPS)
    sh.update(10.0)  # third frame in a row within the budget: one step back
    assert sh.level == len(SHED_STEPS) - 1 and "flow" not in sh.shed
    sh.update(12.0)
    assert sum(sh.report()["frames_at_level"]) == 19


def test_a_frame_k_budgets_late_sheds_k_steps() -> None:
    sh = LoadShedder(budget_ms=30.0, recover_frames=3)
    sh.update(95.0)  # 3.2 budgets late: three steps at once
    assert sh.level == 3
    sh.update(40.0)  # 1.3 budgets: one more
    assert sh.level == 4
    sh.update(1000.0)
    assert sh.level == len(SHED_STEPS)
    unset = LoadShedder(budget_ms=0.0)  # no frame period known yet: one step, no error
    unset.update(float("inf"))
    assert unset.level == 1


def test_a_restored_step_that_fails_at_once_waits_twice_as_long() -> None:
    sh = LoadShedder(order=("viewer", "flow"), budget_ms=30.0, recover_frames=3,
                     max_backoff=4)
    sh.update(50.0)
    sh.update(50.0)
    assert sh.level == 2

    def calm_until_restored() -> int:
        n = 0
        while sh.level == 2:
            sh.update(10.0)
            n += 1
        return n

    assert calm_until_restored() == 3
    sh.update(50.0)  # the flow came back and the frame was late: shed again
    assert sh.level == 2
    assert calm_until_restored() == 6  # twice the wait
    sh.update(50.0)
    assert calm_until_restored() == 12  # capped at 4 x 3
    sh.update(50.0)
    assert calm_until_restored() == 12
    for _ in range(3):  # this time the restored step holds: the wait is reset
        sh.update(10.0)
    assert sh.level == 0  # (viewer restored on the third calm frame: its own wait)
    sh.update(50.0)
    sh.update(50.0)
    assert sh.level == 2 and calm_until_restored() == 3
    with pytest.raises(ValueError, match="max_backoff"):
        LoadShedder(max_backoff=0)


def test_custom_order_and_bad_steps() -> None:
    sh = LoadShedder.from_order(["flow", "viewer"], 33.0, 5)
    sh.update(50.0)
    assert sh.shed == {"flow"}
    with pytest.raises(ValueError, match="unknown degradation step"):
        LoadShedder(order=("flow", "bogus"))
    with pytest.raises(ConfigError, match="degrade_order"):
        load_config(None, ["system.degrade_order=[flow, flow]"])
    with pytest.raises(ConfigError, match="allowed steps"):
        load_config(None, ["system.degrade_order=[mapping]"])


# ------------------------------------------------------------------ steps in the loop

def _frames(seq: Path, n: int) -> tuple[Any, list[Any]]:
    ds = open_dataset(seq, DatasetOptions(max_frames=n, prefetch=0))
    return ds, list(ds)


def _system(seq: Path, ds: Any, *overrides: str) -> System:
    cfg = load_config(None, ["method=flownorm", *overrides])
    return System(cfg, ds.K, ds.width, ds.height, flow_source=make_flow_source(cfg))


class Spies:
    """Counts the work each degradation step should skip (from the first tracked frame)."""

    def reset(self) -> None:
        self.dis_calls = self.dis_shift_off = self.traced = 0
        self.ba_iterations = []

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        from flownorm_vo.backend.optimizer import WindowBA
        from flownorm_vo.flow.dis import DisFlowSource

        self.dis_calls = 0  # DIS predictions run by the flow worker
        self.dis_shift_off = 0  # of those, told to skip the shift search
        self.traced = 0  # frames whose immature points were traced
        self.ba_iterations: list[int] = []
        predict, trace = DisFlowSource.predict, Mapper.trace_all
        optimize = WindowBA.optimize
        spies = self

        def spy_predict(self: Any, a: np.ndarray, b: np.ndarray, prior: Any = None,
                        shift_search: bool | None = None) -> FlowField:
            spies.dis_calls += 1
            spies.dis_shift_off += shift_search is False
            return predict(self, a, b, prior, shift_search)

        def spy_trace(self: Any, *args: Any) -> None:
            before = len(self.timings_ms["trace"])
            trace(self, *args)
            spies.traced += len(self.timings_ms["trace"]) - before

        def spy_optimize(self: Any, window: list[Any]) -> Any:
            spies.ba_iterations.append(self.settings.iterations)
            return optimize(self, window)

        monkeypatch.setattr(DisFlowSource, "predict", spy_predict)
        monkeypatch.setattr(Mapper, "trace_all", spy_trace)
        monkeypatch.setattr(WindowBA, "optimize", spy_optimize)


def _run_shedding(seq: Path, monkeypatch: pytest.MonkeyPatch, shed: frozenset[str],
                  n: int = 24) -> tuple[System, Spies, list[Any]]:
    spies = Spies(monkeypatch)
    ds, frames = _frames(seq, n)
    system = _system(seq, ds)
    results = []
    try:
        for rec in frames:
            initialising = not system.initialized
            apply(system, frozenset() if initialising else shed, 2, visuals=True)
            results.append(system.process(rec.index, rec.timestamp, rec.image,
                                          rec.exposure_ms))
            if initialising:
                spies.reset()
    finally:
        system.finish()
    return system, spies, results


@pytest.fixture(scope="module")
def baseline(small_sequence: Path) -> tuple[System, Spies, list[Any]]:
    mp = pytest.MonkeyPatch()
    try:
        return _run_shedding(small_sequence, mp, frozenset())
    finally:
        mp.undo()


def _tracked(results: list[Any]) -> list[Any]:
    return [r for r in results if r.status in ("tracked", "keyframe") and "trial" in r.extra]


@pytest.mark.parametrize("step", SHED_STEPS)
def test_each_step_gives_way_and_tracking_goes_on(small_sequence: Path,
                                                  monkeypatch: pytest.MonkeyPatch,
                                                  baseline: Any, step: str) -> None:
    _, base, base_res = baseline
    system, spies, results = _run_shedding(small_sequence, monkeypatch, frozenset({step}))
    tracked = _tracked(results)
    assert system.losses == 0 and len(tracked) >= len(_tracked(base_res)) - 1
    n_kf = sum(r.status == "keyframe" for r in tracked)
    if step == "viewer":
        assert all("points_uv" in r.extra for r in _tracked(base_res))
        assert not any("points_uv" in r.extra for r in tracked)
    elif step == "immature_tracing":
        assert base.traced >= len(_tracked(base_res)) - 1  # every frame, one may be stale
        assert spies.traced == n_kf < base.traced  # keyframes only
    elif step == "ba_iterations":
        assert spies.ba_iterations and set(spies.ba_iterations) == {2}
        assert set(base.ba_iterations) == {6}
        assert system.mapper.ba.settings.iterations == 6  # restored after each call
    elif step == "shift_search":
        assert base.dis_shift_off == 0 and base.dis_calls == len(_tracked(base_res))
        assert spies.dis_shift_off == spies.dis_calls == len(tracked)
    elif step == "flow":
        assert base.dis_calls == len(_tracked(base_res))
        assert spies.dis_calls == 0  # the flow worker is not even asked
        assert not any(r.flow_used for r in tracked)
        assert any(r.flow_used for r in _tracked(base_res))


# ------------------------------------------------------------------ realtime, slow parts

def test_slow_mapper_never_blocks_tracking(small_sequence: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """Keyframe BA takes 0.4 s: tracking goes on against the last published keyframe, the
    mapping work waiting stays within one keyframe and one frame, stale frames are skipped."""
    optimize = Mapper.optimize

    def slow(self: Mapper, iterations: int | None = None) -> None:
        time.sleep(0.4)
        optimize(self, iterations)

    monkeypatch.setattr(Mapper, "optimize", slow)
    ds, frames = _frames(small_sequence, 40)
    system = _system(small_sequence, ds, "system.mode=realtime", "flow.budget_ms=200")
    waits, waiting = [], []
    try:
        for rec in frames:
            t0 = time.perf_counter()
            r = system.process(rec.index, rec.timestamp, rec.image, rec.exposure_ms)
            if r.status in ("tracked", "keyframe"):
                waits.append(time.perf_counter() - t0)
            waiting.append(system._mapping.waiting())
        most_waiting = system._mapping.most_waiting
    finally:
        counters = system.finish()
    assert system.losses == 0 and len(waits) >= 30
    assert statistics.median(waits) < 0.2  # well under one BA
    assert max(waiting) <= 2 and most_waiting <= 2
    assert counters["mapping_skipped"] > 0


class SlowFlow:
    """DIS, made 10x slower than the tracker's budget once ``slow`` is set (after the
    initialisation, which waits for its flow whatever the budget)."""

    sigma = 1.0

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.slow = False
        self.calls = 0

    def predict(self, host: np.ndarray, target: np.ndarray) -> FlowField:
        if self.slow:
            self.calls += 1
            time.sleep(0.15)
        return self.inner.predict(host, target)


def test_slow_flow_is_cancelled_not_queued(small_sequence: Path) -> None:
    ds, frames = _frames(small_sequence, 40)
    cfg = load_config(None, ["method=flownorm", "system.mode=realtime", "flow.budget_ms=15"])
    src = SlowFlow(make_flow_source(cfg))
    system = System(cfg, ds.K, ds.width, ds.height, flow_source=src)
    pending, tracked = [], 0
    try:
        for rec in frames:
            src.slow = system.initialized
            r = system.process(rec.index, rec.timestamp, rec.image, rec.exposure_ms)
            tracked += src.slow and r.status in ("tracked", "keyframe")
            pending.append(system.worker.pending())
    finally:
        counters = system.finish()
    assert system.losses == 0 and tracked >= 20  # tracked without FlowNorm
    assert counters["flow_late"] >= tracked - 2
    assert max(pending) <= 3  # the newest frame and keyframe bookkeeping, never a backlog
    assert system.worker.cancelled > 0
    assert src.calls < tracked * 0.6  # most late flows never ran
