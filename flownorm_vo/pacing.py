"""Camera-rate playback: release frames at their timestamps, hand the tracker the newest.

:class:`PacedFrames` wraps any iterable of frames that carry a ``timestamp`` in seconds (a
:class:`~flownorm_vo.datasets.base.FrameRecord` stream, a live camera) and behaves like a
camera driver, not like DSO's ``playbackSpeed`` (which sleeps to every timestamp and skips
only frames more than 0.5 s late):

* a producer thread releases frame ``k`` at ``start + (t_k − t_0) / speed`` on the clock
  (a frame the source yields later than that, a slow reader, is handed over on arrival
  but its latency still counts from that due time); a live camera's frame is released
  when the camera yields it;
* a released frame waits in a one-frame slot; when the tracker asks for the next frame it
  gets the newest one released so far, and a frame still waiting when a newer one is
  released is *dropped* (never processed, so never in ``trajectory.txt``);
* :meth:`PacedFrames.posed` records a frame's tracking latency, from its release to its
  pose; :meth:`PacedFrames.stats` gives the drop count and the latency percentiles that
  ``summary.json`` reports.

``speed`` 0 plays as fast as the tracker takes frames (every frame, in order, nothing
dropped; the latency is then the processing time). A source with a true ``live``
attribute (a camera) produces frames in real time itself: it is always played through the
slot, released as it yields, whatever ``speed`` says.

Nothing here queues without bound: the slot holds one frame, the source is pulled one
frame at a time.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

F = TypeVar("F")


class Clock(Protocol):
    """Time source of the pacing (seconds; a fake one in tests)."""

    def now(self) -> float:
        """Current time in seconds."""

    def sleep_until(self, deadline: float, stop: threading.Event) -> None:
        """Block until ``deadline`` or until ``stop`` is set, whichever comes first."""


class MonotonicClock:
    """``time.perf_counter`` time; sleeping wakes early when the pacing is stopped."""

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, deadline: float, stop: threading.Event) -> None:
        while not stop.is_set():
            dt = deadline - time.perf_counter()
            if dt <= 0:
                return
            stop.wait(dt)


@dataclass
class Released(Generic[F]):
    """A frame handed to the tracker: the source's item, when it was released, and how many
    older frames were dropped since the tracker's previous take."""

    frame: F
    released_at: float
    dropped_before: int = 0


def latency_percentiles(latencies_ms: Iterable[float]) -> dict[str, float]:
    """p50 / p95 / max of tracking latencies in ms (NaN for none)."""
    a = np.asarray(list(latencies_ms), np.float64)
    if a.size == 0:
        return {"p50": math.nan, "p95": math.nan, "max": math.nan}
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max())}


class _Slot(Generic[F]):
    """One-frame mailbox: ``put`` replaces a waiting frame (a drop), ``take`` blocks until a
    frame is there or the producer has finished."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._item: Released[F] | None = None
        self._closed = False
        self._error: BaseException | None = None
        self.dropped = 0
        self.released = 0

    def put(self, item: Released[F]) -> None:
        with self._cv:
            self.released += 1
            if self._item is not None:
                self.dropped += 1
                item.dropped_before = self._item.dropped_before + 1
            self._item = item
            self._cv.notify_all()

    def close(self, error: BaseException | None = None) -> None:
        with self._cv:
            self._closed = True
            self._error = error
            self._cv.notify_all()

    def take(self) -> Released[F] | None:
        """The waiting frame (None once the producer is done and the slot is empty)."""
        with self._cv:
            while self._item is None and not self._closed:
                self._cv.wait()
            item, self._item = self._item, None
            if item is None and self._error is not None:
                raise self._error
            return item


class PacedFrames(Generic[F]):
    """Iterate ``source`` at camera rate (see the module docstring); yields :class:`Released`.

    Use as a context manager or call :meth:`close` so the producer thread stops when the
    loop ends early.
    """

    def __init__(self, source: Iterable[F], speed: float = 0.0,
                 clock: Clock | None = None) -> None:
        if not (speed >= 0.0 and math.isfinite(speed)):
            raise ValueError(f"playback speed must be a finite number >= 0, got {speed}")
        self.source = source
        self.live = bool(getattr(source, "live", False))
        self.speed = float(speed)
        self.clock: Clock = clock or MonotonicClock()
        self.paced = self.live or self.speed > 0
        self.latencies_ms: list[float] = []
        self._slot: _Slot[F] = _Slot()
        self._release_times: deque[float] = deque(maxlen=32)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._taken = 0

    # ---------------------------------------------------------------- consumer side
    def __iter__(self) -> Iterator[Released[F]]:
        if not self.paced:
            for frame in self.source:  # as fast as possible: released when asked for
                self._taken += 1
                yield Released(frame, self.clock.now())
            return
        self._thread = threading.Thread(target=self._produce, name="playback", daemon=True)
        self._thread.start()
        try:
            while True:
                item = self._slot.take()
                if item is None:
                    return
                self._taken += 1
                yield item
        finally:
            self.close()

    def posed(self, item: Released[F]) -> float:
        """Record that ``item`` has its pose now; returns its latency in ms."""
        ms = (self.clock.now() - item.released_at) * 1e3
        self.latencies_ms.append(ms)
        return ms

    @property
    def period_ms(self) -> float:
        """Median interval between the recent releases in ms (NaN before two releases):
        one frame period of the playback, speed included."""
        times = list(self._release_times)
        if len(times) < 2:
            return math.nan
        return float(np.median(np.diff(times))) * 1e3

    @property
    def frames_dropped(self) -> int:
        """Frames released and replaced by a newer one before the tracker took them."""
        return self._slot.dropped

    def stats(self) -> dict[str, Any]:
        """What ``summary.json`` reports: speed, frames taken / dropped, latency in ms."""
        return {
            "playback_speed": self.speed,
            "live": self.live,
            "frames_taken": self._taken,
            "frames_dropped": self.frames_dropped,
            "latency_ms": latency_percentiles(self.latencies_ms),
        }

    def close(self) -> None:
        """Stop the producer thread (idempotent)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
            self._thread = None

    def __enter__(self) -> PacedFrames[F]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- producer side
    def _produce(self) -> None:
        start: float | None = None
        t0 = 0.0
        frames = iter(self.source)
        try:
            for frame in frames:
                if self._stop.is_set():
                    break
                now = self.clock.now()
                released_at = now
                if not self.live:
                    ts = float(frame.timestamp)  # type: ignore[attr-defined]
                    if start is None:
                        start, t0 = now, ts
                    # a frame read late still counts from its due time (as a camera's would)
                    released_at = start + (ts - t0) / self.speed
                    self.clock.sleep_until(released_at, self._stop)
                    if self._stop.is_set():
                        break
                self._release_times.append(released_at)
                self._slot.put(Released(frame, released_at))
        except BaseException as exc:  # surfaces in the consumer at its next take
            self._slot.close(exc)
            return
        finally:
            stop = getattr(frames, "close", None)
            if callable(stop):  # a generator (the dataset's prefetch) stops its thread
                stop()
        self._slot.close()
