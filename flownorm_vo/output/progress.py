"""Progress bar sink: frames, fps and tracking state on stderr (tqdm).

While the bar is drawn, log records to stderr go through ``tqdm.write`` (a handler swapped
in for the root logger's stderr handlers), so a warning gets its own line above the bar
instead of being printed into it.
"""

from __future__ import annotations

import logging
import sys
from typing import Any

from flownorm_vo.output.base import FrameResult, Sink


class TqdmLogHandler(logging.Handler):
    """Writes formatted records with ``tqdm.write`` (above the bar) to stderr."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            from tqdm import tqdm

            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # a logging handler must never raise
            self.handleError(record)


def _is_stderr_handler(h: logging.Handler) -> bool:
    return type(h) is logging.StreamHandler and getattr(h, "stream", None) in (
        sys.stderr, sys.__stderr__)


class ProgressSink(Sink):
    """A tqdm bar advanced once per frame, showing the status of the last frame."""

    def __init__(self, total: int | None = None, enabled: bool = True) -> None:
        self.total = total
        self.enabled = enabled
        self._bar: Any = None
        self._swapped: list[tuple[logging.Handler, logging.Handler]] = []

    def on_start(self, info: dict[str, Any]) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm

        total = info.get("frames_total", self.total)
        self._bar = tqdm(total=total, unit="frame", dynamic_ncols=True, leave=True)
        root = logging.getLogger()
        for h in list(root.handlers):
            if _is_stderr_handler(h):
                t = TqdmLogHandler(h.level)
                t.setFormatter(h.formatter)
                root.removeHandler(h)
                root.addHandler(t)
                self._swapped.append((h, t))

    def on_frame(self, result: FrameResult) -> None:
        if self._bar is None:
            return
        self._bar.set_postfix_str(f"{result.status} rmse={result.rmse:.2f}", refresh=False)
        self._bar.update(1)

    def close(self, status: str, error: str | None = None) -> None:
        root = logging.getLogger()
        for original, swapped in self._swapped:
            root.removeHandler(swapped)
            root.addHandler(original)
        self._swapped = []
        if self._bar is not None:
            self._bar.close()
            self._bar = None
