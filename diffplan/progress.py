"""Progress on stderr: a rich bar on a terminal, nothing (or sparse log lines) otherwise.

    with progress("forward", total=n_steps) as bar:
        for k in range(n_steps):
            ...
            bar.advance(1, loss=float(loss))   # keyword fields shown beside the bar
"""
from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from typing import Iterator

__all__ = ["interactive", "progress", "log"]


def interactive() -> bool:
    """Bars and colour only on a terminal, and never with NO_COLOR set."""
    return sys.stderr.isatty() and "NO_COLOR" not in os.environ and os.environ.get("TERM") != "dumb"


class _Bar:
    def __init__(self, prog, task):
        self._prog, self._task = prog, task

    def advance(self, n: float = 1, **fields: float) -> None:
        if self._prog is not None:
            info = "  ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in fields.items())
            self._prog.update(self._task, advance=n, info=info)


@contextmanager
def progress(description: str, total: float | None) -> Iterator[_Bar]:
    if not interactive():
        yield _Bar(None, None)
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    prog = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
                    console=Console(stderr=True), transient=False)
    with prog:
        task = prog.add_task(description, total=total, info="")
        yield _Bar(prog, task)


def log(message: str) -> None:
    """A line on stderr (never stdout: stdout is for results)."""
    print(message, file=sys.stderr, flush=True)
