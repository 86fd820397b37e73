"""The mapping thread of real-time mode: order, skipping stale frames, errors."""

from __future__ import annotations

import threading

import numpy as np

from flownorm_vo.backend.mapper import MappingJob, MappingThread
from flownorm_vo.state import FrameShell


def _job(index: int, keyframe: bool) -> MappingJob:
    shell = FrameShell(index, float(index), np.eye(4), np.zeros(2), None)
    return MappingJob(shell, None, keyframe)  # type: ignore[arg-type]  # no image needed


def test_keyframes_always_run_stale_frames_are_skipped() -> None:
    started, release = threading.Event(), threading.Event()
    handled: list[int] = []

    def handle(job: MappingJob) -> None:
        if job.frame.frame_index == 1:
            started.set()
            release.wait(10.0)  # jobs 2-4 queue up meanwhile
        handled.append(job.frame.frame_index)

    mt = MappingThread(handle)
    mt.put(_job(1, False))
    assert started.wait(10.0)
    for index, kf in ((2, False), (3, True), (4, False)):
        mt.put(_job(index, kf))
    release.set()
    mt.drain()
    assert handled == [1, 3, 4]  # 2 waited behind newer frames; 3 is a keyframe
    assert mt.skipped == 1
    assert mt.close() is None


def test_an_error_is_kept_for_the_tracking_thread_and_mapping_goes_on() -> None:
    handled: list[int] = []

    def handle(job: MappingJob) -> None:
        if job.frame.frame_index == 1:
            raise RuntimeError("boom")
        handled.append(job.frame.frame_index)

    mt = MappingThread(handle)
    mt.put(_job(1, True))
    mt.drain()
    exc = mt.take_error()
    assert isinstance(exc, RuntimeError) and str(exc) == "boom"
    assert mt.take_error() is None  # handed over once
    mt.put(_job(2, True))
    assert mt.close() is None and handled == [2]


def test_the_inbox_stays_bounded_while_the_thread_is_busy() -> None:
    """A slow keyframe: the tracker goes on putting frames; a new job replaces the waiting
    non-keyframe ones, so at most one keyframe and one frame ever wait, and put never
    blocks."""
    started, release = threading.Event(), threading.Event()
    handled: list[int] = []

    def handle(job: MappingJob) -> None:
        if job.frame.frame_index == 0:
            started.set()
            release.wait(10.0)
        handled.append(job.frame.frame_index)

    mt = MappingThread(handle)
    mt.put(_job(0, True))
    assert started.wait(10.0)
    for index in range(1, 50):
        mt.put(_job(index, index == 20))  # one more keyframe among them
        assert mt.waiting() <= 2
    release.set()
    mt.drain()
    assert handled == [0, 20, 49] and mt.most_waiting == 2 and mt.skipped == 47
    assert mt.close() is None
