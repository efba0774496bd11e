"""Errors and the exit codes they map to: the one table every command uses.

| code | meaning |
|---|---|
| 0 | ok |
| 1 | a check the user asked for failed (`check`: not controllable, or the boundary fails) |
| 2 | invalid input (a problem file, an option, a cache folder that is not diffplan's, a full or read-only cache) or a refused size |
| 3 | internal error: a bug in diffplan (one line; the traceback is written to a file) |
| 4 | a numerical failure at run time (a diverging training or rollout, non-finite values) |
| 130 | interrupted (Ctrl-C / SIGINT) |
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "EXIT_OK", "EXIT_CHECK_FAILED", "EXIT_INVALID", "EXIT_INTERNAL", "EXIT_NUMERICAL", "EXIT_INTERRUPTED",
    "EXIT_CODES", "exit_codes_line", "DiffplanError", "Location", "ProblemError", "StageError", "SizeError",
    "NumericalError", "CheckFailed",
]

EXIT_OK = 0
EXIT_CHECK_FAILED = 1
EXIT_INVALID = 2
EXIT_INTERNAL = 3
EXIT_NUMERICAL = 4
EXIT_INTERRUPTED = 130

#: (code, meaning) in the order of the table above; the CLI's help and the docs render it.
EXIT_CODES = (
    (EXIT_OK, "ok"),
    (EXIT_CHECK_FAILED, "a check failed"),
    (EXIT_INVALID, "invalid input or a refused size"),
    (EXIT_INTERNAL, "internal error"),
    (EXIT_NUMERICAL, "numerical failure (divergence, non-finite values)"),
    (EXIT_INTERRUPTED, "interrupted"),
)


def exit_codes_line() -> str:
    """`0 ok, 1 a check failed, ...`: the table in one line, for help texts."""
    return ", ".join(f"{code} {meaning}" for code, meaning in EXIT_CODES)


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
    """A stage could not run (missing upstream, bad artifact, settings it cannot use)."""

    exit_code = EXIT_INVALID


class SizeError(DiffplanError):
    """A stage would need more memory or disk than the machine has: refused before it allocates."""

    exit_code = EXIT_INVALID


class NumericalError(DiffplanError):
    """A computation diverged or produced non-finite values; nothing is written as a result."""

    exit_code = EXIT_NUMERICAL


class CheckFailed(DiffplanError):
    """`check` found the system not controllable (or a boundary failing on positive measure)."""

    exit_code = EXIT_CHECK_FAILED
