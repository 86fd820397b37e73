"""FlowWorker: encode-once, keyframe cache and eviction, budget, errors, shutdown."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from flownorm_vo.flow.base import FlowField
from flownorm_vo.flow.worker import FlowWorker


class SplitSource:
    """Encodes an image to its mean; the 'flow' is the difference of the two means."""

    sigma = 1.0
    name = "fake"

    def __init__(self, delay_s: float = 0.0) -> None:
        self.delay_s = delay_s
        self.encoded: list[float] = []

    def encode(self, image: np.ndarray) -> float:
        time.sleep(self.delay_s)
        value = float(image.mean())
        self.encoded.append(value)
        return value

    def decode(self, host: float, target: float) -> FlowField:
        flow = np.full((4, 4, 2), target - host, np.float32)
        return FlowField(flow=flow, sigma=self.sigma, source=self.name)


def _img(v: float) -> np.ndarray:
    return np.full((8, 8), v, np.float32)


def test_each_frame_encoded_once_and_flow_against_keyframe() -> None:
    src = SplitSource()
    with FlowWorker(src, budget_ms=2000) as w:
        assert w.wait(w.submit(0, _img(10), None)) is None  # no reference yet
        w.promote(0)
        flows = [w.wait(w.submit(i, _img(10 + i), 0)) for i in range(1, 4)]
        assert [f.flow[0, 0, 0] for f in flows] == [1.0, 2.0, 3.0]
        assert w.encodes == 4 and src.encoded == [10, 11, 12, 13]
        w.promote(3)
        f = w.wait(w.submit(4, _img(20), 3))
        assert f is not None and f.flow[0, 0, 0] == 7.0
        w.evict(0)
        w.wait(w.submit(5, _img(21), 0))  # evicted reference → no flow
        assert w.cached_keyframes() == [3]


def test_late_flow_is_counted_skipped_and_cancelled() -> None:
    src = SplitSource(delay_s=0.2)
    w = FlowWorker(src, budget_ms=20)
    first = w.submit(0, _img(1), None)
    time.sleep(0.05)  # the worker is encoding frame 0 now
    w.promote(0)
    fut = w.submit(1, _img(2), 0)
    assert w.wait(fut) is None
    assert w.late == 1
    assert fut.cancelled() and w.cancelled == 1  # not started: it never runs
    assert first.result(timeout=5) is None  # the running one completes
    w.close()
    assert src.encoded == [1.0]  # frame 1 was never encoded


def test_stale_frames_are_cancelled_and_the_task_list_stays_bounded() -> None:
    """A tracker that never waits (a slow source): every new frame cancels the older ones
    still queued, so the worker's list holds the newest frame and the bookkeeping only."""
    src = SplitSource(delay_s=0.03)
    with FlowWorker(src, budget_ms=0) as w:
        w.wait(w.submit(0, _img(0), None), 5000)
        w.promote(0)
        futs = []
        for i in range(1, 40):
            futs.append(w.submit(i, _img(i), 0))
            assert w.pending() <= 2  # the newest frame (+ the promote of frame 0)
            time.sleep(0.002)
        last = w.wait(futs[-1], 5000)
        assert last is not None and last.flow[0, 0, 0] == 39.0
        assert sum(f.cancelled() for f in futs) >= 30
        assert len(src.encoded) <= 10  # only the frames the worker actually started


def test_a_cancelled_frame_can_still_become_a_keyframe() -> None:
    src = SplitSource(delay_s=0.05)
    with FlowWorker(src, budget_ms=0) as w:
        w.wait(w.submit(0, _img(0), None), 5000)
        w.promote(0)
        w.submit(1, _img(100), 0)  # the worker starts this one
        time.sleep(0.01)
        w.submit(2, _img(5), 0)  # still queued ...
        w.promote(2)  # ... and a keyframe
        fut = w.submit(3, _img(9), 2)  # cancels frame 2's flow, not its features
        f = w.wait(fut, 5000)
        assert f is not None and f.flow[0, 0, 0] == 4.0  # 9 − 5: flow from keyframe 2
        assert w.cached_keyframes() == [0, 2]



def test_a_frame_cancelled_by_wait_is_counted_once() -> None:
    src = SplitSource(delay_s=0.2)
    with FlowWorker(src, budget_ms=20) as w:
        w.submit(0, _img(1), None)
        time.sleep(0.05)  # the worker is encoding frame 0
        w.promote(0)
        assert w.wait(w.submit(1, _img(2), 0)) is None  # late: wait() cancels it
        w.submit(2, _img(3), 0)  # sweeps frame 1 out of the list: no second count
        assert w.cancelled == 1


def test_evictions_act_at_once_and_bookkeeping_never_piles_up() -> None:
    """While the worker is busy, keyframes come and go: evictions are applied at once,
    a queued promotion of an evicted frame is dropped, nothing accumulates."""
    src = SplitSource(delay_s=0.3)
    with FlowWorker(src, budget_ms=0) as w:
        w.wait(w.submit(0, _img(0), None), 5000)
        w.promote(0)
        assert w.cached_keyframes() == [0] and w.pending() == 0  # promoted at once
        w.submit(1, _img(1), 0)  # the worker is busy on this one for 0.3 s
        time.sleep(0.02)
        for i in range(2, 8):
            w.submit(i, _img(i), 0)
            w.promote(i)
            w.evict(i - 2 if i > 2 else 0)
            assert w.pending() <= 3  # newest frame + promotions still to be encoded
        w.wait(w.submit(8, _img(8), 7), 5000)
        assert w.cached_keyframes() == [6, 7]


def test_a_keyframe_evicted_while_being_encoded_is_not_kept() -> None:
    src = SplitSource(delay_s=0.15)
    with FlowWorker(src, budget_ms=0) as w:
        w.submit(1, _img(1), None)  # the worker starts this one
        time.sleep(0.02)
        w.submit(2, _img(2), None)  # queued ...
        w.promote(2)
        w.submit(3, _img(3), None)  # ... cancelled: its promotion now carries the image
        time.sleep(0.2)  # the worker is encoding frame 2 for its promotion
        w.evict(2)
        w.wait(w.submit(4, _img(4), None), 5000)
        assert 2 not in w.cached_keyframes()

def test_source_exception_surfaces_in_caller() -> None:
    class Broken(SplitSource):
        def decode(self, host: float, target: float) -> FlowField:
            raise RuntimeError("decoder exploded")

    with FlowWorker(Broken(), budget_ms=2000) as w:
        w.submit(0, _img(1), None)
        w.promote(0)
        with pytest.raises(RuntimeError, match="decoder exploded"):
            w.wait(w.submit(1, _img(2), 0))


def test_predict_only_source_and_clean_shutdown() -> None:
    class Predictor:
        sigma = 2.0

        def predict(self, host: np.ndarray, target: np.ndarray) -> FlowField:
            d = float(target.mean() - host.mean())
            return FlowField(flow=np.full((2, 2, 2), d, np.float32), sigma=2.0, source="p")

    before = threading.active_count()
    w = FlowWorker(Predictor(), budget_ms=2000)
    w.submit(0, _img(5), None)
    w.promote(0)
    assert w.wait(w.submit(1, _img(8), 0)).flow[0, 0, 1] == 3.0
    w.close()
    w.close()  # idempotent
    assert threading.active_count() == before
    with pytest.raises(RuntimeError):
        w.submit(2, _img(1), 0)


def test_flow_given_up_encodes_only_and_answers_at_once() -> None:
    """worker.decode False (graceful degradation): the future holds None at once, the frame
    is still encoded (it may become a keyframe), no flow is computed."""
    src = SplitSource()
    with FlowWorker(src, budget_ms=2000) as w:
        w.wait(w.submit(0, _img(3), None))
        w.promote(0)
        w.decode = False
        fut = w.submit(1, _img(7), 0)
        assert fut.done() and fut.result() is None
        w.promote(1)
        w.decode = True
        f = w.wait(w.submit(2, _img(10), 1))
        assert f is not None and f.flow[0, 0, 0] == 3.0  # from keyframe 1, encoded anyway
        assert w.delivered == 1 and src.encoded == [3.0, 7.0, 10.0]
