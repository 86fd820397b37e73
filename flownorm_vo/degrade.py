"""Graceful degradation: what the frame loop gives up, in a configured order, when behind.

At camera rate (``system.playback_speed`` > 0 or a live camera) every frame's tracking
latency — from its release to its pose — is compared with the budget
(``system.degrade_budget_ms``; 0 means one frame period of the playback). A frame over
the budget sheds one more step of ``system.degrade_order`` (k more when it is about k
budgets late); ``system.degrade_recover``
frames in a row within the budget take the last step back (if that step was what kept
the frames in time, the next frame over the budget sheds it again). A step shed again
before it has held for ``degrade_recover`` frames waits twice as long before its next
try, up to ``system.degrade_backoff`` times (a machine that cannot afford the flow then
pays a late frame for trying it every few seconds, not every half second); a step that
holds resets its wait. The steps:

``viewer``
    no per-frame points, residuals and flow for the viewer (the image and pose still go out).
``immature_tracing``
    frames that are not keyframes do not refine the immature points; keyframes still
    trace, so the map catches up at the next one.
``ba_iterations``
    the window BA of a keyframe runs ``system.degrade_ba_iterations`` LM iterations instead
    of ``mapping.ba_iterations`` (it applies to the keyframe the mapper handles next); the
    next keyframes' BA, at full strength, refines the same window further.
``shift_search``
    DIS skips its second, phase-correlation start (``flow.shift_search``) for the frame.
``flow``
    no flow for the frame at all: it is tracked as ``method: dso`` would (no FlowNorm
    weights, no FlowInit pose); the flow worker only encodes it (in case it becomes a
    keyframe) and computes no flow.

Only tracked frames move the level (an initialisation is slow whatever is shed), and the
initialisation always gets its flow. Deterministic playback (speed 0) never sheds
anything, so runs stay reproducible.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

#: every step the policy knows, in the default order (the cheapest loss first)
SHED_STEPS = ("viewer", "immature_tracing", "ba_iterations", "shift_search", "flow")


@dataclass
class LoadShedder:
    """The degradation level: how many steps of ``order`` are shed for the next frame."""

    order: tuple[str, ...] = SHED_STEPS
    budget_ms: float = 33.0
    recover_frames: int = 15
    max_backoff: int = 8
    level: int = 0
    frames_at_level: list[int] = field(default_factory=list)
    _calm: int = 0
    #: per level: the factor on ``recover_frames`` before that level's step is restored
    _backoff: list[int] = field(default_factory=list)
    #: the level whose step was restored last and the frames since (None: it held)
    _trial: int | None = None
    _trial_frames: int = 0

    def __post_init__(self) -> None:
        unknown = [s for s in self.order if s not in SHED_STEPS]
        if unknown:
            raise ValueError(f"unknown degradation step {unknown[0]!r}; known: {SHED_STEPS}")
        if len(set(self.order)) != len(self.order):
            raise ValueError(f"degradation order names a step twice: {self.order}")
        if self.max_backoff < 1:
            raise ValueError(f"max_backoff must be >= 1, got {self.max_backoff}")
        self.frames_at_level = [0] * (len(self.order) + 1)
        self._backoff = [1] * (len(self.order) + 1)

    @classmethod
    def from_order(cls, order: Sequence[str], budget_ms: float, recover_frames: int,
                   max_backoff: int = 8) -> LoadShedder:
        return cls(tuple(order), float(budget_ms), int(recover_frames), int(max_backoff))

    @property
    def shed(self) -> frozenset[str]:
        """The steps given up for the next frame."""
        return frozenset(self.order[: self.level])

    def update(self, latency_ms: float) -> None:
        """A frame got its pose ``latency_ms`` after its release: move the level."""
        self.frames_at_level[self.level] += 1
        if self._trial is not None:
            self._trial_frames += 1
        if latency_ms > self.budget_ms:
            if self._trial == self.level + 1:  # the step just restored did not hold
                self._backoff[self._trial] = min(2 * self._backoff[self._trial],
                                                 self.max_backoff)
                self._trial = None
            # a frame k budgets late sheds k steps (at least one): far behind, shed faster
            late = latency_ms / self.budget_ms if self.budget_ms > 0 else 2.0
            steps = max(1, math.ceil(min(late, len(self.order) + 1.0)) - 1)
            self.level = min(self.level + steps, len(self.order))
            self._calm = 0
        else:
            if self._trial is not None and self._trial_frames >= self.recover_frames:
                self._backoff[self._trial] = 1  # it held
                self._trial = None
            self._calm += 1
            need = self.recover_frames * self._backoff[self.level]
            if self.level > 0 and self._calm >= need:
                self._trial, self._trial_frames = self.level, 0
                self.level -= 1
                self._calm = 0

    def report(self) -> dict[str, object]:
        """For summary.json: the order and how many frames ran at each level."""
        return {"order": list(self.order), "budget_ms": self.budget_ms,
                "frames_at_level": list(self.frames_at_level)}


def apply(system: Any, shed: frozenset[str], ba_iterations: int, visuals: bool) -> None:
    """Put ``shed`` into effect for the system's next frame: every step's switch in one
    place (the viewer extras, the mapper's tracing and BA iterations, the flow worker's
    shift search and flow). ``visuals``: whether the run wants viewer extras at all. The
    initialisation always gets its flow (the flow initializer needs it; nothing there is
    shed)."""
    tracking = bool(system.initialized)
    system.visuals = visuals and "viewer" not in shed
    system.mapper.trace_frames = "immature_tracing" not in shed
    system.mapper.ba_iterations = ba_iterations if "ba_iterations" in shed else None
    system.worker.shift_search = not (tracking and "shift_search" in shed)
    system.worker.decode = not (tracking and "flow" in shed)
