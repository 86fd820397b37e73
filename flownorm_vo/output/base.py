"""The sink interface between the VO core and everything that records or shows a run.

The core never prints, draws or writes files: it calls ``on_frame`` for every frame,
``on_keyframes`` when the keyframe window changes (``final=True`` once at the end),
``on_reset`` when tracking is lost and the system restarts, and ``close`` with the
run's status. Callbacks must return fast (DSO's ``Output3DWrapper`` contract).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class FrameResult:
    """What the system knows about one processed frame.

    Convention: ``T_world_cam`` maps camera to world coordinates (TUM files store it);
    it is None while the system is not initialised or the frame was lost.
    """

    index: int
    timestamp: float
    T_world_cam: np.ndarray | None
    status: str  # "init", "tracked", "keyframe", "lost"
    rmse: float = float("nan")
    inlier_ratio: float = float("nan")
    timings_ms: dict[str, float] = field(default_factory=dict)
    flow_used: bool = False
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class KeyframeRecord:
    """A keyframe's id, timestamp and pose (camera-to-world)."""

    frame_index: int
    timestamp: float
    T_world_cam: np.ndarray


class Sink:
    """Base sink: every callback is a no-op, override what you need."""

    def on_start(self, info: dict[str, Any]) -> None:
        """Called once before the first frame with dataset and config facts."""

    def on_frame(self, result: FrameResult) -> None:
        """Called once per processed frame, in order."""

    def on_keyframes(
        self,
        keyframes: list[KeyframeRecord],
        points_world: np.ndarray | None = None,
        final: bool = False,
    ) -> None:
        """Called when the keyframe set or the map changes; ``final`` once at the end."""

    def on_reset(self, frame_index: int, reason: str) -> None:
        """Called when tracking is lost and the system re-initialises."""

    def close(self, status: str, error: str | None = None) -> None:
        """Called once at the end: status "finished", "interrupted" or "failed"."""


class SinkGroup(Sink):
    """Fans every callback out to several sinks, in order."""

    def __init__(self, sinks: list[Sink]) -> None:
        self.sinks = list(sinks)

    def on_start(self, info: dict[str, Any]) -> None:
        for s in self.sinks:
            s.on_start(info)

    def on_frame(self, result: FrameResult) -> None:
        for s in self.sinks:
            s.on_frame(result)

    def on_keyframes(
        self,
        keyframes: list[KeyframeRecord],
        points_world: np.ndarray | None = None,
        final: bool = False,
    ) -> None:
        for s in self.sinks:
            s.on_keyframes(keyframes, points_world, final)

    def on_reset(self, frame_index: int, reason: str) -> None:
        for s in self.sinks:
            s.on_reset(frame_index, reason)

    def close(self, status: str, error: str | None = None) -> None:
        for s in self.sinks:
            s.close(status, error)
