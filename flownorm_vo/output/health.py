"""A warning for a map that degrades without a loss: the tracking RMSE's rise.

A frame is declared lost only when its level-0 RMSE exceeds both ``tracking.lost_rmse``
and ``lost_rmse_factor`` × the last frame's, so a map that thins out over several
keyframes passes: the RMSE climbs 1.3-1.5× per frame and the trajectory bends away with no
loss (docs/precision.md, "Still open"; docs/realtime.md, the p5 drift). The ratio of each
tracked frame's RMSE to the median of the first frames tracked since the last
(re)initialisation shows it. Measured (``dso``): at most 2.0× on 7 runs that track well
(demo, p1, p2, p6, p7 at skips 1-6), 2.0-2.2× on two that lose their scale while turning at
near standstill (p4, p8: a scale collapse is ``scale_drift``'s to show); 3.3× on p1 at
skip 8 and 3.75× on the p5 real-time drift, but only 2.4× on p1 at skip 5 (11 % ATE), which
the 3× threshold does not flag. A threshold low enough for that one would sit within 10 %
of the good runs' maximum, on nine runs of rendered data: too little to trust.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field
from typing import Any

#: tracked frames whose median RMSE is the start value of a map
START_FRAMES = 20
#: the rise (RMSE / start) counted as a warning
WARN_RATIO = 3.0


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
