"""A map that degrades without a loss is reported: the tracking-RMSE rise, the BAs' scale
drift."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from flownorm_vo.backend.mapper import scale_drift_summary
from flownorm_vo.config import load_config
from flownorm_vo.output.base import FrameResult
from flownorm_vo.output.files import RunFolderSink
from flownorm_vo.output.health import RmseRise, scale_warning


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


def test_scale_warning_reads_the_running_product_of_the_ba_ratios() -> None:
    steady = scale_drift_summary([(k, 1.0 + 0.01 * (-1) ** k) for k in range(40)])
    assert scale_warning(steady) is None  # wobbles, no drift
    shrinking = scale_drift_summary([(k, 1.0 if k < 10 else 0.97) for k in range(20)])
    line = scale_warning(shrinking)  # 0.97^10 = 0.74: first below 1/1.1 at keyframe 13
    assert line is not None and "x0.74" in line and "keyframe 13" in line
    assert scale_warning(shrinking, ratio=1.5) is None
    growing = scale_drift_summary([(k, 1.05) for k in range(3)])  # 1.05, 1.1025, 1.158
    assert "keyframe 1" in scale_warning(growing)
    assert scale_warning(scale_drift_summary([])) is None


@pytest.mark.parametrize("ratio", [1.1, 1.0001])
def test_run_writes_the_scale_warning(small_sequence: Path, tmp_path: Path, ratio: float
                                      ) -> None:
    """The small sequence tracks well: no warning at the default ratio; at a ratio of
    1.0001 every BA's small scale change counts and the run says so."""
    from flownorm_vo.run import run_sequence

    cfg = load_config(None, ["method=dso", "dataset.max_frames=60", "output.save_points=false",
                             f"output.scale_warn_ratio={ratio}"])
    summary = run_sequence(small_sequence, cfg, tmp_path / "run", progress=False)
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    warned = [w for w in on_disk.get("warnings", []) if "scale" in w]
    assert summary.get("warnings", []) == on_disk.get("warnings", [])
    assert len(warned) == (0 if ratio == 1.1 else 1)
