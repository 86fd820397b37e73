"""Run-folder sink: incremental trajectory, keyframes, PLY and summary."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from flownorm_vo.output.base import FrameResult, KeyframeRecord
from flownorm_vo.output.files import RunFolderSink, read_ply_points, write_ply
from flownorm_vo.trajectory import read_tum


def _pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def test_trajectory_is_on_disk_before_close(tmp_path: Path) -> None:
    sink = RunFolderSink(tmp_path)
    sink.on_start({"dataset": "unit"})
    for i in range(3):
        sink.on_frame(FrameResult(i, 10.0 + i, _pose(i), "tracked", rmse=1.0,
                                  timings_ms={"track": 2.0}))
    sink.on_frame(FrameResult(3, 13.0, None, "lost"))
    # not closed yet: a crash here keeps the three tracked frames
    traj = read_tum(tmp_path / "trajectory.txt")
    assert len(traj) == 3
    np.testing.assert_allclose(traj.positions[:, 0], [0, 1, 2])
    sink.on_reset(3, "tracking lost")
    sink.on_keyframes([KeyframeRecord(0, 10.0, _pose(0)), KeyframeRecord(2, 12.0, _pose(2))],
                      np.random.default_rng(0).random((5, 3)), final=True)
    sink.close("finished")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["status"] == "finished"
    assert summary["frames"] == 4 and summary["frames_tracked"] == 3
    assert summary["losses"] == 1 and summary["resets"] == [{"frame": 3, "reason": "tracking lost"}]
    assert summary["timing_ms_per_frame"]["track"] == 2.0
    assert len(read_tum(tmp_path / "keyframes.txt")) == 2
    assert read_ply_points(tmp_path / "points.ply").shape == (5, 3)


def test_ply_round_trip_with_colors(tmp_path: Path) -> None:
    pts = np.random.default_rng(1).normal(size=(10, 3)).astype(np.float32)
    cols = np.random.default_rng(2).integers(0, 255, (10, 3)).astype(np.uint8)
    write_ply(tmp_path / "p.ply", pts, cols)
    np.testing.assert_array_equal(read_ply_points(tmp_path / "p.ply"), pts)
