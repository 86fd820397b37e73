"""Progress bar sink: frames, fps and tracking state on stderr (tqdm)."""

from __future__ import annotations

from typing import Any

from flownorm_vo.output.base import FrameResult, Sink


class ProgressSink(Sink):
    """A tqdm bar advanced once per frame, showing the status of the last frame."""

    def __init__(self, total: int | None = None, enabled: bool = True) -> None:
        self.total = total
        self.enabled = enabled
        self._bar: Any = None

    def on_start(self, info: dict[str, Any]) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm

        total = info.get("frames_total", self.total)
        self._bar = tqdm(total=total, unit="frame", dynamic_ncols=True, leave=True)

    def on_frame(self, result: FrameResult) -> None:
        if self._bar is None:
            return
        self._bar.set_postfix_str(f"{result.status} rmse={result.rmse:.2f}", refresh=False)
        self._bar.update(1)

    def close(self, status: str, error: str | None = None) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
