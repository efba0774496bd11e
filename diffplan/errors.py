"""Errors and the exit codes they map to (one place, used by the CLI)."""
from __future__ import annotations

from dataclasses import dataclass

EXIT_OK = 0
EXIT_CHECK_FAILED = 1
EXIT_INVALID = 2
EXIT_INTERRUPTED = 130


class DiffplanError(Exception):
    """Base class: an error with a message meant for the user (no traceback)."""

    exit_code = EXIT_INVALID


@dataclass(frozen=True)
class Location:
    file: str
    line: int  # 1-based
    col: int  # 1-based

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.col}"


class ProblemError(DiffplanError):
    """An invalid problem file or override: `file:line:col: key.path: message`."""

    exit_code = EXIT_INVALID

    def __init__(self, message: str, *, path: str = "", location: Location | None = None,
                 file: str | None = None):
        self.message = message
        self.path = path
        self.location = location
        self.file = file
        super().__init__(str(self))

    def __str__(self) -> str:
        where = str(self.location) if self.location else (self.file or "")
        parts = [p for p in (where, self.path) if p]
        return ": ".join(parts + [self.message])


class StageError(DiffplanError):
    """A stage could not run (missing upstream, bad artifact, numerical failure)."""

    exit_code = EXIT_INVALID


class CheckFailed(DiffplanError):
    """`check` found the system not controllable (or a boundary failing on positive measure)."""

    exit_code = EXIT_CHECK_FAILED
