"""FlowWorker: flow prediction in its own thread, every frame encoded once.

The tracker asks for keyframe→frame flow of each new frame. A source that can split
its work (the network: ``encode(image) -> features``, ``decode(host_features,
target_features) -> FlowField``) is asked to encode each frame once; features of the
active keyframes are kept, so a prediction costs one encoder pass plus the decoder.
Sources without that split (OpenCV DIS, the oracle) get ``predict(host_image,
target_image)`` with the keyframe's image as its "features".

The caller never waits longer than its budget: :meth:`FlowWorker.wait` returns None for
late flow (the frame is then tracked without FlowNorm) and counts it. Exceptions raised
in the worker surface in the caller when it waits. ``close`` shuts the thread down
cleanly and is idempotent.
"""

from __future__ import annotations

import inspect
import logging
import queue
import threading
from collections import OrderedDict
from concurrent.futures import Future
from typing import Any

import numpy as np

from flownorm_vo.flow.base import FlowField

log = logging.getLogger(__name__)

_STOP = object()


class FlowWorker:
    """Thread that encodes frames and decodes keyframe→frame flow in submission order."""

    def __init__(self, source: Any, budget_ms: float = 30.0, recent_frames: int = 2) -> None:
        self.source = source
        self.budget_ms = float(budget_ms)
        self._split = hasattr(source, "encode") and hasattr(source, "decode")
        call = source.decode if self._split else getattr(source, "predict", None)
        self._takes_prior = (call is not None
                             and "prior" in inspect.signature(call).parameters)
        self._keyframes: dict[int, Any] = {}
        self._recent: OrderedDict[int, Any] = OrderedDict()
        self._recent_max = max(1, int(recent_frames))
        self._lock = threading.Lock()
        self._tasks: queue.Queue[Any] = queue.Queue()
        self._closed = False
        self.late = 0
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
        ``predict`` (DIS) or ``decode`` (the network) takes one.
        """
        if self._closed:
            raise RuntimeError("FlowWorker is closed")
        fut: Future[FlowField | None] = Future()
        self._tasks.put(("frame", frame_id, image, (reference_id, prior), fut))
        return fut

    def promote(self, frame_id: int) -> None:
        """Keep the features of an already submitted frame: it became a keyframe."""
        self._tasks.put(("promote", frame_id, None, None, None))

    def evict(self, frame_id: int) -> None:
        """Drop a keyframe's features: it left the window."""
        self._tasks.put(("evict", frame_id, None, None, None))

    def wait(self, fut: Future[FlowField | None], budget_ms: float | None = None
             ) -> FlowField | None:
        """The flow if it arrives within the budget, else None (counted as late).

        An exception raised by the source is re-raised here.
        """
        timeout = (self.budget_ms if budget_ms is None else budget_ms) / 1000.0
        try:
            flow = fut.result(timeout=timeout)
        except TimeoutError:
            self.late += 1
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
        self._tasks.put(_STOP)
        self._thread.join(timeout=30.0)

    def __enter__(self) -> FlowWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- worker side

    def _encode(self, image: np.ndarray) -> Any:
        self.encodes += 1
        return self.source.encode(image) if self._split else image

    def _decode(self, host: Any, target: Any, prior: Any) -> FlowField:
        if self._split:
            if prior is not None and self._takes_prior:
                return self.source.decode(host, target, prior=prior)
            return self.source.decode(host, target)
        if prior is not None and self._takes_prior:
            return self.source.predict(host, target, prior=prior)
        return self.source.predict(host, target)

    def _loop(self) -> None:
        while True:
            task = self._tasks.get()
            if task is _STOP:
                return
            kind, frame_id, image, ref, fut = task
            reference_id, prior = ref if kind == "frame" else (None, None)
            if kind == "promote":
                with self._lock:
                    if frame_id in self._recent:
                        self._keyframes[frame_id] = self._recent[frame_id]
                    else:
                        log.warning("flow worker: frame %d promoted but not encoded", frame_id)
                continue
            if kind == "evict":
                with self._lock:
                    self._keyframes.pop(frame_id, None)
                continue
            if fut.set_running_or_notify_cancel() is False:
                continue
            try:
                features = self._encode(image)
                with self._lock:
                    self._recent[frame_id] = features
                    while len(self._recent) > self._recent_max:
                        self._recent.popitem(last=False)
                    host = self._keyframes.get(reference_id) if reference_id is not None else None
                    self.cache_hits += host is not None
                flow = self._decode(host, features, prior) if host is not None else None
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
