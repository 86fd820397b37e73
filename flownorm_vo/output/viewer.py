"""Live viewing of a run in rerun (rerun-sdk 0.41): the only module that calls ``rr.*``.

The rerun API moves between releases (``connect``/``serve`` became ``connect_grpc``/
``serve_grpc``, ``Scalar`` became ``Scalars``, ``set_time_sequence`` became
``set_time``), so every call lives here; reference.md §5 lists what 0.41 has.

The sink is off the tracking thread's critical path: the callbacks only copy the
arrays they need and put a message on a queue; a background thread converts and logs.
Frames are dropped (and counted) when ``queue_size`` frames are already waiting;
start, keyframe, reset and close messages are never dropped.

Entity layout (one timeline ``frame``, sequence = frame index):

    world                       ViewCoordinates RDF (static)
    world/ground_truth          LineStrips3D (static), when the dataset has one
    world/trajectory            LineStrips3D of the estimated camera centres so far
    world/camera                Transform3D (camera-to-world) + Pinhole (static, RDF)
    world/camera/image          the current image (JPEG)
    world/camera/tracked        Points2D of tracked points, coloured by |residual|
    world/camera/flownorm       Points2D at the FlowNorm factor positions, coloured by s
    flow/image                  the predicted flow, Middlebury colours
    world/keyframes             Points3D of keyframe centres
    world/keyframes/frustums    LineStrips3D, one small frustum per keyframe
    world/points/active         Points3D of the active window's points
    world/points/map            Points3D of every point seen (voxel-deduplicated)
    plots/rmse, plots/inlier_ratio, plots/time_ms/<key>, plots/flow_ms/<key>   Scalars
    log/events                  TextLog (resets, end of run)

Convention: pixel positions arrive in DSO's convention (pixel (0, 0) is the sample at
integer coordinate (0, 0)); rerun puts pixel (0, 0)'s centre at (0.5, 0.5), so 0.5 is
added to 2-D positions and to the principal point of the logged Pinhole.
"""

from __future__ import annotations

import collections
import logging
import os
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np

from flownorm_vo.errors import ConfigError
from flownorm_vo.geometry.transforms import rot_to_quat
from flownorm_vo.output.base import FrameResult, KeyframeRecord, Sink
from flownorm_vo.output.flowviz import flow_to_color, scalar_to_color

log = logging.getLogger(__name__)

MODES = ("spawn", "save", "connect", "serve")
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"
_URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")
_FRAME_KEYS = ("image", "points_uv", "residuals", "flow", "flownorm_factors", "flownorm_uv")


def parse_viewer_spec(spec: str) -> tuple[str, str | None]:
    """Split a CLI viewer spec into (mode, target).

    Accepted: ``spawn``, ``save:FILE.rrd``, ``connect`` or ``connect:URL``, ``serve`` or
    ``serve:GRPC_PORT``. Raises ConfigError for anything else.
    """
    mode, sep, target = spec.partition(":")
    mode = mode.strip().lower()
    if mode not in MODES:
        raise ConfigError(f"viewer: unknown mode {mode!r} (expected one of {', '.join(MODES)})")
    return mode, (target if sep and target else None)


def has_display() -> bool:
    """Whether a native viewer window can open: always on macOS/Windows, on other systems
    only with an X11 or Wayland display (else rerun's spawn fails after ~10 s of gRPC
    retries)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


@dataclass
class ViewerStats:
    """Counters of a RerunSink: what arrived, what was logged, what was dropped."""

    frames_received: int = 0
    frames_logged: int = 0
    frames_dropped: int = 0
    errors: int = 0


class _Mailbox:
    """FIFO between the caller and the logging thread; bounded for droppable messages only."""

    def __init__(self, max_droppable: int) -> None:
        self._items: collections.deque[tuple[str, Any, bool]] = collections.deque()
        self._cond = threading.Condition()
        self._droppable = 0
        self._max = max(1, int(max_droppable))

    def put(self, kind: str, payload: Any, droppable: bool) -> bool:
        """Append a message; a droppable one is refused (False) when the bound is reached."""
        with self._cond:
            if droppable:
                if self._droppable >= self._max:
                    return False
                self._droppable += 1
            self._items.append((kind, payload, droppable))
            self._cond.notify()
        return True

    def has_room(self) -> bool:
        """Whether a droppable message would be accepted now (a cheap pre-check)."""
        return self._droppable < self._max

    def get(self) -> tuple[str, Any]:
        """Block until a message is there and return it."""
        with self._cond:
            while not self._items:
                self._cond.wait()
            kind, payload, droppable = self._items.popleft()
            if droppable:
                self._droppable -= 1
        return kind, payload


class RerunSink(Sink):
    """Streams a run to the rerun viewer or an .rrd file from a background thread.

    mode: "spawn" (start a local viewer), "save" (target = .rrd path), "connect" (target =
    gRPC URL, default ``rerun+http://127.0.0.1:9876/proxy``) or "serve" (gRPC server plus
    the web viewer, target = optional gRPC port). Uses its own ``rr.RecordingStream``,
    never the global one, so several sinks (and tests) can coexist.

    queue_size: frames allowed to wait for the logging thread before new ones are
    dropped. jpeg_quality: None logs raw images. residual_scale: |residual| drawn fully
    red. map_voxel: voxel edge of the accumulated map (world units); None picks 0.5 % of
    the first cloud's spread. flow_max_width: the flow image is subsampled (integer
    stride) to at most this width before colouring, which is the costliest conversion.
    """

    def __init__(
        self,
        mode: str,
        target: str | None = None,
        app_id: str = "flownorm-vo",
        *,
        recording_id: str | None = None,
        queue_size: int = 8,
        jpeg_quality: int | None = 85,
        residual_scale: float = 18.0,
        map_voxel: float | None = None,
        flow_max_width: int = 320,
        web_port: int | None = None,
        open_browser: bool = False,
    ) -> None:
        if mode not in MODES:
            raise ConfigError(f"viewer: unknown mode {mode!r} (expected one of {', '.join(MODES)})")
        if mode == "spawn" and not has_display():
            raise ConfigError("viewer: --rerun spawn needs a display (DISPLAY and "
                              "WAYLAND_DISPLAY are unset); use --rerun save:FILE.rrd or "
                              "--rerun serve and open it elsewhere")
        import rerun as rr

        self.mode = mode
        self.stats = ViewerStats()
        self.url: str | None = None
        self.web_url: str | None = None
        self._jpeg_quality = jpeg_quality
        self._residual_scale = float(residual_scale)
        self._map_voxel = map_voxel
        self._flow_max_width = max(1, int(flow_max_width))
        self._rec = rr.RecordingStream(app_id, recording_id=recording_id)
        blueprint = default_blueprint()
        if mode == "save":
            if not target:
                raise ConfigError("viewer: mode 'save' needs a target .rrd path")
            path = Path(target)
            path.parent.mkdir(parents=True, exist_ok=True)
            try:
                self._rec.save(path, default_blueprint=blueprint)
            except RuntimeError as exc:
                raise ConfigError(f"viewer: cannot write {path}: {exc}") from exc
            self.url = str(path)
        elif mode == "connect":
            url = target or DEFAULT_CONNECT_URL
            if not url.startswith(_URL_SCHEMES) or not url.rstrip("/").endswith("/proxy"):
                raise ConfigError(
                    f"viewer: bad gRPC URL {url!r} (expected e.g. {DEFAULT_CONNECT_URL})"
                )
            self._rec.connect_grpc(url, default_blueprint=blueprint)
            self.url = url
        elif mode == "spawn":
            self._rec.spawn(default_blueprint=blueprint)
        else:  # serve
            grpc_port = int(target) if target else None
            self.url = self._rec.serve_grpc(grpc_port=grpc_port, default_blueprint=blueprint)
            rr.serve_web_viewer(web_port=web_port, open_browser=open_browser, connect_to=self.url)
            self.web_url = f"http://localhost:{web_port or 9090}/?url={quote(self.url, safe='')}"
            log.info("rerun web viewer at %s", self.web_url)

        # State owned by the logging thread.
        self._K: np.ndarray | None = None
        self._size: tuple[int, int] | None = None
        self._strips: list[list[np.ndarray]] = [[]]
        self._last_index = 0
        self._map_keys = np.zeros(0, np.int64)
        self._map_pts = np.zeros((0, 3), np.float64)
        self._window: set[int] = set()

        self._box = _Mailbox(queue_size)
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="rerun-sink", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- caller side

    def on_start(self, info: dict[str, Any]) -> None:
        """Queue the static scene: view coordinates, pinhole, ground truth, plot styles."""
        gt = info.get("ground_truth")
        payload = {
            "K": None if info.get("K") is None else np.array(info["K"], dtype=np.float64),
            "width": info.get("width"),
            "height": info.get("height"),
            "gt_positions": None if gt is None else np.array(gt.positions, dtype=np.float64),
        }
        self._box.put("start", payload, droppable=False)

    def on_frame(self, result: FrameResult) -> None:
        """Queue one frame (copies of its arrays), or count it dropped when the queue is full."""
        self.stats.frames_received += 1
        if not self._box.has_room():
            self.stats.frames_dropped += 1
            return
        extra = result.extra
        snap: dict[str, Any] = {}
        for key in _FRAME_KEYS:
            value = extra.get(key)
            if value is None:
                continue
            if key == "flow":
                if not isinstance(value, np.ndarray):
                    value = getattr(value, "flow", None)
                if value is None or value.ndim != 3 or value.shape[2] != 2:
                    continue
                stride = -(-value.shape[1] // self._flow_max_width)  # copy only what is shown
                value = value[::stride, ::stride]
            snap[key] = np.array(value, copy=True)
        if "flownorm_level" in extra:
            snap["flownorm_level"] = int(extra["flownorm_level"])
        payload = (
            result.index,
            None if result.T_world_cam is None else np.array(result.T_world_cam, dtype=np.float64),
            float(result.rmse),
            float(result.inlier_ratio),
            dict(result.timings_ms),
            snap,
        )
        if not self._box.put("frame", payload, droppable=True):
            self.stats.frames_dropped += 1

    def on_keyframes(
        self,
        keyframes: list[KeyframeRecord],
        points_world: np.ndarray | None = None,
        final: bool = False,
    ) -> None:
        """Queue keyframe poses and the active cloud (never dropped)."""
        poses = (
            np.stack([np.asarray(k.T_world_cam, dtype=np.float64) for k in keyframes])
            if keyframes
            else np.zeros((0, 4, 4))
        )
        ids = [int(k.frame_index) for k in keyframes]
        pts = None
        if points_world is not None:
            pts = np.array(points_world, dtype=np.float64).reshape(-1, 3)
        self._box.put("keyframes", (ids, poses, pts, bool(final)), droppable=False)

    def on_reset(self, frame_index: int, reason: str) -> None:
        """Queue a warning TextLog entry; the trajectory strip restarts after a reset."""
        self._box.put("reset", (int(frame_index), str(reason)), droppable=False)

    def close(self, status: str, error: str | None = None, timeout_s: float = 30.0) -> None:
        """Log the end of the run, wait for the queue to drain, flush and disconnect."""
        if self._closed:
            return
        self._closed = True
        self._box.put("close", (str(status), error), droppable=False)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("rerun sink: logging thread did not finish within %.0f s", timeout_s)
        try:
            self._rec.flush(timeout_sec=timeout_s)
            self._rec.disconnect()
        except Exception as exc:  # a viewer that went away must not fail the run
            log.warning("rerun sink: flush/disconnect failed: %s", exc)
        if self.stats.frames_dropped:
            log.info(
                "rerun sink: dropped %d of %d frames (viewer slower than tracking)",
                self.stats.frames_dropped,
                self.stats.frames_received,
            )

    # -------------------------------------------------------------- logging thread

    def _run(self) -> None:
        while True:
            kind, payload = self._box.get()
            self._safe(getattr(self, "_log_" + kind), payload)
            if kind == "close":
                return

    def _safe(self, fn: Any, payload: Any) -> None:
        try:
            fn(payload)
        except Exception:  # logging must never take the VO down
            self.stats.errors += 1
            if self.stats.errors <= 3:
                log.exception("rerun sink: logging failed")

    def _log_start(self, p: dict[str, Any]) -> None:
        import rerun as rr

        rec = self._rec
        rec.log("world", rr.ViewCoordinates.RDF, static=True)
        if p["K"] is not None and p["width"] and p["height"]:
            K = p["K"].copy()
            K[0, 2] += 0.5  # DSO pixel centres → rerun pixel centres
            K[1, 2] += 0.5
            self._K = p["K"]
            self._size = (int(p["width"]), int(p["height"]))
            rec.log(
                "world/camera",
                rr.Pinhole(
                    image_from_camera=K,
                    resolution=[self._size[0], self._size[1]],
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=0.2,
                ),
                static=True,
            )
        gt = p["gt_positions"]
        if gt is not None:
            gt = gt[np.all(np.isfinite(gt), axis=1)]
            if len(gt) >= 2:
                rec.log(
                    "world/ground_truth",
                    rr.LineStrips3D([gt], colors=[[120, 120, 120]], radii=[0.003]),
                    static=True,
                )
        styles = {
            "plots/rmse": ("RMSE", [220, 80, 40]),
            "plots/inlier_ratio": ("inlier share", [40, 160, 80]),
        }
        for path, (name, color) in styles.items():
            rec.log(path, rr.SeriesLines(names=[name], colors=[color]), static=True)

    def _log_frame(self, p: tuple[Any, ...]) -> None:
        import rerun as rr

        index, T_world_cam, rmse, inlier_ratio, timings, extra = p
        rec = self._rec
        self._last_index = index
        rec.set_time("frame", sequence=index)
        if T_world_cam is not None and np.all(np.isfinite(T_world_cam)):
            rec.log(
                "world/camera",
                rr.Transform3D(
                    translation=T_world_cam[:3, 3],
                    quaternion=rr.Quaternion(xyzw=rot_to_quat(T_world_cam[:3, :3])),
                ),
            )
            self._strips[-1].append(T_world_cam[:3, 3].copy())
            strips = [np.asarray(s) for s in self._strips if len(s) >= 2]
            if strips:
                rec.log("world/trajectory", rr.LineStrips3D(strips, colors=[[40, 120, 230]]))
        image = extra.get("image")
        if image is not None:
            u8 = np.clip(image, 0.0, 255.0).astype(np.uint8) if image.dtype != np.uint8 else image
            img = rr.Image(u8)
            if self._jpeg_quality is not None:
                img = img.compress(jpeg_quality=self._jpeg_quality)
            rec.log("world/camera/image", img)
        uv = extra.get("points_uv")
        if uv is not None:
            uv = uv.reshape(-1, 2)
            res = extra.get("residuals")
            if res is not None and res.size == len(uv):
                colors = scalar_to_color(np.abs(res), 0.0, self._residual_scale, "quality")
            else:
                colors = np.full((len(uv), 3), 230, np.uint8)
            rec.log("world/camera/tracked", rr.Points2D(uv + 0.5, colors=colors, radii=[1.5]))
        flow = extra.get("flow")
        if flow is not None:
            rec.log("flow/image", rr.Image(flow_to_color(flow)))
        factors = extra.get("flownorm_factors")
        fuv = extra.get("flownorm_uv")
        if factors is not None and fuv is not None and factors.size == fuv.size // 2:
            fuv = fuv.reshape(-1, 2).astype(np.float64)
            level = extra.get("flownorm_level", 0)
            if level:  # DSO pyramid: u_0 = (u_l + 0.5)·2^l − 0.5
                fuv = (fuv + 0.5) * float(2**level) - 0.5
            colors = scalar_to_color(1.0 - factors.reshape(-1), 0.0, 1.0, "quality")
            rec.log("world/camera/flownorm", rr.Points2D(fuv + 0.5, colors=colors, radii=[2.0]))
        if np.isfinite(rmse):
            rec.log("plots/rmse", rr.Scalars(rmse))
        if np.isfinite(inlier_ratio):
            rec.log("plots/inlier_ratio", rr.Scalars(inlier_ratio))
        for key, value in timings.items():
            group = "flow_ms" if "flow" in key.lower() else "time_ms"
            rec.log(f"plots/{group}/{_entity_part(key)}", rr.Scalars(float(value)))
        self.stats.frames_logged += 1

    def _log_keyframes(self, p: tuple[list[int], np.ndarray, np.ndarray | None, bool]) -> None:
        import rerun as rr

        ids, poses, pts, final = p
        marginalised = bool(self._window - set(ids))  # a keyframe left the window
        self._window = set(ids)
        rec = self._rec
        rec.set_time("frame", sequence=self._last_index)
        if len(poses):
            centres = poses[:, :3, 3]
            rec.log(
                "world/keyframes",
                rr.Points3D(centres, colors=[[250, 170, 30]], radii=[0.01]),
            )
            if self._K is not None and self._size is not None:
                depth = _frustum_depth(centres)
                strips = _frustum_strips(poses, self._K, self._size, depth)
                rec.log(
                    "world/keyframes/frustums",
                    rr.LineStrips3D(strips, colors=[[250, 170, 30]], radii=[0.002]),
                )
        if pts is not None:
            pts = pts[np.all(np.isfinite(pts), axis=1)]
            rec.log("world/points/active", rr.Points3D(pts, colors=_height_colors(pts),
                                                        radii=[0.004]))
            self._accumulate(pts)
        if final or marginalised:
            self._log_map()

    def _accumulate(self, pts: np.ndarray) -> None:
        """Add points to the map keeping one per voxel (the newest), so that points the
        window keeps refining do not pile up; marginalised points stay as they were."""
        if not len(pts):
            return
        if self._map_voxel is None:
            spread = float(np.median(np.linalg.norm(pts - np.median(pts, axis=0), axis=1)))
            self._map_voxel = max(spread * 0.005, 1e-9)
        cells = np.floor(pts / self._map_voxel).astype(np.int64) & 0x1FFFFF  # 21 bits per axis
        keys = (cells[:, 0] << 42) | (cells[:, 1] << 21) | cells[:, 2]
        all_keys = np.concatenate([keys, self._map_keys])
        all_pts = np.concatenate([pts, self._map_pts])
        self._map_keys, first = np.unique(all_keys, return_index=True)  # first = newest
        self._map_pts = all_pts[first]

    def _log_map(self) -> None:
        import rerun as rr

        if not len(self._map_pts):
            return
        pts = self._map_pts
        self._rec.log("world/points/map", rr.Points3D(pts, colors=_height_colors(pts),
                                                       radii=[0.003]))

    def _log_reset(self, p: tuple[int, str]) -> None:
        import rerun as rr

        frame_index, reason = p
        self._rec.set_time("frame", sequence=frame_index)
        self._rec.log("log/events", rr.TextLog(f"reset at frame {frame_index}: {reason}",
                                               level=rr.TextLogLevel.WARN))
        if self._strips[-1]:
            self._strips.append([])

    def _log_close(self, p: tuple[str, str | None]) -> None:
        import rerun as rr

        status, error = p
        self._rec.set_time("frame", sequence=self._last_index)
        level = rr.TextLogLevel.INFO if status == "finished" else rr.TextLogLevel.ERROR
        text = f"run {status}" + (f": {error}" if error else "")
        if self.stats.frames_dropped:
            text += f" ({self.stats.frames_dropped} frames not shown: viewer queue full)"
        self._rec.log("log/events", rr.TextLog(text, level=level))


def default_blueprint() -> Any:
    """3-D world view, image / flow / FlowNorm views, and the time-series plots."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="world"),
            rrb.Vertical(
                rrb.Spatial2DView(
                    origin="world/camera",
                    contents=["$origin/image", "$origin/tracked"],
                    name="image + tracked points",
                ),
                rrb.Spatial2DView(origin="flow", name="predicted flow"),
                rrb.Spatial2DView(
                    origin="world/camera",
                    contents=["$origin/image", "$origin/flownorm"],
                    name="FlowNorm factors",
                ),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="plots/rmse", name="tracking RMSE"),
                rrb.TimeSeriesView(origin="plots/inlier_ratio", name="inlier share"),
                rrb.TimeSeriesView(origin="plots/flow_ms", name="flow latency (ms)"),
                rrb.TimeSeriesView(origin="plots/time_ms", name="frame time (ms)"),
                rrb.TextLogView(origin="log", name="events"),
            ),
            column_shares=[3, 2, 2],
        ),
        collapse_panels=True,
    )


def _entity_part(name: str) -> str:
    """A timing key as one entity-path part (letters, digits, '_', '-')."""
    return "".join(c if c.isalnum() or c in "_-" else "_" for c in name) or "_"


def _height_colors(pts: np.ndarray) -> np.ndarray:
    """(N,3) colours by height; Convention: world is RDF, so height is −y."""
    if not len(pts):
        return np.zeros((0, 3), np.uint8)
    h = -pts[:, 1]
    lo, hi = np.percentile(h, [2.0, 98.0])
    return scalar_to_color(h, float(lo), float(hi), "rainbow")


def _frustum_depth(centres: np.ndarray | None) -> float:
    """Frustum size: half the median keyframe spacing (monocular scale is arbitrary)."""
    if centres is None or len(centres) < 2:
        return 0.1
    step = float(np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1)))
    return step * 0.5 if step > 0 else 0.1


def _frustum_strips(
    poses: np.ndarray, K: np.ndarray, size: tuple[int, int], depth: float
) -> list[np.ndarray]:
    """Four line strips per camera outlining its frustum at ``depth``, in world coordinates.

    poses: (M,4,4) T_world_cam; K in DSO's pixel convention; size (width, height).
    """
    w, h = size
    corners_px = np.array([[-0.5, -0.5, 1], [w - 0.5, -0.5, 1], [w - 0.5, h - 0.5, 1],
                           [-0.5, h - 0.5, 1]], dtype=np.float64)
    rays = corners_px @ np.linalg.inv(K).T * depth  # (4,3) camera frame
    strips: list[np.ndarray] = []
    for T in poses:
        c = T[:3, 3]
        p = rays @ T[:3, :3].T + c
        strips += [np.stack([c, p[0], p[1], c]), np.stack([c, p[2], p[3], c]),
                   np.stack([p[1], p[2]]), np.stack([p[3], p[0]])]
    return strips

