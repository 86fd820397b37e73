"""The flow lookahead: the next frame's flow asked for ahead, identical results."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flownorm_vo.config import load_config
from flownorm_vo.datasets import DatasetOptions, open_dataset
from flownorm_vo.flow.requests import FlowRequests
from flownorm_vo.run import _Lookahead, make_flow_source
from flownorm_vo.system import System


class RecordingWorker:
    """Stands in for the FlowWorker: records submissions, futures are their numbers."""

    def __init__(self) -> None:
        self.submitted: list[tuple[int, int | None]] = []

    def submit(self, index: int, image: np.ndarray, reference_id: int | None,
               prior: Any = None) -> int:
        self.submitted.append((index, reference_id))
        return len(self.submitted)


class Ref:
    frame_index = 7


def _requests() -> tuple[FlowRequests, RecordingWorker]:
    cfg = load_config(None, ["method=flownorm", "flow.motion_prior=false"])
    worker = RecordingWorker()
    return FlowRequests(worker, "flownorm", cfg.flow, np.eye(3), (64, 48)), worker


def test_a_matching_prefetch_is_used_instead_of_a_new_request() -> None:
    req, worker = _requests()
    image = np.zeros((48, 64), np.float32)
    req.prefetch(11, image, Ref(), np.eye(4))
    assert req.request(11, image, Ref(), np.eye(4)) == 1  # the prefetched future
    assert worker.submitted == [(11, 7)] and req.prefetched == 1


@pytest.mark.parametrize("change", ["index", "reference", "image", "flow_given"])
def test_a_prefetch_that_does_not_match_is_dropped(change: str) -> None:
    req, worker = _requests()
    image = np.zeros((48, 64), np.float32)
    req.prefetch(11, image, Ref(), np.eye(4))
    ref = Ref()
    if change == "reference":
        ref.frame_index = 8
    fut = req.request(12 if change == "index" else 11,
                      image.copy() if change == "image" else image, ref, np.eye(4),
                      flow_given=change == "flow_given")
    assert req.prefetched == 0 and len(worker.submitted) == 2
    assert fut == (None if change == "flow_given" else 2)
    req.request(13, image, ref, np.eye(4))  # the dropped one is not used later either
    assert req.prefetched == 0


def test_lookahead_raises_a_read_error_in_its_turn() -> None:
    def frames() -> Any:
        yield 1
        yield 2
        raise OSError("frame 3 unreadable")

    ahead = _Lookahead(frames())
    seen = []
    with pytest.raises(OSError, match="frame 3"):
        for f in ahead:
            seen.append((f, ahead.peek()))
    assert seen == [(1, 2), (2, None)]  # frame 2 is still processed


def test_system_with_lookahead_gives_identical_poses(small_sequence: Path) -> None:
    ds = open_dataset(small_sequence, DatasetOptions(max_frames=40, prefetch=0))
    frames = list(ds)
    poses = []
    for ahead in (False, True):
        cfg = load_config(None, ["method=flownorm"])
        system = System(cfg, ds.K, ds.width, ds.height, flow_source=make_flow_source(cfg))
        out = []
        try:
            for i, rec in enumerate(frames):
                nxt = frames[i + 1] if ahead and i + 1 < len(frames) else None
                r = system.process(rec.index, rec.timestamp, rec.image, rec.exposure_ms,
                                   upcoming=nxt)
                out.append(None if r.T_world_cam is None else r.T_world_cam.copy())
        finally:
            system.finish()
        poses.append(out)
        if ahead:
            assert system.requests.prefetched >= 20  # most tracked frames
    assert all((a is None and b is None) or np.array_equal(a, b) for a, b in zip(*poses))
