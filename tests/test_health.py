"""The tracking-RMSE rise: a map that degrades without a loss is reported."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from flownorm_vo.output.base import FrameResult
from flownorm_vo.output.files import RunFolderSink
from flownorm_vo.output.health import RmseRise


def test_the_rise_is_measured_against_the_start_of_each_map() -> None:
    r = RmseRise(start_frames=4, warn_ratio=3.0)
    for i, e in enumerate([2.0, 2.2, 1.8, 2.0]):  # start value: median 2.0
        r.add(i, e)
    r.add(4, math.nan)  # ignored
    r.add(5, 5.0)  # 2.5x: below the ratio
    assert r.frames_over == 0 and r.warning() is None
    assert math.isclose(r.max_ratio, 2.5)
    r.add(6, 6.4)  # 3.2x
    r.add(7, 7.0)
    assert r.frames_over == 2 and r.first_over == 6
    r.new_map()  # after a loss the start value is measured again
    for i, e in enumerate([7.0, 7.0, 7.0, 7.0], start=8):
        r.add(i, e)
    r.add(12, 8.0)  # 8 / 7: no new warning frame
    assert r.frames_over == 2
    rep = r.report()
    assert rep == {"warn_ratio": 3.0, "max_ratio": 3.5, "frames_over": 2, "first_over": 6}
    assert "3.5x" in r.warning() and "frame 6" in r.warning()


def test_run_folder_reports_it_in_summary(tmp_path: Path) -> None:
    sink = RunFolderSink(tmp_path, save_points=False)
    T = np.eye(4)
    for i in range(30):
        rmse = 2.0 if i < 25 else 7.0  # a steady start, then a climb past 3x
        sink.on_frame(FrameResult(i, i / 30.0, T, "tracked", rmse=rmse))
    sink.close("finished")
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["tracking_rmse"]["frames_over"] == 5 and s["tracking_rmse"]["first_over"] == 25
    assert len(s["warnings"]) == 1 and "RMSE rose to 3.5x" in s["warnings"][0]
    quiet = RunFolderSink(tmp_path / "quiet", save_points=False)
    for i in range(30):
        quiet.on_frame(FrameResult(i, i / 30.0, T, "tracked", rmse=2.0 + 0.01 * i))
    quiet.close("finished")
    s = json.loads((tmp_path / "quiet" / "summary.json").read_text())
    assert s["tracking_rmse"]["frames_over"] == 0 and "warnings" not in s
    lenient = RunFolderSink(tmp_path / "lenient", save_points=False, rmse_warn_ratio=4.0)
    for i in range(30):  # the same 3.5x climb under output.rmse_warn_ratio = 4
        lenient.on_frame(FrameResult(i, i / 30.0, T, "tracked", rmse=2.0 if i < 25 else 7.0))
    lenient.close("finished")
    s = json.loads((tmp_path / "lenient" / "summary.json").read_text())
    assert s["tracking_rmse"]["warn_ratio"] == 4.0 and "warnings" not in s
