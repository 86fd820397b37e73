"""Project exceptions: each maps to one clear line on the CLI and exit code 2."""

from __future__ import annotations

from pathlib import Path


class FlownormError(Exception):
    """Base of every error the CLI reports as one line (no traceback)."""


class InputError(FlownormError):
    """Bad input data: a file is missing, malformed or inconsistent.

    The message always names the file (and the line where one applies):
    ``path:line: problem``.
    """

    def __init__(self, path: str | Path, problem: str, line: int | None = None) -> None:
        self.path = str(path)
        self.problem = problem
        self.line = line
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {problem}")


class ConfigError(FlownormError):
    """Invalid configuration: unknown key, wrong type or out-of-range value."""
