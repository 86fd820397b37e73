"""File sinks: the run folder a user takes into other tools.

``trajectory.txt`` gets one line per tracked frame the moment it is tracked (flushed),
so a crash or Ctrl-C keeps everything up to that frame. ``keyframes.txt``,
``points.ply`` and ``summary.json`` are rewritten when the window changes and at the
end; the summary always says how and where the run stopped. ``points.ply`` is coloured by
height (blue low → red high) so that it reads at a glance in MeshLab / CloudCompare.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from flownorm_vo.output.base import FrameResult, KeyframeRecord, Sink
from flownorm_vo.output.flowviz import scalar_to_color
from flownorm_vo.output.health import WARN_RATIO, RmseRise
from flownorm_vo.trajectory import Trajectory, TrajectoryWriter, write_tum


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of (N, 3) points with optional (N, 3) uint8 colours."""
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    n = pts.shape[0]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}",
              "property float x", "property float y", "property float z"]
    if colors is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
        dtype = np.dtype([("p", "<f4", 3), ("c", "u1", 3)])
        rec = np.empty(n, dtype=dtype)
        rec["p"] = pts
        rec["c"] = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        body = rec.tobytes()
    else:
        body = pts.astype("<f4").tobytes()
    header.append("end_header")
    Path(path).write_bytes(("\n".join(header) + "\n").encode("ascii") + body)


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read back a PLY written by :func:`write_ply`: ((N, 3) float32 points, (N, 3) uint8
    colours or None)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    n = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    has_color = any("red" in h for h in header)
    if has_color:
        dtype = np.dtype([("p", "<f4", 3), ("c", "u1", 3)])
        rec = np.frombuffer(data[end:], dtype=dtype, count=n)
        return rec["p"].copy(), rec["c"].copy()
    return np.frombuffer(data[end:], dtype="<f4", count=3 * n).reshape(n, 3).copy(), None


def read_ply_points(path: str | Path) -> np.ndarray:
    """Read back the (N, 3) positions of a PLY written by :func:`write_ply`."""
    return read_ply(path)[0]


def height_colors(points_world: np.ndarray) -> np.ndarray:
    """(N, 3) world points → (N, 3) uint8 RGB by height, blue (low) → red (high).

    Convention: the VO world is the first camera's frame (x right, y down, z forward), so
    height is −y; the colour range spans the 2nd..98th percentile (robust to outliers).
    """
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    if not len(pts):
        return np.zeros((0, 3), np.uint8)
    h = -pts[:, 1]
    finite = h[np.isfinite(h)]
    if not finite.size:
        return np.full((len(pts), 3), 128, np.uint8)
    lo, hi = np.percentile(finite, [2.0, 98.0])
    return scalar_to_color(h, float(lo), float(hi), "rainbow")


class RunFolderSink(Sink):
    """Writes trajectory.txt (incrementally), keyframes.txt, points.ply and summary.json."""

    def __init__(self, out_dir: str | Path, save_points: bool = True,
                 rmse_warn_ratio: float = WARN_RATIO) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.save_points = save_points
        self._writer = TrajectoryWriter(self.out_dir / "trajectory.txt")
        self._t0 = time.perf_counter()
        self.summary: dict[str, Any] = {
            "status": "running",
            "frames": 0,
            "frames_tracked": 0,
            "keyframes": 0,
            "losses": 0,
            "resets": [],
            "last_frame": None,
        }
        self._timing_sums: dict[str, float] = {}
        self._timing_counts: dict[str, int] = {}
        self._flow_frames = 0
        self.rmse_rise = RmseRise(warn_ratio=rmse_warn_ratio)

    def on_start(self, info: dict[str, Any]) -> None:
        self.summary.update({k: v for k, v in info.items() if _json_safe(v)})
        self._write_summary()

    def on_frame(self, result: FrameResult) -> None:
        s = self.summary
        s["frames"] += 1
        s["last_frame"] = result.index
        if result.status == "lost":
            s["losses"] += 1
        if result.T_world_cam is not None and result.status != "lost":
            self._writer.append(result.timestamp, result.T_world_cam)
            s["frames_tracked"] += 1
        if result.status in ("tracked", "keyframe"):
            self.rmse_rise.add(result.index, float(result.rmse))
        if result.flow_used:
            self._flow_frames += 1
        for k, v in result.timings_ms.items():
            self._timing_sums[k] = self._timing_sums.get(k, 0.0) + float(v)
            self._timing_counts[k] = self._timing_counts.get(k, 0) + 1

    def on_keyframes(
        self,
        keyframes: list[KeyframeRecord],
        points_world: np.ndarray | None = None,
        final: bool = False,
    ) -> None:
        self.summary["keyframes"] = len(keyframes)
        if keyframes:
            traj = Trajectory(
                np.array([k.timestamp for k in keyframes], dtype=np.float64),
                np.stack([k.T_world_cam for k in keyframes]).astype(np.float64),
            )
            write_tum(self.out_dir / "keyframes.txt", traj)
        if final and self.save_points and points_world is not None and len(points_world):
            pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
            pts = pts[np.all(np.isfinite(pts), axis=1)]
            write_ply(self.out_dir / "points.ply", pts, height_colors(pts))

    def on_reset(self, frame_index: int, reason: str) -> None:
        self.summary["resets"].append({"frame": frame_index, "reason": reason})
        self.rmse_rise.new_map()
        self._write_summary()

    def close(self, status: str, error: str | None = None) -> None:
        self._writer.close()
        elapsed = time.perf_counter() - self._t0
        s = self.summary
        s["status"] = status
        if error:
            s["error"] = error
        s["wall_time_s"] = elapsed
        s["fps"] = s["frames"] / elapsed if elapsed > 0 else math.nan
        s["frames_with_flow"] = self._flow_frames
        s["timing_ms_per_frame"] = {
            k: self._timing_sums[k] / self._timing_counts[k] for k in self._timing_sums
        }
        s["timing_frames"] = dict(self._timing_counts)  # frames each stage ran on
        s["tracking_rmse"] = self.rmse_rise.report()
        warning = self.rmse_rise.warning()
        if warning:
            s["warnings"] = [*s.get("warnings", []), warning]
        self._write_summary()

    def _write_summary(self) -> None:
        path = self.out_dir / "summary.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.summary, indent=2, default=_json_default))
        tmp.replace(path)


def _json_safe(v: Any) -> bool:
    try:
        json.dumps(v, default=_json_default)
    except (TypeError, ValueError):
        return False
    return True


def _json_default(v: Any) -> Any:
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(type(v).__name__)
