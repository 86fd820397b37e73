"""Rerun sink (recorded to .rrd and read back with rerun's own reader) and flow colours."""

from __future__ import annotations

import threading
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from flownorm_vo.errors import ConfigError
from flownorm_vo.output.base import FrameResult, KeyframeRecord
from flownorm_vo.output.flowviz import flow_to_color, scalar_to_color
from flownorm_vo.trajectory import Trajectory

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from flownorm_vo.output.viewer import RerunSink, parse_viewer_spec  # noqa: E402

W, H = 64, 48
K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])


def _pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    c, s = np.cos(0.1 * x), np.sin(0.1 * x)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    return T


def _frame(i: int, rng: np.random.Generator, full: bool = True) -> FrameResult:
    if not full:  # initialising: no pose, no extras
        return FrameResult(i, 0.1 * i, None, "init")
    n = 30
    extra = {
        "image": rng.uniform(0, 300, (H, W)).astype(np.float32),
        "points_uv": rng.uniform(0, [W - 1, H - 1], (n, 2)),
        "residuals": rng.normal(0, 10, n),
        "flow": rng.normal(0, 2, (H // 2, W // 2, 2)).astype(np.float32),
        "flownorm_factors": rng.uniform(0, 1, 20),
        "flownorm_uv": rng.uniform(0, [W - 1, H - 1], (20, 2)),
    }
    return FrameResult(i, 0.1 * i, _pose(0.1 * i), "tracked", rmse=3.0 + i, inlier_ratio=0.9,
                       timings_ms={"total": 40.0 + i, "flow_latency": 12.0}, extra=extra)


def _rows_per_entity(path: Path) -> tuple[Counter[str], set[str]]:
    """Temporal rows per entity, and the entities that have static data."""
    rows: Counter[str] = Counter()
    static: set[str] = set()
    for chunk in RrdReader(path).store().stream():
        if chunk.is_static:
            static.add(chunk.entity_path)
        else:
            rows[chunk.entity_path] += chunk.num_rows
    return rows, static


def _run_recording(path: Path, n_frames: int = 5) -> RerunSink:
    rng = np.random.default_rng(0)
    gt = Trajectory(np.arange(10) * 0.1, np.stack([_pose(0.1 * i) for i in range(10)]))
    sink = RerunSink("save", str(path), recording_id="unit", queue_size=64)
    sink.on_start({"K": K, "width": W, "height": H, "ground_truth": gt})
    sink.on_frame(_frame(0, rng, full=False))
    for i in range(1, n_frames):
        sink.on_frame(_frame(i, rng))
    kfs = [KeyframeRecord(i, 0.1 * i, _pose(0.1 * i)) for i in (1, 2, 3)]
    sink.on_keyframes(kfs, rng.normal(0, 1, (50, 3)) + np.array([0, 0, 3]))
    # keyframe 1 leaves the window: its points stay in the map
    cloud = rng.normal(0, 1, (40, 3)) + np.array([5, 0, 3])
    sink.on_keyframes(kfs[1:], cloud)
    sink.on_reset(n_frames - 1, "tracking lost")
    sink.on_keyframes(kfs[1:], cloud, final=True)  # the same points again: no duplicates
    sink.close("finished")
    return sink


def test_recording_has_entities_and_row_counts(tmp_path: Path) -> None:
    path = tmp_path / "run.rrd"
    sink = _run_recording(path)
    assert sink.stats.frames_received == 5 and sink.stats.frames_dropped == 0
    assert sink.stats.frames_logged == 5 and sink.stats.errors == 0
    entries = RrdReader(path).recordings()
    assert [(e.application_id, e.recording_id) for e in entries] == [("flownorm-vo", "unit")]
    assert RrdReader(path).blueprints(), "the default blueprint is stored in the file"
    rows, static = _rows_per_entity(path)
    # four tracked frames (the initialising frame has nothing but its time)
    for entity in ("/world/camera/image", "/world/camera/tracked", "/flow/image",
                   "/world/camera/flownorm", "/plots/rmse", "/plots/inlier_ratio",
                   "/plots/time_ms/total", "/plots/flow_ms/flow_latency"):
        assert rows[entity] == 4, entity
    # camera: 4 temporal transforms + a static pinhole; trajectory from the 2nd pose on
    assert rows["/world/camera"] == 4 and "/world/camera" in static
    assert rows["/world/trajectory"] == 3
    assert {"/world", "/world/ground_truth", "/plots/rmse"} <= static
    assert "/world" not in rows and "/world/ground_truth" not in rows
    assert rows["/world/keyframes"] == 3 and rows["/world/keyframes/frustums"] == 3
    assert rows["/world/points/active"] == 3
    assert rows["/world/points/map"] == 2  # when keyframe 1 left, and on final
    assert rows["/log/events"] == 2  # the reset and the end of the run


def test_recorded_values_follow_conventions(tmp_path: Path) -> None:
    path = tmp_path / "run.rrd"
    _run_recording(path, n_frames=2)
    store = RrdReader(path).store()
    columns = {(c.entity_path, c.component) for c in store.schema().component_columns()}
    assert ("/world/camera", "Transform3D:quaternion") in columns
    assert ("/world/camera", "Pinhole:image_from_camera") in columns
    assert ("/world/camera/image", "EncodedImage:blob") in columns  # JPEG
    values: dict[str, list] = {}
    for chunk in store.stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            values.setdefault(f"{chunk.entity_path}:{name}", []).extend(
                batch.column(name).to_pylist())
    # Transform3D: camera-to-world translation and xyzw quaternion of frame 1's pose
    T = _pose(0.1)
    (t,) = values["/world/camera:Transform3D:translation"]
    np.testing.assert_allclose(np.ravel(t), T[:3, 3], atol=1e-6)
    (q,) = values["/world/camera:Transform3D:quaternion"]
    half = 0.5 * 0.01
    np.testing.assert_allclose(np.ravel(q), [0, np.sin(half), 0, np.cos(half)], atol=1e-6)
    # pinhole: DSO principal point + 0.5 (rerun pixel centres)
    (k,) = values["/world/camera:Pinhole:image_from_camera"]
    k = np.asarray(k, dtype=float).reshape(3, 3).T  # stored column-major
    np.testing.assert_allclose(k[:2, 2], K[:2, 2] + 0.5)
    # the accumulated map holds the first cloud (keyframe 1 left) and the later one
    maps = values["/world/points/map:Points3D:positions"]
    assert len(maps[-1]) == 90 and len(maps[0]) == 90


def test_frames_are_dropped_not_blocking_when_queue_full(tmp_path: Path) -> None:
    sink = RerunSink("save", str(tmp_path / "d.rrd"), queue_size=2)
    gate = threading.Event()
    original = sink._log_frame

    def slow(payload: object) -> None:
        gate.wait(10.0)
        original(payload)

    sink._log_frame = slow  # type: ignore[method-assign]
    rng = np.random.default_rng(1)
    sink.on_start({"K": K, "width": W, "height": H})
    for i in range(20):
        sink.on_frame(_frame(i, rng))
    # at most one frame in the worker's hands plus two queued
    assert sink.stats.frames_dropped >= 17
    gate.set()
    sink.close("finished")
    assert sink.stats.frames_received == 20
    assert sink.stats.frames_logged + sink.stats.frames_dropped == 20


def test_bad_modes_and_targets_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown mode"):
        RerunSink("tcp")
    with pytest.raises(ConfigError, match="needs a target"):
        RerunSink("save")
    with pytest.raises(ConfigError, match="bad gRPC URL"):
        RerunSink("connect", "http://127.0.0.1:9876")
    assert parse_viewer_spec("save:out/run.rrd") == ("save", "out/run.rrd")
    assert parse_viewer_spec("connect") == ("connect", None)
    with pytest.raises(ConfigError):
        parse_viewer_spec("serve_web")


# ----------------------------------------------------------------------- flow colours


def _one(u: float, v: float, max_flow: float | None = None) -> np.ndarray:
    return flow_to_color(np.array([[[u, v]]], dtype=np.float32), max_flow)[0, 0].astype(int)


def test_zero_flow_is_white() -> None:
    img = flow_to_color(np.zeros((4, 5, 2), np.float32))
    assert img.shape == (4, 5, 3) and img.dtype == np.uint8
    assert np.all(img == 255)


def test_direction_sets_hue() -> None:
    right, left, down, up = _one(1, 0), _one(-1, 0), _one(0, 1), _one(0, -1)
    np.testing.assert_array_equal(right, [255, 0, 0])  # right → red
    assert left[2] == 255 and left[0] == 0  # left → cyan-blue
    assert down[0] == 255 and down[1] > 200 and down[2] == 0  # down → yellow-orange
    assert up[2] == 255 and up[1] == 0 and 0 < up[0] < 128  # up → blue-violet
    # hue is continuous: a small rotation changes the colour a little
    a, b = _one(np.cos(0.5), np.sin(0.5)), _one(np.cos(0.52), np.sin(0.52))
    assert np.abs(a - b).max() <= 12


def test_magnitude_sets_saturation_and_invalid_is_black() -> None:
    f = np.array([[[0.5, 0.0], [1.0, 0.0], [2.0, 0.0], [np.nan, 0.0]]], np.float32)
    img = flow_to_color(f, max_flow=1.0)[0].astype(int)
    np.testing.assert_array_equal(img[0], [255, 127, 127])  # half length: half saturated
    np.testing.assert_array_equal(img[1], [255, 0, 0])
    np.testing.assert_array_equal(img[2], [191, 0, 0])  # beyond max_flow: darkened
    np.testing.assert_array_equal(img[3], [0, 0, 0])
    # default scale is the largest finite vector
    np.testing.assert_array_equal(flow_to_color(f)[0, 2], [255, 0, 0])
    with pytest.raises(ValueError, match="H, W, 2"):
        flow_to_color(np.zeros((3, 3)))


def test_scalar_to_color_ends_and_clipping() -> None:
    c = scalar_to_color(np.array([-1.0, 0.0, 1.0, 2.0, np.nan]), 0.0, 1.0, "quality")
    np.testing.assert_array_equal(c[0], c[1])
    np.testing.assert_array_equal(c[2], c[3])
    assert c[1, 1] > c[1, 0] and c[2, 0] > c[2, 1]  # green → red
    np.testing.assert_array_equal(c[4], [128, 128, 128])
