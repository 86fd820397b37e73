"""The frame loop: one frame from image to pose, and the threads around it.

:meth:`System.process` takes a frame:

1. pyramid (:mod:`.frontend.pyramid`); not initialised → the two-frame initializer
   (:mod:`.frontend.initializer`), on success the first frame and this one become the
   first two keyframes;
2. else the trial ladder (:func:`.frontend.trials.trial_ladder`), with a FlowInit pose
   inserted when flow is used (``method: flowinit`` / ``flownorm``); flow comes from the
   flow worker's thread (:mod:`.flow.worker`), asked before the pyramid is built, or
   while the frame before was mapped (:mod:`.flow.requests`);
3. coarse-to-fine tracking against the newest keyframe's :class:`TrackingReference`
   (FlowNorm weights on the coarsest levels with ``method: flownorm``); a failed track
   is a loss: the window is dropped, initialisation restarts here at the last good pose;
4. DSO's keyframe rule, then the mapping job (:mod:`.backend.mapper`): trace the immature
   points; a keyframe enters the window, activates points, runs the windowed BA and
   publishes a new tracking reference; deterministic mode maps in line, real-time mode in
   the mapping thread (:class:`~.backend.mapper.MappingThread`).

Window records: :mod:`flownorm_vo.state`. Poses: ``T_world_cam`` is camera-to-world;
trial poses and tracker results are ``T_target_host`` with the newest keyframe as host.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import numpy as np

from flownorm_vo.backend.mapper import Mapper, MappingJob, MappingThread
from flownorm_vo.config import Config
from flownorm_vo.features import make_feature_extractor
from flownorm_vo.features.pyramid import FeaturePyramidCache
from flownorm_vo.flow.base import FlowField
from flownorm_vo.flow.requests import FlowRequests
from flownorm_vo.flow.worker import FlowWorker, NoFlow
from flownorm_vo.frontend.brightness import compose_affine, relative_affine
from flownorm_vo.frontend.flowinit import flowinit_trial
from flownorm_vo.frontend.initializer import Initializer
from flownorm_vo.frontend.keyframes import needs_keyframe
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.frontend.reference_keyframe import TrackingReference
from flownorm_vo.frontend.tracker import TrackResult
from flownorm_vo.frontend.trials import trial_ladder
from flownorm_vo.frontend.visuals import tracking_visuals
from flownorm_vo.output.base import FrameResult, KeyframeRecord, Sink
from flownorm_vo.state import FrameShell, Keyframe

log = logging.getLogger(__name__)


class System:
    """Monocular DSO-style VO with FlowNorm / FlowInit; see the module docstring.

    ``cfg.system.mode``: ``deterministic`` tracks and maps every frame in order
    (reproducible), ``realtime`` maps in its own thread — tracking never waits on it, and
    flow later than ``cfg.flow.budget_ms`` is skipped (tracked without it, counted late).
    """

    def __init__(self, cfg: Config, K: np.ndarray, width: int, height: int,
                 flow_source: Any = None, sinks: Sink | None = None,
                 external_flow: bool = False) -> None:
        """``external_flow``: every frame's flow comes as ``process(..., flow=...)`` (the
        ground-truth oracle), from :attr:`flow_host_index` to the frame."""
        self.cfg = cfg
        self.K, self.method = np.asarray(K, np.float64), cfg.method
        self.width, self.height = int(width), int(height)
        self.flow_source = flow_source
        if self.method in ("flownorm", "flowinit") and flow_source is None and not external_flow:
            raise ValueError(f"method {self.method!r} needs a flow source")
        self.realtime = cfg.system.mode == "realtime"
        self.sink = sinks or Sink()
        mapping = cfg.mapping.on_one_core() if self.realtime else cfg.mapping
        self.mapper = Mapper(mapping, self.K, self.width, self.height, cfg.seed)
        self.shells: list[FrameShell] = []
        self.keyframes_all: list[Keyframe] = []  # every keyframe ever made (poses refined by BA)
        self.losses = self.init_failures = self.flow_late = 0
        self.visuals = False  # per-frame points/residuals/flow for a viewer (costs ~1 ms)
        budget = cfg.flow.budget_ms if self.realtime else 1e9
        self.worker: FlowWorker | NoFlow = (
            NoFlow() if flow_source is None else FlowWorker(flow_source, budget_ms=budget))
        self.requests = FlowRequests(self.worker, self.method, cfg.flow, self.K,
                                     (self.width, self.height))
        self.featuremetric = cfg.tracker.alignment == "featuremetric"
        self._features: FeaturePyramidCache | None = None  # feature-metric alignment
        if self.featuremetric:
            self._features = FeaturePyramidCache(make_feature_extractor(cfg.tracker.features))
        self._ref: TrackingReference | None = None
        self._ref_lock = threading.Lock()
        self._mapping = MappingThread(self._map, cfg.system.mapping_nice) if self.realtime else None
        self._reset_state(anchor=np.eye(4))

    def _reset_state(self, anchor: np.ndarray) -> None:
        self.initialized = False
        self.initializer: Initializer | None = None
        self._init_first: tuple[int, float, Pyramid, float | None] | None = None
        self._anchor = anchor
        self.mapper.window = []
        self._ref = None
        self._last: FrameShell | None = None
        self._prelast: FrameShell | None = None
        self._last_rmse = 100.0  # DSO's lastCoarseRMSE start
        self._good_rmse = math.inf  # level-0 RMSE of the last tracked frame (loss test)
        self._frames_since_kf = 0
        self._first_rmse = math.nan
        self._ref_seen = -1
        self._kf_pending = False  # realtime: a keyframe is queued but not yet published

    @property
    def reference(self) -> TrackingReference:
        """The tracking reference now in use (the newest published keyframe)."""
        with self._ref_lock:
            assert self._ref is not None
            return self._ref

    @property
    def flow_host_index(self) -> int | None:
        """Frame the next frame's flow is wanted from: the reference keyframe, or the first
        frame of the initialisation (None before any frame)."""
        if self.initialized:
            return self.reference.frame_index
        return self._init_first[0] if self._init_first is not None else None

    def process(self, index: int, timestamp: float, image: np.ndarray,
                exposure: float | None = None, flow: FlowField | None = None,
                upcoming: Any = None) -> FrameResult:
        """Process one frame; ``flow`` overrides the configured source (oracle runs).

        ``upcoming``: the next frame's record (``index``, ``timestamp``, ``image``) when the
        caller has it already; a deterministic run then asks for its flow ahead
        (:mod:`.flow.requests`), with identical results.
        """
        self._raise_mapping_error()
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        if not self.initialized:
            pyr = self._pyramid(image, timings)
            result = self._initialize(index, timestamp, image, pyr, exposure, flow, timings)
        else:
            result = self._track(index, timestamp, image, exposure, flow, timings, upcoming)
        result.timings_ms["frame"] = (time.perf_counter() - t0) * 1e3
        self.sink.on_frame(result)
        return result

    def _pyramid(self, image: np.ndarray, timings: dict[str, float]) -> Pyramid:
        t0 = time.perf_counter()
        pyr = Pyramid(np.ascontiguousarray(image, np.float32), self.K)
        timings["pyramid"] = (time.perf_counter() - t0) * 1e3
        return pyr

    def _wait_flow(self, fut: Any, timings: dict[str, float]) -> FlowField | None:
        if fut is None:
            return None
        t0 = time.perf_counter()
        late_before = self.worker.late
        flow = self.worker.wait(fut)
        timings["flow_wait"] = (time.perf_counter() - t0) * 1e3
        if self.worker.late > late_before:
            self.flow_late += 1
        return flow

    def _initialize(self, index: int, timestamp: float, image: np.ndarray, pyr: Pyramid,
                    exposure: float | None, flow: FlowField | None,
                    timings: dict[str, float]) -> FrameResult:
        t0 = time.perf_counter()
        wants_flow = self.cfg.initializer.method == "flow"
        if self.initializer is None:
            self.initializer = Initializer(self.cfg.initializer, self.K, self.width, self.height)
            self.initializer.set_first(image, pyr)
            self._init_first = (index, timestamp, pyr, exposure)
            self.worker.submit(index, image, None)
            self.worker.promote(index)
            timings["init"] = (time.perf_counter() - t0) * 1e3
            # the first frame of a (re)initialisation sits at the anchor pose
            return FrameResult(index, timestamp, self._anchor.copy(), "init", timings_ms=timings)
        assert self._init_first is not None
        first_index = self._init_first[0]
        fut = self.worker.submit(index, image, first_index if wants_flow else None)
        if wants_flow and flow is None:
            flow = self.worker.wait(fut, 1e9) if fut is not None else None  # init never skips
        res = self.initializer.add_frame(image, pyr, flow if wants_flow else None)
        timings["init"] = (time.perf_counter() - t0) * 1e3
        if res is None:
            return FrameResult(index, timestamp, None, "init", timings_ms=timings)
        if not res.success:
            self.init_failures += 1
            self.sink.on_reset(index, f"initialisation failed: {res.reason}")
            self._init_first = (index, timestamp, pyr, exposure)
            self.worker.promote(index)
            self.worker.evict(first_index)
            return FrameResult(index, timestamp, self._anchor.copy(), "init",
                               timings_ms=timings, extra={"init_failure": res.reason})
        i0, t0s, pyr0, exp0 = self._init_first
        T_w_first = self._anchor.copy()
        T_w_second = T_w_first @ np.linalg.inv(res.T_second_first)
        alpha = math.log(exposure / exp0) if exposure and exp0 else 0.0
        aff1 = np.array([alpha, 0.0])
        kf0 = Keyframe(i0, t0s, pyr0, T_w_first, np.zeros(2), self.mapper.new_immature(pyr0))
        kf0.active.append(res.points[:, 0], res.points[:, 1], res.points[:, 2])
        kf0.immature = kf0.immature.subset(np.zeros(len(kf0.immature), bool))  # all active
        self._insert_keyframe(kf0, exp0)
        kf1 = Keyframe(index, timestamp, pyr, T_w_second, aff1, self.mapper.new_immature(pyr))
        self._insert_keyframe(kf1, exposure)
        self.mapper.optimize_initial()
        self.worker.promote(index)
        self.initialized = True
        self._last = FrameShell(index, timestamp, kf1.T_world_cam.copy(), kf1.affine.copy(),
                                exposure)
        self._prelast = FrameShell(i0, t0s, kf0.T_world_cam.copy(), kf0.affine.copy(), exp0)
        self.shells.append(self._last)
        self._publish_reference()
        log.info("initialised on frames %d-%d (%s, rmse %.2f)", i0, index, res.method, res.rmse)
        return FrameResult(index, timestamp, self._last.T_world_cam, "keyframe", rmse=res.rmse,
                           timings_ms=timings, extra={"initialized": True})

    def _insert_keyframe(self, kf: Keyframe, exposure: float | None) -> None:
        self._release(self.mapper.add_keyframe(kf, exposure))
        self.keyframes_all.append(kf)
        self.sink.on_keyframes(self.keyframe_records())

    def _release(self, gone: list[Keyframe]) -> None:
        """Keyframes that left the window: the flow worker forgets them, images go."""
        for g in gone:
            self.worker.evict(g.frame_index)
            g.release()

    def keyframe_records(self) -> list[KeyframeRecord]:
        """Every keyframe's latest pose (the BA refines those still in the window)."""
        return [KeyframeRecord(k.frame_index, k.timestamp, k.T_world_cam.copy())
                for k in list(self.keyframes_all)]

    def _publish_reference(self) -> None:
        """Build the tracking reference of the newest keyframe and swap it in."""
        kf = self.mapper.window[-1]
        u, v, d = self.mapper.reference_points(kf)
        ref = TrackingReference.build(kf, u, v, d, self.cfg.tracker, self._features)
        with self._ref_lock:
            self._ref = ref

    # ---------------------------------------------------------------- tracking
    def _track(self, index: int, timestamp: float, image: np.ndarray,
               exposure: float | None, flow: FlowField | None,
               timings: dict[str, float], upcoming: Any = None) -> FrameResult:
        """Track a frame against the newest keyframe from the trial ladder, decide whether
        it becomes a keyframe and hand it to mapping."""
        ref = self._current_reference()
        assert self._last is not None
        tries = trial_ladder(ref.T_world_ref, self._last, self._prelast,
                             self.cfg.tracking.rotation_tries, timestamp)
        flow_given = flow is not None  # the oracle's
        fut = self.requests.request(index, image, ref, tries[0], flow_given)
        pyr = self._pyramid(image, timings)  # while the flow worker runs
        alpha0, beta0 = relative_affine(ref.affine, self._last.affine)
        if exposure and self._last.exposure:
            alpha0 += math.log(exposure / self._last.exposure)
        if fut is not None:
            flow = self._wait_flow(fut, timings)
        use_flow = flow if self.method == "flownorm" else None
        if flow is not None and (self.method == "flowinit" or (
                self.method == "flownorm" and self.cfg.tracking.flownorm_flowinit)):
            T_fi = flowinit_trial(flow, ref.tracker.points[0], self.K, (self.width, self.height),
                                  tries[0])
            if T_fi is not None:
                tries.insert(1, T_fi)

        target = self._features.get(index, pyr, timings) if self.featuremetric else pyr
        t0 = time.perf_counter()
        res: TrackResult = ref.tracker.track(target, [(T, (alpha0, beta0)) for T in tries],
                                             flow=use_flow, reference_rmse=self._last_rmse)
        timings["track"] = (time.perf_counter() - t0) * 1e3
        tc = self.cfg.tracking
        lost_rmse = tc.lost_rmse_features if self.featuremetric else tc.lost_rmse
        if res.lost(max(lost_rmse, tc.lost_rmse_factor * self._good_rmse)):
            return self._lose(index, timestamp, image, pyr, exposure, timings)

        T_world_cam = ref.T_world_ref @ np.linalg.inv(res.T_target_host)
        affine = compose_affine(ref.affine, float(res.affine[0]), float(res.affine[1]))
        shell = FrameShell(index, timestamp, T_world_cam, affine, exposure)
        self._accept(shell, res)
        is_kf, why = self._keyframe_decision(res)
        if is_kf:
            self.worker.promote(index)
        elif upcoming is not None and not flow_given and not self.realtime:
            self.requests.prefetch(upcoming.index, upcoming.image, ref, trial_ladder(
                ref.T_world_ref, self._last, self._prelast, 0, upcoming.timestamp)[0])
        t0 = time.perf_counter()
        job = MappingJob(shell, pyr, is_kf)
        if self._mapping is not None:  # real-time: the mapping thread takes it
            self._mapping.put(job)
        else:
            self._map(job)
        timings["mapping"] = (time.perf_counter() - t0) * 1e3
        extra: dict[str, Any] = {"keyframe_reason": why, "trial": res.trial_index,
                                 "trials_run": res.trials_run}
        if self.visuals:
            extra.update(tracking_visuals(res, pyr, ref.tracker, flow, use_flow is not None))
        return FrameResult(
            index, timestamp, T_world_cam, "keyframe" if is_kf else "tracked",
            rmse=float(res.rmse[0]), inlier_ratio=float(res.inlier_fraction),
            timings_ms=timings, flow_used=bool(res.flownorm_used), extra=extra,
        )

    def _current_reference(self) -> TrackingReference:
        """The newest published reference; a new one restarts the keyframe counters
        (lastCoarseRMSE carries over, DSO sets 100 only at start: the ladder then goes on
        past a first try that lands in a poor minimum)."""
        ref = self.reference
        if ref.frame_index != self._ref_seen:
            self._ref_seen = ref.frame_index
            self._kf_pending = False
            self._frames_since_kf = 0
            self._first_rmse = math.nan
        return ref

    def _accept(self, shell: FrameShell, res: TrackResult) -> None:
        """Record a tracked frame and the RMSEs the next frames are judged against."""
        self.shells.append(shell)
        self._prelast, self._last = self._last, shell
        self._last_rmse = float(res.achieved_rmse[0])
        self._good_rmse = float(res.rmse[0])
        self._frames_since_kf += 1
        if not math.isfinite(self._first_rmse):
            self._first_rmse = float(res.rmse[0])

    def _keyframe_decision(self, res: TrackResult) -> tuple[bool, str]:
        """DSO's rule (brightness term from the full host→target transfer, exposure
        included); no new keyframe while the last one is not yet mapped."""
        is_kf, why = needs_keyframe(
            self.cfg.keyframes, self.width, self.height, res.flow_t, res.flow_r, res.flow_rt,
            float(res.affine[0]), float(res.rmse[0]), self._first_rmse, self._frames_since_kf,
        )
        if is_kf and self._kf_pending:
            return False, ""
        if is_kf:
            self._kf_pending = self.realtime
        return is_kf, why

    # ---------------------------------------------------------------- mapping
    def _map(self, job: MappingJob) -> None:
        """Refine immature points with a tracked frame; make it a keyframe if asked."""
        f = job.frame
        self.mapper.trace_all(job.pyramid, f.T_world_cam, f.affine, job.is_keyframe)
        if not job.is_keyframe:
            return
        kf = Keyframe(f.frame_index, f.timestamp, job.pyramid, f.T_world_cam, f.affine,
                      self.mapper.new_immature(job.pyramid))
        self._insert_keyframe(kf, f.exposure)
        self._release(self.mapper.refine(kf))
        self._publish_reference()

    def _drain(self) -> None:
        """Wait until the mapping thread has handled every queued frame."""
        if self._mapping is not None:
            self._mapping.drain()
        self._raise_mapping_error()

    def _raise_mapping_error(self) -> None:
        exc = self._mapping.take_error() if self._mapping is not None else None
        if exc is not None:
            raise exc

    def _lose(self, index: int, timestamp: float, image: np.ndarray, pyr: Pyramid,
              exposure: float | None, timings: dict[str, float]) -> FrameResult:
        """Tracking lost: report it, drop the window, restart initialisation here."""
        self._drain()
        self.losses += 1
        anchor = self._last.T_world_cam.copy() if self._last is not None else np.eye(4)
        for kf in self.mapper.reset():
            self.worker.evict(kf.frame_index)
            kf.release()
        self.sink.on_reset(index, "tracking lost")
        log.warning("frame %d: tracking lost; re-initialising", index)
        self._reset_state(anchor)
        self._initialize(index, timestamp, image, pyr, exposure, None, timings)
        return FrameResult(index, timestamp, None, "lost", timings_ms=timings)

    def finish(self, status: str = "finished", error: str | None = None) -> dict[str, Any]:
        """Stop the threads, give the final keyframes and map to the sinks; return counters."""
        map_error, skipped = None, 0
        if self._mapping is not None:
            map_error, skipped = self._mapping.close(), self._mapping.skipped
            self._mapping = None
        self.worker.close()
        if map_error is not None and status == "finished":
            status, error = "failed", f"mapping thread: {type(map_error).__name__}: {map_error}"
        self.sink.on_keyframes(self.keyframe_records(), self.mapper.world_points(), final=True)
        self.sink.close(status, error)
        return {
            "keyframes": len(self.keyframes_all),
            "losses": self.losses,
            "init_failures": self.init_failures,
            "flow_late": self.flow_late,
            "mapping_skipped": skipped,
            "mapping_ms": self.mapper.timing_report(),
            "mode": self.cfg.system.mode,
        }
