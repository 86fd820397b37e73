"""The VO pipeline: owns the frame loop state — initialise, track, decide keyframes, map.

One frame goes through :meth:`System.process`:

1. build its pyramid;
2. not initialised → feed the initializer; on success the first frame and this one
   become the first two keyframes;
3. else track it against the newest keyframe (whose depth map holds the active points
   of the whole window) from DSO's ladder of trial poses, with FlowNorm weights on the
   coarsest levels (``method: flownorm``) or a FlowInit pose added to the ladder
   (``method: flowinit``); a failed track is a loss: the outputs are told, the window is
   dropped and initialisation restarts at this frame, anchored at the last good pose;
4. keyframe decision (DSO's rule); a keyframe traces the window's immature points,
   activates the converged ones, drops a keyframe when the window is full and selects
   new immature points; any other frame only refines the immature points.

Active points get their inverse depth from the immature-point filter; the windowed
bundle adjustment replaces that behind :class:`Mapper` (the seam for the BA issue).

Convention: ``T_world_cam`` is camera-to-world; trial poses and tracker results are
``T_target_host`` with the newest keyframe as host. Brightness: every frame has an
absolute affine ``(A, B)`` with ``I_frame ≈ exp(A)·I_first + B`` (exposure folded in),
so the host→target transfer is ``α = A_t − A_h``, ``β = B_t − exp(α)·B_h``.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from flownorm_vo.flow.base import FlowField
from flownorm_vo.flow.prior import MotionPrior
from flownorm_vo.frontend.activation import distance_map, spacing_select
from flownorm_vo.frontend.immature import (
    ImmaturePoints,
    activation_candidates,
    idepth_estimate,
    removal_mask,
    trace,
)
from flownorm_vo.frontend.initializer import Initializer
from flownorm_vo.frontend.keyframes import needs_keyframe
from flownorm_vo.frontend.pixel_selection import PixelSelector
from flownorm_vo.frontend.pyramid import Pyramid
from flownorm_vo.frontend.tracker import CoarseTracker, TrackResult
from flownorm_vo.geometry.lie import se3_exp, se3_log
from flownorm_vo.geometry.transforms import quat_to_rot
from flownorm_vo.output.base import FrameResult, KeyframeRecord, Sink
from flownorm_vo.state import ActivePoints, FrameShell, Keyframe

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------
# brightness and trial-pose helpers
# --------------------------------------------------------------------------------------


def relative_affine(host: np.ndarray, target: np.ndarray) -> tuple[float, float]:
    """(α, β) with I_target ≈ exp(α)·I_host + β from two absolute (A, B)."""
    alpha = float(target[0] - host[0])
    beta = float(target[1] - math.exp(alpha) * host[1])
    return alpha, beta


def compose_affine(host: np.ndarray, alpha: float, beta: float) -> np.ndarray:
    """Absolute (A, B) of a target tracked with (α, β) against ``host``."""
    return np.array([host[0] + alpha, beta + math.exp(alpha) * host[1]])


def _rotation_deltas(delta: float) -> list[np.ndarray]:
    """DSO's 26 small rotations: quaternions (1, ±δ, ±δ, ±δ) over 1, 2 and 3 axes."""
    out: list[np.ndarray] = []
    signs = (-1.0, 1.0)
    for axis in range(3):
        for s in signs:
            q = np.zeros(3)
            q[axis] = s * delta
            out.append(q)
    for a, b in ((0, 1), (0, 2), (1, 2)):
        for sa in signs:
            for sb in signs:
                q = np.zeros(3)
                q[a], q[b] = sa * delta, sb * delta
                out.append(q)
    for sa in signs:
        for sb in signs:
            for sc in signs:
                out.append(np.array([sa, sb, sc]) * delta)
    rots = []
    for q in out:
        R = quat_to_rot(np.array([q[0], q[1], q[2], 1.0]))
        T = np.eye(4)
        T[:3, :3] = R
        rots.append(T)
    return rots


_ROT_DELTAS = _rotation_deltas(0.02)


def trial_poses(
    T_last_ref: np.ndarray | None,
    T_prelast_last: np.ndarray | None,
    n_rotations: int = 26,
) -> list[np.ndarray]:
    """DSO's trial ladder ``T_target_ref`` for a new frame (``trackNewCoarse``).

    T_last_ref: previous frame from the reference keyframe (``lastF_2_slast``);
    T_prelast_last: the motion of the frame before (``slast_2_sprelast``), assumed again.
    Without history only identity is tried.
    """
    if T_last_ref is None:
        return [np.eye(4)]
    tries: list[np.ndarray] = []
    if T_prelast_last is None:
        T_prelast_last = np.eye(4)
    V_inv = np.linalg.inv(T_prelast_last)  # constant velocity: T_new_last
    const = V_inv @ T_last_ref
    tries.append(const)  # constant motion
    tries.append(V_inv @ V_inv @ T_last_ref)  # double motion (a frame skipped)
    half = np.linalg.inv(se3_exp(0.5 * se3_log(T_prelast_last)))
    tries.append(half @ T_last_ref)  # half motion
    tries.append(T_last_ref.copy())  # zero motion from the last frame
    tries.append(np.eye(4))  # zero motion from the keyframe
    for R in _ROT_DELTAS[:n_rotations]:
        tries.append(const @ R)
    return tries


# --------------------------------------------------------------------------------------
# the mapper: activation, window management, new immature points (BA slots in here)
# --------------------------------------------------------------------------------------


class Mapper:
    """Keeps the keyframe window: immature tracing, activation, marginalisation.

    Without bundle adjustment active points keep the inverse depth of the immature
    filter; the BA issue replaces :meth:`optimize` (now a no-op) and refines them.
    """

    def __init__(self, cfg: Any, K: np.ndarray, width: int, height: int, seed: int) -> None:
        self.cfg = cfg
        self.K = K
        self.Kinv = np.linalg.inv(K)
        self.width = width
        self.height = height
        self.window: list[Keyframe] = []
        self.selector = PixelSelector(seed=seed)
        self.min_act_dist = 2.0
        self.map_points: list[np.ndarray] = []  # world points of keyframes that left

    # ---------------------------------------------------------------- queries
    def n_active(self) -> int:
        return sum(len(kf.active) for kf in self.window)

    def project_active_into(self, ref: Keyframe) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All active points of the window as (u, v, idepth) in the reference keyframe."""
        us, vs, ds = [], [], []
        T_ref_world = np.linalg.inv(ref.T_world_cam)
        for kf in self.window:
            if len(kf.active) == 0:
                continue
            T = T_ref_world @ kf.T_world_cam
            u, v, d = self._transfer(kf.active.u, kf.active.v, kf.active.idepth, T)
            us.append(u)
            vs.append(v)
            ds.append(d)
        if not us:
            z = np.zeros(0)
            return z, z.copy(), z.copy()
        u, v, d = np.concatenate(us), np.concatenate(vs), np.concatenate(ds)
        ok = (
            np.isfinite(u) & np.isfinite(v) & (d > 0)
            & (u >= 2) & (v >= 2) & (u < self.width - 3) & (v < self.height - 3)
        )
        return u[ok], v[ok], d[ok]

    def _transfer(
        self, u: np.ndarray, v: np.ndarray, idepth: np.ndarray, T_target_host: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._transfer_with(self.Kinv, self.K, u, v, idepth, T_target_host)

    @staticmethod
    def _transfer_with(
        Kinv: np.ndarray, K: np.ndarray, u: np.ndarray, v: np.ndarray, idepth: np.ndarray,
        T_target_host: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Host pixels with inverse depth → target pixels and inverse depth (−1 behind)."""
        rays = Kinv @ np.stack([u, v, np.ones_like(u)])
        R, t = T_target_host[:3, :3], T_target_host[:3, 3:4]
        p = R @ rays + t * idepth[None, :]  # homogeneous point scaled by idepth
        with np.errstate(divide="ignore", invalid="ignore"):
            z = p[2]
            uu = K[0, 0] * p[0] / z + K[0, 2]
            vv = K[1, 1] * p[1] / z + K[1, 2]
            d = idepth / z
        return uu, vv, np.where(z > 0, d, -1.0)

    def world_points(self, include_map: bool = True) -> np.ndarray:
        """(N, 3) world positions of the active points (and of the map that left)."""
        pts = list(self.map_points) if include_map else []
        for kf in self.window:
            pts.append(self._world(kf))
        pts = [p for p in pts if len(p)]
        return np.concatenate(pts) if pts else np.zeros((0, 3))

    def _world(self, kf: Keyframe) -> np.ndarray:
        a = kf.active
        if len(a) == 0:
            return np.zeros((0, 3))
        rays = self.Kinv @ np.stack([a.u, a.v, np.ones_like(a.u)])
        p_cam = rays / a.idepth[None, :]
        R, t = kf.T_world_cam[:3, :3], kf.T_world_cam[:3, 3:4]
        return (R @ p_cam + t).T

    # ---------------------------------------------------------------- updates
    def new_immature(self, pyr: Pyramid) -> ImmaturePoints:
        # the selector looks at levels 0-2; tiny images with fewer levels reuse the coarsest
        levels = [min(lvl, pyr.n_levels - 1) for lvl in range(3)]
        dx = [pyr.img3[lvl][:, :, 1] for lvl in levels]
        dy = [pyr.img3[lvl][:, :, 2] for lvl in levels]
        mask = self.selector.select(dx, dy, self.cfg.immature_density)
        return ImmaturePoints.from_selection(pyr.images[0], dx[0], dy[0], mask)

    def trace_all(self, pyr: Pyramid, T_world_cam: np.ndarray, affine: np.ndarray) -> None:
        """Trace the immature points of every window keyframe in a new frame."""
        T_cam_world = np.linalg.inv(T_world_cam)
        for kf in self.window:
            if len(kf.immature) == 0:
                continue
            T = T_cam_world @ kf.T_world_cam
            alpha, beta = relative_affine(kf.affine, affine)
            trace(kf.immature, pyr.img3[0], self.K, T, (math.exp(alpha), beta))

    def activate(self, newest: Keyframe) -> int:
        """Activate converged immature points, keeping DSO-like spacing in the newest KF."""
        cfg = self.cfg
        n_have = self.n_active()
        ratio = n_have / max(cfg.point_density, 1)
        if ratio < 0.66:
            self.min_act_dist -= 0.8
        elif ratio < 0.8:
            self.min_act_dist -= 0.5
        elif ratio < 0.9:
            self.min_act_dist -= 0.2
        elif ratio < 1.0:
            self.min_act_dist -= 0.1
        if ratio > 1.5:
            self.min_act_dist += 0.8
        elif ratio > 1.3:
            self.min_act_dist += 0.5
        elif ratio > 1.15:
            self.min_act_dist += 0.2
        elif ratio > 1.0:
            self.min_act_dist += 0.1
        self.min_act_dist = float(np.clip(self.min_act_dist, 0.0, 4.0))

        # distance to the existing active points at half resolution (CoarseDistanceMap)
        w1, h1 = self.width // 2, self.height // 2
        occ = np.zeros((h1, w1), bool)
        u, v, _ = self.project_active_into(newest)
        iu = np.clip((u * 0.5).astype(int), 0, w1 - 1)
        occ[np.clip((v * 0.5).astype(int), 0, h1 - 1), iu] = True
        dist = distance_map(occ)
        T_new_world = np.linalg.inv(newest.T_world_cam)
        activated = 0
        for kf in self.window:
            imm = kf.immature
            if kf is newest or len(imm) == 0:  # the newest keyframe's points are untraced
                continue
            cand = activation_candidates(imm)
            if cand.size:
                d_est = idepth_estimate(imm)[cand].astype(np.float64)
                T = T_new_world @ kf.T_world_cam
                pu, pv, pd = self._transfer(
                    imm.u[cand].astype(np.float64), imm.v[cand].astype(np.float64), d_est, T
                )
                inside = (
                    np.isfinite(pu) & np.isfinite(pv) & (pd > 0)
                    & (pu >= 0) & (pv >= 0) & (pu < self.width - 1) & (pv < self.height - 1)
                )
                xs = np.where(inside, pu * 0.5, -1).astype(np.int64)
                ys = np.where(inside, pv * 0.5, -1).astype(np.int64)
                take = spacing_select(dist, xs, ys, imm.point_type[cand].astype(np.float64),
                                      self.min_act_dist)
                sel = cand[take]
                kf.active.append(imm.u[sel], imm.v[sel], d_est[take])
                activated += int(sel.size)
                keep = np.ones(len(imm), bool)
                keep[sel] = False
            else:
                keep = np.ones(len(imm), bool)
            keep &= ~removal_mask(imm)
            kf.immature = imm.subset(keep)
        return activated

    def prune_out_of_view(self, newest: Keyframe, margin: float = 2.0) -> int:
        """Remove active points that leave the newest keyframe's view from the window.

        As DSO's ``flagPointsForRemoval``: with the BA and ``ba_marginalize`` on
        (``ba_marginalize_points``), the inliers among them are marginalised into the BA's
        prior first (:meth:`~flownorm_vo.backend.optimizer.WindowBA.marginalize_points`)
        and go to the map, the others are dropped; otherwise all move to the map. Keeping
        them would count against the point density and starve the tracker of visible
        points.
        """
        T_new_world = np.linalg.inv(newest.T_world_cam)
        leaving: dict[int, np.ndarray] = {}
        for kf in self.window:
            a = kf.active
            if kf is newest or len(a) == 0:
                continue
            u, v, d = self._transfer(a.u, a.v, a.idepth, T_new_world @ kf.T_world_cam)
            keep = (np.isfinite(u) & np.isfinite(v) & (d > 0) & (u >= margin) & (v >= margin)
                    & (u < self.width - 1 - margin) & (v < self.height - 1 - margin))
            if not keep.all():
                leaving[kf.frame_index] = ~keep
        if not leaving:
            return 0
        ba = getattr(self, "_ba", None)
        marg = None
        if ba is not None and getattr(self.cfg, "bundle_adjustment", True):
            marg = ba.marginalize_points(self.window, leaving)
        removed = 0
        for kf in self.window:
            gone = leaving.get(kf.frame_index)
            if gone is None:
                continue
            a = kf.active
            to_map = gone if marg is None else marg[kf.frame_index]
            self.map_points.append(self._world(kf)[to_map])
            keep = ~gone
            kf.active = ActivePoints(a.u[keep], a.v[keep], a.idepth[keep])
            removed += int(gone.sum())
        return removed

    def add_keyframe(self, kf: Keyframe) -> list[Keyframe]:
        """Insert a keyframe; return the keyframes that left the window."""
        self.window.append(kf)
        gone: list[Keyframe] = []
        while len(self.window) > self.cfg.max_keyframes:
            victim = self._choose_marginalized()
            if getattr(self, "_ba", None) is not None:  # fold it into the BA's prior
                self._ba.marginalize_frame(self.window, victim)
            self.window.remove(victim)
            gone.append(victim)
            self.map_points.append(self._world(victim))
        return gone

    def _choose_marginalized(self) -> Keyframe:
        """DSO's distance score: far from the newest keyframe, close to the others."""
        newest = self.window[-1]
        pos = [kf.T_world_cam[:3, 3] for kf in self.window]
        best, best_score = self.window[0], -math.inf
        for i, kf in enumerate(self.window[:-1]):
            d_new = float(np.linalg.norm(pos[i] - newest.T_world_cam[:3, 3]))
            s = sum(
                1.0 / (float(np.linalg.norm(pos[i] - pos[j])) + 1e-5)
                for j in range(len(self.window) - 1) if j != i
            )
            score = math.sqrt(d_new) * s
            if score > best_score:
                best, best_score = kf, score
        return best

    def optimize(self) -> None:
        """Window optimisation: photometric bundle adjustment (:mod:`flownorm_vo.backend`)."""
        if not getattr(self.cfg, "bundle_adjustment", True):
            return
        if getattr(self, "_ba", None) is None:
            from flownorm_vo.backend.optimizer import WindowBA

            self._ba = WindowBA(self.cfg, self.K)
        self._ba.optimize(self.window)


# --------------------------------------------------------------------------------------
# the system
# --------------------------------------------------------------------------------------


#: FlowInit fits its 6 pose parameters to every k-th level-0 tracking point (the dilated
#: set has ~9500 points at 640×480; 1 in 4, spatially uniform, costs 1 ms instead of 4)
FLOWINIT_STRIDE = 4


@dataclass
class TrackingReference:
    """What the tracking thread uses of the newest keyframe: a consistent snapshot.

    The mapping thread builds a new one (tracker with the projected depth map, copies of
    the keyframe's pose and brightness) and publishes it atomically, as DSO swaps its
    ``coarseTracker_forNewKF``.
    """

    keyframe: Keyframe
    T_world_ref: np.ndarray
    affine: np.ndarray
    tracker: CoarseTracker
    frame_index: int


@dataclass
class _MappingJob:
    pyramid: Pyramid
    T_world_cam: np.ndarray
    affine: np.ndarray
    is_keyframe: bool
    index: int
    timestamp: float
    exposure: float | None


class System:
    """Monocular DSO-style VO with FlowNorm / FlowInit; see the module docstring.

    ``cfg.system.mode``: ``deterministic`` tracks and maps every frame in order
    (reproducible; tests and evaluation), ``realtime`` maps in its own thread — tracking
    never waits on it and uses the newest published :class:`TrackingReference`, and flow
    arriving later than ``cfg.flow.budget_ms`` is skipped (the frame is tracked without
    FlowNorm and counted as late).
    """

    def __init__(
        self,
        cfg: Any,
        K: np.ndarray,
        width: int,
        height: int,
        flow_source: Any = None,
        sinks: Sink | None = None,
        external_flow: bool = False,
    ) -> None:
        """``external_flow``: every frame's flow comes as ``process(..., flow=...)`` (the
        ground-truth oracle), from :attr:`flow_host_index` to the frame."""
        self.cfg = cfg
        self.K = np.asarray(K, np.float64)
        self.width, self.height = int(width), int(height)
        self.method = cfg.method
        self.flow_source = flow_source
        if self.method in ("flownorm", "flowinit") and flow_source is None and not external_flow:
            raise ValueError(f"method {self.method!r} needs a flow source")
        self.realtime = cfg.system.mode == "realtime"
        self.sink = sinks or Sink()
        self.mapper = Mapper(cfg.mapping, self.K, self.width, self.height, cfg.seed)
        self.shells: list[FrameShell] = []
        self.keyframes_all: list[Keyframe] = []  # every keyframe ever made (poses refined by BA)
        self.losses = 0
        self.init_failures = 0
        self.flow_late = 0
        self.mapping_skipped = 0
        self.visuals = False  # per-frame points/residuals/flow for a viewer (costs ~1 ms)
        self.worker = None
        if flow_source is not None:
            from flownorm_vo.flow.worker import FlowWorker

            budget = cfg.flow.budget_ms if self.realtime else 1e9
            self.worker = FlowWorker(flow_source, budget_ms=budget)
        self.featuremetric = cfg.tracker.alignment == "featuremetric"
        self._extractor: Any = None
        self._features: dict[int, Any] = {}  # frame index → FeaturePyramid (newest few)
        self._features_lock = threading.Lock()
        if self.featuremetric:
            from flownorm_vo.features import make_feature_extractor

            self._extractor = make_feature_extractor(cfg.tracker.features)
        self._ref: TrackingReference | None = None
        self._ref_lock = threading.Lock()
        self._jobs: queue.Queue[_MappingJob | None] = queue.Queue()
        self._map_error: BaseException | None = None
        self._map_thread: threading.Thread | None = None
        if self.realtime:
            self._map_thread = threading.Thread(target=self._mapping_loop, name="mapping",
                                                daemon=True)
            self._map_thread.start()
        self._reset_state(anchor=np.eye(4))

    # ---------------------------------------------------------------- state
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
    def tracker(self) -> CoarseTracker:
        return self.reference.tracker

    @property
    def flow_host_index(self) -> int | None:
        """Frame the next frame's flow is wanted from: the reference keyframe, or the first
        frame of the initialisation (None before any frame)."""
        if self.initialized:
            return self.reference.frame_index
        return self._init_first[0] if self._init_first is not None else None

    # ---------------------------------------------------------------- frame loop
    def process(self, index: int, timestamp: float, image: np.ndarray,
                exposure: float | None = None, flow: FlowField | None = None) -> FrameResult:
        """Process one frame; ``flow`` overrides the configured source (oracle runs)."""
        self._raise_mapping_error()
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        if not self.initialized:
            pyr = self._pyramid(image, timings)
            result = self._initialize(index, timestamp, image, pyr, exposure, flow, timings)
        else:
            result = self._track(index, timestamp, image, exposure, flow, timings)
        result.timings_ms["frame"] = (time.perf_counter() - t0) * 1e3
        self.sink.on_frame(result)
        return result

    def _pyramid(self, image: np.ndarray, timings: dict[str, float]) -> Pyramid:
        t0 = time.perf_counter()
        pyr = Pyramid(np.ascontiguousarray(image, np.float32), self.K)
        timings["pyramid"] = (time.perf_counter() - t0) * 1e3
        return pyr

    def _submit_flow(self, index: int, image: np.ndarray, reference: int | None,
                     prior: MotionPrior | None = None) -> Any:
        if self.worker is None:
            return None
        return self.worker.submit(index, image, reference, prior)

    def _motion_prior(self, ref: TrackingReference, T_pred: np.ndarray) -> MotionPrior | None:
        """The flow the constant-motion prediction implies, from the reference's points."""
        pts = ref.tracker.points[0]
        if len(pts) == 0:
            return None
        return MotionPrior(pts[:, 0].copy(), pts[:, 1].copy(), pts[:, 2].copy(),
                           np.array(T_pred, dtype=np.float64), self.K,
                           (self.width, self.height), self.cfg.flow.prior_cell_px)

    def _wait_flow(self, fut: Any, timings: dict[str, float]) -> FlowField | None:
        if fut is None or self.worker is None:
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
            self._submit_flow(index, image, None)
            if self.worker is not None:
                self.worker.promote(index)
            timings["init"] = (time.perf_counter() - t0) * 1e3
            # the first frame of a (re)initialisation sits at the anchor pose
            return FrameResult(index, timestamp, self._anchor.copy(), "init", timings_ms=timings)
        assert self._init_first is not None
        first_index = self._init_first[0]
        fut = self._submit_flow(index, image, first_index if wants_flow else None)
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
            if self.worker is not None:
                self.worker.promote(index)
                self.worker.evict(first_index)
            return FrameResult(index, timestamp, self._anchor.copy(), "init",
                               timings_ms=timings, extra={"init_failure": res.reason})
        i0, t0s, pyr0, exp0 = self._init_first
        T_w_first = self._anchor.copy()
        T_w_second = T_w_first @ np.linalg.inv(res.T_second_first)
        aff0 = np.zeros(2)
        alpha = math.log(exposure / exp0) if exposure and exp0 else 0.0
        aff1 = np.array([alpha, 0.0])
        kf0 = Keyframe(i0, t0s, pyr0, T_w_first, aff0, self.mapper.new_immature(pyr0))
        pts = res.points
        kf0.active.append(pts[:, 0], pts[:, 1], pts[:, 2])
        kf0.immature = kf0.immature.subset(np.zeros(len(kf0.immature), bool))
        self._insert_keyframe(kf0)
        kf1 = Keyframe(index, timestamp, pyr, T_w_second, aff1, self.mapper.new_immature(pyr))
        self._insert_keyframe(kf1)
        if self.worker is not None:
            self.worker.promote(index)
        self.initialized = True
        self._last = FrameShell(index, timestamp, T_w_second, aff1, exposure)
        self._prelast = FrameShell(i0, t0s, T_w_first, aff0, exp0)
        self.shells.append(self._last)
        self._publish_reference()
        log.info("initialised on frames %d-%d (%s, rmse %.2f)", i0, index, res.method, res.rmse)
        return FrameResult(index, timestamp, T_w_second, "keyframe", rmse=res.rmse,
                           timings_ms=timings, extra={"initialized": True})

    def _insert_keyframe(self, kf: Keyframe) -> None:
        gone = self.mapper.add_keyframe(kf)
        for g in gone:
            log.debug("keyframe %d left the window", g.frame_index)
            if self.worker is not None:
                self.worker.evict(g.frame_index)
            g.release()
        self.keyframes_all.append(kf)
        self.sink.on_keyframes(self.keyframe_records())

    def keyframe_records(self) -> list[KeyframeRecord]:
        """Every keyframe's latest pose (the BA refines those still in the window)."""
        return [KeyframeRecord(k.frame_index, k.timestamp, k.T_world_cam.copy())
                for k in list(self.keyframes_all)]

    def _publish_reference(self) -> None:
        """Build the tracking reference of the newest keyframe and swap it in."""
        kf = self.mapper.window[-1]
        u, v, d = self.mapper.project_active_into(kf)
        if self.featuremetric:
            from flownorm_vo.frontend.feature_tracker import FeatureTracker

            tracker: CoarseTracker = FeatureTracker(self.cfg.tracker)
            tracker.set_reference(self._feature_pyramid(kf.frame_index, kf.pyramid), u, v, d)
        else:
            tracker = CoarseTracker(self.cfg.tracker)
            tracker.set_reference(kf.pyramid, u, v, d)
        ref = TrackingReference(kf, kf.T_world_cam.copy(), kf.affine.copy(), tracker,
                                kf.frame_index)
        with self._ref_lock:
            self._ref = ref

    def _feature_pyramid(self, index: int, pyr: Pyramid,
                         timings: dict[str, float] | None = None) -> Any:
        """The frame's feature pyramid (feature-metric alignment): computed once, the newest
        two kept so the keyframe a tracked frame becomes finds its features."""
        from flownorm_vo.features.pyramid import FeaturePyramid

        with self._features_lock:
            fp = self._features.get(index)
        if fp is None:
            t0 = time.perf_counter()
            fp = FeaturePyramid(pyr, self._extractor)
            if timings is not None:
                timings["features"] = (time.perf_counter() - t0) * 1e3
            with self._features_lock:
                self._features[index] = fp
                for old in sorted(self._features)[:-2]:
                    del self._features[old]
        return fp

    # ---------------------------------------------------------------- tracking
    def _track(self, index: int, timestamp: float, image: np.ndarray,
               exposure: float | None, flow: FlowField | None,
               timings: dict[str, float]) -> FrameResult:
        ref = self.reference
        if ref.frame_index != self._ref_seen:  # a new keyframe was published
            self._ref_seen = ref.frame_index
            self._kf_pending = False
            self._frames_since_kf = 0
            self._first_rmse = math.nan
            # lastCoarseRMSE carries over to the new reference (DSO sets 100 only at start):
            # the ladder then goes on past a first try that lands in a poor minimum
        assert self._last is not None
        T_last_ref = np.linalg.inv(self._last.T_world_cam) @ ref.T_world_ref
        T_prelast_last = None
        if self._prelast is not None:
            T_prelast_last = np.linalg.inv(self._prelast.T_world_cam) @ self._last.T_world_cam
        tries = trial_poses(T_last_ref, T_prelast_last, self.cfg.tracking.rotation_tries)
        fut = None
        if flow is None and self.method in ("flownorm", "flowinit"):
            prior = self._motion_prior(ref, tries[0]) if self.cfg.flow.motion_prior else None
            fut = self._submit_flow(index, image, ref.frame_index, prior)
        elif self.worker is not None:
            self._submit_flow(index, image, None)  # encoded once, in case it becomes a keyframe
        pyr = self._pyramid(image, timings)  # while the flow worker runs
        alpha0, beta0 = relative_affine(ref.affine, self._last.affine)
        if exposure and self._last.exposure:
            alpha0 += math.log(exposure / self._last.exposure)
        aff0 = (alpha0, beta0)

        if fut is not None:
            flow = self._wait_flow(fut, timings)
        use_flow = flow if self.method == "flownorm" else None
        tracker = ref.tracker
        wants_pose = self.method == "flowinit" or (
            self.method == "flownorm" and self.cfg.tracking.flownorm_flowinit)
        if wants_pose and flow is not None:
            from flownorm_vo.flownorm import flowinit_from_field

            pts = tracker.points[0][::FLOWINIT_STRIDE]
            fi = flowinit_from_field(flow, pts[:, :2], pts[:, 2], self.K,
                                     (self.width, self.height), T_init=tries[0])
            if fi.success:
                tries.insert(1, fi.T_target_host)

        target = self._feature_pyramid(index, pyr, timings) if self.featuremetric else pyr
        t0 = time.perf_counter()
        res: TrackResult = tracker.track(target, [(T, aff0) for T in tries], flow=use_flow,
                                         reference_rmse=self._last_rmse)
        timings["track"] = (time.perf_counter() - t0) * 1e3
        tc = self.cfg.tracking
        lost_rmse = tc.lost_rmse_features if self.featuremetric else tc.lost_rmse
        lost = (not res.success) or (not math.isfinite(res.rmse[0])) or not all(
            math.isfinite(x) for x in (res.flow_t, res.flow_rt)
        )
        # a black, corrupted or unrelated frame "converges" to a huge residual: a loss too
        if not lost and res.rmse[0] > max(lost_rmse, tc.lost_rmse_factor * self._good_rmse):
            lost = True
        if lost:
            return self._lose(index, timestamp, image, pyr, exposure, timings)

        T_world_cam = ref.T_world_ref @ np.linalg.inv(res.T_target_host)
        affine = compose_affine(ref.affine, float(res.affine[0]), float(res.affine[1]))
        shell = FrameShell(index, timestamp, T_world_cam, affine, exposure)
        self.shells.append(shell)
        self._prelast, self._last = self._last, shell
        self._last_rmse = float(res.achieved_rmse[0])
        self._good_rmse = float(res.rmse[0])
        self._frames_since_kf += 1
        if not math.isfinite(self._first_rmse):
            self._first_rmse = float(res.rmse[0])

        # DSO's brightness term uses the full host→target transfer, exposure included
        is_kf, why = needs_keyframe(
            self.cfg.keyframes, self.width, self.height, res.flow_t, res.flow_r, res.flow_rt,
            float(res.affine[0]), float(res.rmse[0]), self._first_rmse, self._frames_since_kf,
        )
        if is_kf and self._kf_pending:
            is_kf, why = False, ""  # as DSO: no new keyframe until the last one is mapped
        if is_kf:
            self._kf_pending = self.realtime
            if self.worker is not None:
                self.worker.promote(index)
        job = _MappingJob(pyr, T_world_cam, affine, is_kf, index, timestamp, exposure)
        t0 = time.perf_counter()
        if self.realtime:
            self._jobs.put(job)
        else:
            self._map(job)
        timings["mapping"] = (time.perf_counter() - t0) * 1e3
        extra: dict[str, Any] = {"keyframe_reason": why, "trial": res.trial_index,
                                 "trials_run": res.trials_run}
        if self.visuals:
            extra.update(self._visuals(res, pyr, tracker, flow, use_flow is not None))
        return FrameResult(
            index, timestamp, T_world_cam, "keyframe" if is_kf else "tracked",
            rmse=float(res.rmse[0]), inlier_ratio=float(res.inlier_fraction),
            timings_ms=timings, flow_used=bool(res.flownorm_used), extra=extra,
        )

    # ---------------------------------------------------------------- mapping
    def _map(self, job: _MappingJob) -> None:
        """Refine immature points with a tracked frame; make it a keyframe if asked."""
        self.mapper.trace_all(job.pyramid, job.T_world_cam, job.affine)
        if not job.is_keyframe:
            return
        kf = Keyframe(job.index, job.timestamp, job.pyramid, job.T_world_cam, job.affine,
                      self.mapper.new_immature(job.pyramid))
        self._insert_keyframe(kf)
        self.mapper.prune_out_of_view(kf)
        self.mapper.activate(kf)
        self.mapper.optimize()
        self._publish_reference()

    def _mapping_loop(self) -> None:
        """Mapping thread: keyframes always, of the other frames only the newest waiting."""
        while True:
            job = self._jobs.get()
            if job is None:
                self._jobs.task_done()
                return
            try:
                if not job.is_keyframe and not self._jobs.empty():
                    self.mapping_skipped += 1  # a newer frame waits: trace with that one
                else:
                    self._map(job)
            except BaseException as exc:  # surfaces in the tracking thread
                self._map_error = exc
            finally:
                self._jobs.task_done()

    def _drain(self) -> None:
        """Wait until the mapping thread has handled every queued frame."""
        if self.realtime:
            self._jobs.join()
        self._raise_mapping_error()

    def _raise_mapping_error(self) -> None:
        if self._map_error is not None:
            exc, self._map_error = self._map_error, None
            raise exc

    def _visuals(self, res: TrackResult, pyr: Pyramid, tracker: CoarseTracker,
                 flow: FlowField | None, flownorm: bool) -> dict[str, Any]:
        """Tracked points, their residuals and FlowNorm factors for the viewer (level 0 / the
        coarsest FlowNorm level), evaluated at the final pose."""
        from flownorm_vo.kernels.flownorm import flownorm_factors
        from flownorm_vo.kernels.image import sample_bilinear3

        out: dict[str, Any] = {"image": pyr.images[0]}
        a, b = math.exp(float(res.affine[0])), float(res.affine[1])
        for lvl in (0, pyr.n_levels - 1):
            pts = tracker.points[lvl]
            if len(pts) == 0:
                continue
            Kl = pyr.K[lvl]
            pu, pv, _ = Mapper._transfer_with(np.linalg.inv(Kl), Kl, pts[:, 0], pts[:, 1],
                                              pts[:, 2], res.T_target_host)
            ok = np.isfinite(pu) & np.isfinite(pv)
            pu, pv, pts = pu[ok], pv[ok], pts[ok]
            hit = sample_bilinear3(pyr.img3[lvl], pu, pv)
            e = hit[:, 0] - (a * pts[:, 3] + b)
            good = np.isfinite(e)
            if lvl == 0:
                out["points_uv"] = np.stack([pu[good], pv[good]], axis=1)
                out["residuals"] = np.abs(e[good])
            elif flownorm and flow is not None:
                size = (self.width, self.height)
                fu, fv = flow.positions_at_level(pts[good, 0].copy(), pts[good, 1].copy(), lvl,
                                                 size)
                out["flownorm_factors"] = flownorm_factors(
                    e[good], hit[good, 1], hit[good, 2], pu[good], pv[good],
                    np.asarray(fu, np.float64), np.asarray(fv, np.float64),
                    float(flow.sigma_at_level(lvl, size)))
                out["flownorm_uv"] = np.stack([pu[good], pv[good]], axis=1)
                out["flownorm_level"] = lvl
        if flow is not None:
            out["flow"] = flow.flow
        return out

    def _lose(self, index: int, timestamp: float, image: np.ndarray, pyr: Pyramid,
              exposure: float | None, timings: dict[str, float]) -> FrameResult:
        """Tracking lost: report it, drop the window, restart initialisation here."""
        self._drain()
        self.losses += 1
        anchor = self._last.T_world_cam.copy() if self._last is not None else np.eye(4)
        for kf in self.mapper.window:
            self.mapper.map_points.append(self.mapper._world(kf))
            if self.worker is not None:
                self.worker.evict(kf.frame_index)
            kf.release()
        self.sink.on_reset(index, "tracking lost")
        log.warning("frame %d: tracking lost; re-initialising", index)
        self._reset_state(anchor)
        self._initialize(index, timestamp, image, pyr, exposure, None, timings)
        return FrameResult(index, timestamp, None, "lost", timings_ms=timings)

    def finish(self, status: str = "finished", error: str | None = None) -> dict[str, Any]:
        """Stop the threads, give the final keyframes and map to the sinks; return counters."""
        map_error = None
        if self._map_thread is not None:
            self._jobs.put(None)
            self._map_thread.join(timeout=120.0)
            self._map_thread = None
            map_error, self._map_error = self._map_error, None
        if self.worker is not None:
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
            "mapping_skipped": self.mapping_skipped,
            "mode": self.cfg.system.mode,
        }
