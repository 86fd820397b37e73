"""Warnings for a map that degrades without a loss: the tracking RMSE's rise, the scale's
drift in the window bundle adjustments.

A frame is declared lost only when its level-0 RMSE exceeds both ``tracking.lost_rmse``
and ``lost_rmse_factor`` × the last frame's, so a map that thins out over several
keyframes passes: the RMSE climbs 1.3-1.5× per frame and the trajectory bends away with no
loss (docs/precision.md, "Still open"; docs/realtime.md, the p5 drift). The ratio of each
tracked frame's RMSE to the median of the first frames tracked since the last
(re)initialisation shows it. Calibrated on the precision sweep (208 runs of ``dso`` and
``flownorm``, skips 1-13, docs/results.md): the 104 runs that track well (ATE < 1 %, no
loss) reach at most 2.65× (p95 2.10×); of the 67 that drift without a loss (ATE ≥ 1 %),
32 pass 2.5× and 10 pass 3×. So the default ratio 2.5 (``output.rmse_warn_ratio``) warns
on one good run in a hundred and on half the silent drifts; most of the others are scale
collapses while turning at near standstill (p8), which ``scale_drift`` shows instead.

:func:`scale_warning` reads summary.json's ``scale_drift`` (the running product of the
depth ratios after / before each window BA,
:func:`~flownorm_vo.backend.mapper.scale_drift_summary`). On the same 208 runs the product
stays within ×1.049 of 1 on every run that tracks well (104 runs, p95 ×1.036); of the 63
runs whose scale drifts by more than 10 % (the sweep's scale drift, segments of a fifth of
the path) without a loss, 51 leave ×1.1, 46 of them with no RMSE warning. So the default
``output.scale_warn_ratio`` 1.1 warns on none of the good runs and on four silent scale
drifts in five.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field
from typing import Any

#: tracked frames whose median RMSE is the start value of a map
START_FRAMES = 20
#: the rise (RMSE / start) counted as a warning (``output.rmse_warn_ratio``)
WARN_RATIO = 2.5
#: the BAs' cumulative scale change counted as a warning (``output.scale_warn_ratio``)
SCALE_WARN_RATIO = 1.1


@dataclass
class RmseRise:
    """Follows the tracked frames' RMSE against its start value, per map (reset to reset)."""

    start_frames: int = START_FRAMES
    warn_ratio: float = WARN_RATIO
    max_ratio: float = 1.0
    frames_over: int = 0
    first_over: int | None = None
    _start: list[float] = field(default_factory=list)
    _start_value: float | None = None

    def add(self, index: int, rmse: float) -> None:
        """A frame tracked at level-0 RMSE ``rmse`` (non-finite values are ignored)."""
        if not math.isfinite(rmse) or rmse <= 0.0:
            return
        if self._start_value is None:
            self._start.append(rmse)
            if len(self._start) == self.start_frames:
                self._start_value = statistics.median(self._start)
            return
        ratio = rmse / self._start_value
        self.max_ratio = max(self.max_ratio, ratio)
        if ratio > self.warn_ratio:
            self.frames_over += 1
            if self.first_over is None:
                self.first_over = index

    def new_map(self) -> None:
        """Tracking was lost and the map starts again: a new start value."""
        self._start, self._start_value = [], None

    def report(self) -> dict[str, Any]:
        """For summary.json (``tracking_rmse``)."""
        return {"warn_ratio": self.warn_ratio, "max_ratio": round(self.max_ratio, 3),
                "frames_over": self.frames_over, "first_over": self.first_over}

    def warning(self) -> str | None:
        """One line for the end of a run, or None when nothing rose past the ratio."""
        if not self.frames_over:
            return None
        return (f"tracking RMSE rose to {self.max_ratio:.1f}x its start on {self.frames_over} "
                f"frames (first: frame {self.first_over}) without a loss: the map may have "
                "degraded; check the trajectory (docs/usage.md, 'tracking_rmse')")


def scale_warning(drift: dict[str, Any], ratio: float = SCALE_WARN_RATIO) -> str | None:
    """One line when the window BAs moved the map's scale past ``ratio`` (either way) in
    their running product (``drift``: summary.json's ``scale_drift``), else None."""
    lo, hi = float(drift.get("cumulative_min", 1.0)), float(drift.get("cumulative_max", 1.0))
    if lo >= 1.0 / ratio and hi <= ratio:
        return None
    first = next((int(kf) for kf, _, cum in drift.get("per_keyframe", [])
                  if cum > ratio or cum < 1.0 / ratio), None)
    where = f" (first off by more than x{ratio:g} at keyframe {first})" if first is not None else ""
    return (f"the window BAs changed the map's scale by x{lo:.2f} to x{hi:.2f}{where} "
            "without a loss: the trajectory's scale may have drifted; check it "
            "(docs/usage.md, 'scale_drift')")
