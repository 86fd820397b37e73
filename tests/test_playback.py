"""Camera-rate playback in the frame loop: run folders, summary fields, a live camera."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from flownorm_vo.config import load_config
from flownorm_vo.datasets import DatasetOptions, open_dataset
from flownorm_vo.datasets.base import FrameRecord
from flownorm_vo.run import Playback, make_flow_source, run_sequence
from flownorm_vo.system import System
from flownorm_vo.trajectory import read_tum


def test_fast_playback_drops_frames_keeps_them_out_of_the_trajectory(
        small_sequence: Path, tmp_path: Path) -> None:
    """At 3× camera rate (90 frames/s) the loop cannot keep up: the newest frame is taken,
    the others are dropped, counted, and absent from trajectory.txt."""
    n = 90
    cfg = load_config(None, ["method=dso", "system.playback_speed=3",
                             f"dataset.max_frames={n}"])
    s = run_sequence(small_sequence, cfg, tmp_path, progress=False)
    assert s["status"] == "finished"
    assert s["frames_dropped"] > 0
    assert s["frames"] + s["frames_dropped"] == n
    assert s["playback"] == {"playback_speed": 3.0, "live": False, "frames_taken": s["frames"]}
    lat = s["latency_ms"]
    assert 0 < lat["p50"] <= lat["p95"] <= lat["max"]
    traj = read_tum(tmp_path / "trajectory.txt")
    all_ts = open_dataset(small_sequence, DatasetOptions(max_frames=n)).timestamps
    assert len(traj) == s["frames_tracked"] < n
    assert np.isin(np.round(traj.timestamps, 6), np.round(all_ts, 6)).all()
    deg = s["degradation"]
    assert sum(deg["frames_at_level"]) <= s["frames"]  # the tracked ones (not initialisation)
    assert deg["budget_ms"] == pytest.approx(1000 / 30 / 3, rel=0.01)  # one frame period


def test_speed_zero_drops_nothing_and_never_degrades(small_sequence: Path,
                                                     tmp_path: Path) -> None:
    cfg = load_config(None, ["method=dso", "dataset.max_frames=12"])
    s = run_sequence(small_sequence, cfg, tmp_path, progress=False)
    assert s["frames_dropped"] == 0 and s["frames"] == 12 and "degradation" not in s
    assert s["latency_ms"]["max"] >= s["latency_ms"]["p50"] > 0


class FakeCamera:
    """A live source: frames of a recorded sequence captured at ``fps`` of wall time,
    whether or not anyone reads them (a frame not read before the next capture is gone, as
    with a driver that keeps only the newest), stamped on capture."""

    live = True

    def __init__(self, frames: list[FrameRecord], fps: float) -> None:
        self.frames, self.period = frames, 1.0 / fps
        self.delivered: list[int] = []

    def __iter__(self) -> Iterator[FrameRecord]:
        t0 = time.perf_counter()
        k = 0
        while True:
            k = max(k, int((time.perf_counter() - t0) / self.period))  # the newest capture
            if k >= len(self.frames):
                return
            time.sleep(max(0.0, t0 + k * self.period - time.perf_counter()))
            rec = self.frames[k]
            self.delivered.append(rec.index)
            yield FrameRecord(rec.index, time.perf_counter() - t0, rec.exposure_ms,
                              rec.image, "camera")
            k += 1


def test_live_camera_runs_through_the_same_pacing(small_sequence: Path) -> None:
    ds = open_dataset(small_sequence, DatasetOptions(prefetch=0))
    cam = FakeCamera(list(ds), fps=90.0)  # 3x the sequence's rate: 1 s of frames
    # playback_speed 0 would read a recorded source flat out; a live one is paced anyway
    cfg = load_config(None, ["method=flownorm", "system.mode=realtime",
                             "system.warm_up_frames=2"])
    system = System(cfg, ds.K, ds.width, ds.height, flow_source=make_flow_source(cfg))
    taken: list[int] = []
    process = system.process

    def spy(index: int, *args: object, **kw: object) -> object:
        taken.append(index)
        assert index >= cam.delivered[-1] - 1  # the newest frame delivered so far
        return process(index, *args, **kw)

    system.process = spy  # type: ignore[method-assign]
    playback = Playback(system, cfg.system, cam)
    try:
        playback.run()
    finally:
        playback.close()
        counters = system.finish()
    report = playback.report()
    warm = cfg.system.warm_up_frames  # camera frames the warm-up used before the clock
    assert report["playback"]["live"] and report["frames_dropped"] > 0
    assert len(taken) + report["frames_dropped"] == len(cam.delivered) - warm
    assert taken == sorted(taken) and taken[-1] == cam.delivered[-1]
    assert counters["losses"] <= 1
    assert "degradation" in report
    assert 0 < sum(report["degradation"]["frames_at_level"]) <= len(taken)
