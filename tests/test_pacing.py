"""Camera-rate playback (flownorm_vo.pacing): newest-frame hand-over, drops, latency, speed."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest

from flownorm_vo.pacing import PacedFrames, latency_percentiles


@dataclass
class Frame:
    index: int
    timestamp: float


class FakeClock:
    """Virtual time the test moves by hand; ``advance_to`` returns once the producer has
    released every frame due by then (it sleeps on a later deadline, or the source is out)."""

    def __init__(self) -> None:
        self.t = 0.0
        self.cv = threading.Condition()
        self.waiting_for: float | None = None

    def now(self) -> float:
        with self.cv:
            return self.t

    def sleep_until(self, deadline: float, stop: threading.Event) -> None:
        with self.cv:
            self.waiting_for = deadline
            self.cv.notify_all()
            while self.t < deadline and not stop.is_set():
                self.cv.wait(0.01)
            self.waiting_for = None

    def advance_to(self, t: float, source: Recorded) -> None:
        end = time.monotonic() + 5.0
        with self.cv:
            self.t = t
            self.cv.notify_all()
            while not ((self.waiting_for is not None and self.waiting_for > self.t)
                       or source.exhausted):
                assert time.monotonic() < end, "producer did not catch up"
                self.cv.wait(0.005)


class Recorded:
    """A recorded sequence: frames every ``dt`` seconds of timestamp."""

    def __init__(self, n: int, dt: float) -> None:
        self.frames = [Frame(k, k * dt) for k in range(n)]
        self.exhausted = False

    def __iter__(self) -> Iterator[Frame]:
        yield from self.frames
        self.exhausted = True


def test_tracker_gets_the_newest_released_frame_and_older_ones_are_dropped() -> None:
    clock = FakeClock()
    src = Recorded(10, 0.05)  # 20 fps
    paced = PacedFrames(src, speed=1.0, clock=clock)
    it = iter(paced)
    first = next(it)
    assert first.frame.index == 0 and first.released_at == 0.0
    clock.advance_to(0.125, src)  # frames 1 (0.05) and 2 (0.10) are out, 3 (0.15) is not
    second = next(it)
    assert second.frame.index == 2 and second.dropped_before == 1
    assert second.released_at == pytest.approx(0.10)
    clock.advance_to(0.14, src)
    assert paced.posed(second) == pytest.approx(40.0)  # release 0.10 → pose 0.14
    clock.advance_to(0.31, src)  # 3..6 released; only 6 is taken
    third = next(it)
    assert third.frame.index == 6 and third.dropped_before == 3
    assert paced.posed(third) == pytest.approx(10.0)
    clock.advance_to(10.0, src)
    rest = list(it)
    assert [r.frame.index for r in rest] == [9]
    s = paced.stats()
    assert s["frames_taken"] == 4 and s["frames_dropped"] == 6  # 1,3,4,5,7,8
    assert s["frames_taken"] + s["frames_dropped"] == len(src.frames)


def test_speed_factor_scales_the_release_times() -> None:
    clock = FakeClock()
    src = Recorded(6, 0.05)
    paced = PacedFrames(src, speed=2.0, clock=clock)  # frame k released at 0.025·k
    it = iter(paced)
    assert next(it).frame.index == 0
    clock.advance_to(0.06, src)  # 1 (0.025), 2 (0.05) out, 3 (0.075) not yet
    got = next(it)
    assert got.frame.index == 2 and got.released_at == pytest.approx(0.05)
    clock.advance_to(0.5 * 0.25 + 1e-9, src)  # the whole 0.25 s of timestamps
    assert [r.frame.index for r in it] == [5]
    assert paced.period_ms == pytest.approx(25.0)  # one frame period at speed 2
    paced.close()


def test_speed_zero_passes_every_frame_in_order_without_a_thread() -> None:
    src = Recorded(7, 1.0)
    paced = PacedFrames(src, speed=0.0)
    taken = []
    for r in paced:
        taken.append(r.frame.index)
        assert paced.posed(r) >= 0.0
    assert taken == list(range(7))
    s = paced.stats()
    assert s["frames_dropped"] == 0 and s["frames_taken"] == 7 and paced._thread is None
    assert len(paced.latencies_ms) == 7


def test_latency_percentiles() -> None:
    lat = latency_percentiles([float(x) for x in range(1, 101)])
    assert lat["p50"] == pytest.approx(50.5) and lat["p95"] == pytest.approx(95.05)
    assert lat["max"] == 100.0
    empty = latency_percentiles([])
    assert all(v != v for v in empty.values())  # NaN


def test_real_clock_speed_sets_the_playback_duration() -> None:
    src = Recorded(21, 0.01)  # 0.2 s of timestamps
    paced = PacedFrames(src, speed=4.0)
    t0 = time.perf_counter()
    taken = [r.frame.index for r in paced]
    wall = time.perf_counter() - t0
    assert wall >= 0.2 / 4 - 0.002, wall  # never ahead of the clock
    assert wall < 1.0
    assert taken[-1] == 20 and taken == sorted(taken)
    assert len(taken) + paced.frames_dropped == 21


class LiveCamera:
    """A fake camera: produces a frame every ``period`` s of wall time, stamped on capture."""

    live = True

    def __init__(self, n: int, period: float) -> None:
        self.n, self.period = n, period
        self.captured: list[float] = []

    def __iter__(self) -> Iterator[Frame]:
        for k in range(self.n):
            time.sleep(self.period)
            self.captured.append(time.perf_counter())
            yield Frame(k, self.captured[-1])


@pytest.mark.parametrize("speed", [0.0, 1.0])
def test_live_source_is_paced_on_arrival_whatever_the_speed(speed: float) -> None:
    cam = LiveCamera(40, 0.004)
    paced = PacedFrames(cam, speed=speed)
    assert paced.paced
    taken = []
    for r in paced:
        # when taken, the frame is the newest captured so far (or one still on its way)
        assert r.frame.index >= len(cam.captured) - 2
        assert r.released_at >= cam.captured[r.frame.index]
        taken.append(r.frame.index)
        time.sleep(0.012)  # a tracker three times slower than the camera
        paced.posed(r)
    assert taken == sorted(taken) and taken[-1] == 39
    assert paced.frames_dropped > 0
    assert len(taken) + paced.frames_dropped == 40
    assert min(paced.latencies_ms) >= 12.0


def test_source_error_surfaces_in_the_consumer() -> None:
    def broken() -> Iterator[Frame]:
        yield Frame(0, 0.0)
        raise OSError("camera unplugged")

    paced = PacedFrames(broken(), speed=100.0)
    with pytest.raises(OSError, match="unplugged"):
        for _ in paced:
            time.sleep(0.01)


def test_leaving_the_loop_early_stops_the_producer() -> None:
    src = Recorded(1000, 0.01)
    paced = PacedFrames(src, speed=1.0)
    for r in paced:
        if r.frame.index >= 0:
            break
    assert paced._thread is None  # joined by close()
    assert not any(t.name == "playback" for t in threading.enumerate())


def test_bad_speed_is_refused() -> None:
    with pytest.raises(ValueError, match="playback speed"):
        PacedFrames([], speed=-1.0)
