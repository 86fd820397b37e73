"""FlowWorker: flow prediction in its own thread, every frame encoded once.

The tracker asks for keyframe→frame flow of each new frame. A source that can split
its work (the network: ``encode(image) -> features``, ``decode(host_features,
target_features) -> FlowField``) is asked to encode each frame once; features of the
active keyframes are kept, so a prediction costs one encoder pass plus the decoder.
Sources without that split (OpenCV DIS, the oracle) get ``predict(host_image,
target_image)`` with the keyframe's image as its "features".

The caller never waits longer than its budget: :meth:`FlowWorker.wait` returns None for
late flow (the frame is then tracked without FlowNorm), counts it and cancels it — late
flow is not queued: a prediction not started yet never runs, and a new submission cancels
every earlier one still waiting (the tracker has moved on). A cancelled frame keeps its
image, so it can still become a keyframe: its features are computed when it is promoted
(the system promotes a frame before it submits the next one).
Evictions act at once, and a promotion too when the frame's features exist, so the task
list holds at most the newest frame plus promotions of keyframes still to be encoded.
Exceptions raised in the worker surface in the caller when it waits. ``close`` shuts the
thread down cleanly and is idempotent.
"""

from __future__ import annotations

import inspect
import logging
import threading
from collections import OrderedDict, deque
from concurrent.futures import Future
from typing import Any

import numpy as np

from flownorm_vo.flow.base import FlowField
from flownorm_vo.interrupt import sigint_test_point

log = logging.getLogger(__name__)

_STOP = object()


class _Unencoded:
    """The image of a frame whose flow was cancelled: encoded only if it is promoted."""

    __slots__ = ("image",)

    def __init__(self, image: np.ndarray) -> None:
        self.image = image


class FlowWorker:
    """Thread that encodes frames and decodes keyframe→frame flow in submission order."""

    def __init__(self, source: Any, budget_ms: float = 30.0, recent_frames: int = 2) -> None:
        self.source = source
        self.budget_ms = float(budget_ms)
        self._split = hasattr(source, "encode") and hasattr(source, "decode")
        call = source.decode if self._split else getattr(source, "predict", None)
        params = inspect.signature(call).parameters if call is not None else {}
        self._takes_prior = "prior" in params
        self._takes_shift = "shift_search" in params
        self._keyframes: dict[int, Any] = {}
        self._recent: OrderedDict[int, Any] = OrderedDict()
        self._recent_max = max(1, int(recent_frames))
        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._tasks: deque[Any] = deque()
        self._promoting: int | None = None  # the promotion the worker is busy on
        self._promotion_dropped = False
        self._closed = False
        self.late = 0
        self.cancelled = 0
        #: graceful degradation (:func:`flownorm_vo.degrade.apply`), read at each submission:
        #: ``decode`` False gives no flow (the frame is only encoded, the future holds None
        #: at once), ``shift_search`` False skips DIS's second start
        self.decode = True
        self.shift_search = True
        self.delivered = 0
        self.encodes = 0
        self.cache_hits = 0  # predictions that reused a cached keyframe's features
        self._thread = threading.Thread(target=self._loop, name="flow-worker", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- caller side

    def submit(
        self, frame_id: int, image: np.ndarray, reference_id: int | None, prior: Any = None
    ) -> Future[FlowField | None]:
        """Encode ``image`` and, when ``reference_id`` is a cached keyframe, decode the
        reference→frame flow. The future holds the FlowField (None without reference).

        ``prior`` (a :class:`~flownorm_vo.flow.prior.MotionPrior`) goes to sources whose
        ``predict`` (DIS) or ``decode`` (the network) takes one. See :attr:`decode` and
        :attr:`shift_search` for what the degradation policy turns off.
        """
        if self._closed:
            raise RuntimeError("FlowWorker is closed")
        fut: Future[FlowField | None] = Future()
        shift_search, given_up = self.shift_search, None
        if reference_id is not None and not self.decode:  # flow given up: encode only
            given_up, reference_id = Future(), None
            given_up.set_result(None)
        with self._wake:
            kept: deque[Any] = deque()
            images: dict[int, np.ndarray] = {}
            for task in self._tasks:  # frames not started yet are stale: cancel them
                kind = None if task is _STOP else task[0]
                counted = kind == "frame" and task[4].cancelled()  # by wait(), counted there
                if kind == "frame" and (counted or task[4].cancel()):
                    # no _remember here: that could push out the features of a frame the
                    # worker is busy on, promoted after it in the list
                    images[task[1]] = task[2]
                    self.cancelled += not counted
                elif kind == "promote" and task[1] in images:
                    kept.append(("promote", task[1], images[task[1]], None, None))
                else:
                    kept.append(task)
            kept.append(("frame", frame_id, image, (reference_id, prior, shift_search), fut))
            self._tasks = kept
            self._wake.notify()
        return fut if given_up is None else given_up

    def promote(self, frame_id: int) -> None:
        """Keep the features of an already submitted frame: it became a keyframe.

        Features already computed move at once; otherwise the worker moves them after it
        has encoded the frame (the promotion queues behind the frame's task).
        """
        with self._wake:
            features = self._recent.get(frame_id)
            queued = any(t is not _STOP and t[1] == frame_id for t in self._tasks)
            if features is not None and not isinstance(features, _Unencoded) and not queued:
                self._keyframes[frame_id] = features
                return
            self._tasks.append(("promote", frame_id, None, None, None))
            self._wake.notify()

    def evict(self, frame_id: int) -> None:
        """Drop a keyframe's features at once: it left the window (a promotion of it
        still queued is dropped with them)."""
        with self._lock:
            self._keyframes.pop(frame_id, None)
            self._promotion_dropped |= self._promoting == frame_id
            self._tasks = deque(t for t in self._tasks
                                if t is _STOP or t[0] != "promote" or t[1] != frame_id)

    def pending(self) -> int:
        """Tasks waiting for the worker thread (bounded: see the module docstring)."""
        with self._lock:
            return len(self._tasks)

    def _put(self, task: Any) -> None:
        with self._wake:
            self._tasks.append(task)
            self._wake.notify()

    def _remember(self, frame_id: int, features: Any) -> None:
        """Keep a frame's features among the recent ones (caller holds the lock)."""
        self._recent[frame_id] = features
        while len(self._recent) > self._recent_max:
            self._recent.popitem(last=False)

    def wait(self, fut: Future[FlowField | None], budget_ms: float | None = None
             ) -> FlowField | None:
        """The flow if it arrives within the budget, else None (counted as late, and
        cancelled when the worker has not started it).

        An exception raised by the source is re-raised here.
        """
        timeout = (self.budget_ms if budget_ms is None else budget_ms) / 1000.0
        try:
            flow = fut.result(timeout=timeout)
        except TimeoutError:
            self.late += 1
            if fut.cancel():
                self.cancelled += 1
            return None
        if flow is not None:
            self.delivered += 1
        return flow

    def cached_keyframes(self) -> list[int]:
        """Ids of the keyframes whose features are held (for tests and the summary)."""
        with self._lock:
            return sorted(self._keyframes)

    def close(self) -> None:
        """Finish queued work and stop the thread."""
        if self._closed:
            return
        self._closed = True
        self._put(_STOP)
        self._thread.join(timeout=30.0)

    def __enter__(self) -> FlowWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- worker side

    def _encode(self, image: np.ndarray) -> Any:
        self.encodes += 1
        return self.source.encode(image) if self._split else image

    def _decode(self, host: Any, target: Any, prior: Any, shift_search: bool = True
                ) -> FlowField:
        kwargs: dict[str, Any] = {}
        if prior is not None and self._takes_prior:
            kwargs["prior"] = prior
        if not shift_search and self._takes_shift:
            kwargs["shift_search"] = False
        if self._split:
            return self.source.decode(host, target, **kwargs)
        return self.source.predict(host, target, **kwargs)

    def _loop(self) -> None:
        while True:
            with self._wake:
                while not self._tasks:
                    self._wake.wait()
                task = self._tasks.popleft()
                if task is not _STOP and task[0] == "promote":
                    self._promoting, self._promotion_dropped = task[1], False
            if task is _STOP:
                return
            kind, frame_id, image, ref, fut = task
            reference_id, prior, shift = ref if kind == "frame" else (None, None, True)
            if kind == "promote":
                with self._lock:
                    features = self._recent.get(frame_id)
                if features is None and image is not None:  # cancelled while queued
                    features = _Unencoded(image)
                if isinstance(features, _Unencoded):  # its flow was cancelled
                    features = self._encode(features.image)
                with self._lock:
                    self._promoting = None
                    if self._promotion_dropped:  # evicted while it was being encoded
                        continue
                    if features is not None:
                        self._keyframes[frame_id] = features
                    else:
                        log.warning("flow worker: frame %d promoted but not encoded", frame_id)
                continue
            if fut.set_running_or_notify_cancel() is False:  # cancelled late
                with self._lock:
                    self._remember(frame_id, _Unencoded(image))
                continue
            try:
                sigint_test_point("flow")
                features = self._encode(image)
                with self._lock:
                    self._remember(frame_id, features)
                    host = self._keyframes.get(reference_id) if reference_id is not None else None
                    self.cache_hits += host is not None
                flow = self._decode(host, features, prior, shift) if host is not None else None
                fut.set_result(flow)
            except BaseException as exc:  # surfaces in the caller's wait()
                fut.set_exception(exc)


class NoFlow:
    """Stands in for a :class:`FlowWorker` in runs without a flow source: same calls,
    nothing computed, no flow ever delivered."""

    late = 0

    def submit(self, frame_id: int, image: np.ndarray, reference_id: int | None,
               prior: Any = None) -> None:
        return None

    def promote(self, frame_id: int) -> None:
        return None

    def evict(self, frame_id: int) -> None:
        return None

    def wait(self, fut: Any, budget_ms: float | None = None) -> None:
        return None

    def close(self) -> None:
        return None
