"""CPU thread settings: the user's `--threads` choice, and the stage default it overrides."""
from __future__ import annotations

from contextlib import contextmanager
from contextvars import ContextVar
from typing import Iterator

__all__ = ["chosen_threads", "compute_threads", "cpu_threads", "probe_threads", "PROBE_MARGIN"]

_CHOSEN: ContextVar[int] = ContextVar("diffplan_threads", default=0)


def chosen_threads() -> int:
    """The thread count set by an enclosing `cpu_threads(n)`, n > 0; 0 when the user chose none."""
    return _CHOSEN.get()


@contextmanager
def cpu_threads(n: int) -> Iterator[None]:
    """torch's intra-op CPU threads set to `n` while the block runs, the previous count restored
    after. With a CUDA device it still limits the CPU side. An execution setting, like the
    device: no cache key depends on it.

    Args:
        n: the thread count; 0 leaves torch's default (all cores).

    Returns:
        A context manager.
    """
    if n <= 0:
        yield
        return
    import torch

    before = torch.get_num_threads()
    token = _CHOSEN.set(int(n))
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)
        _CHOSEN.reset(token)


# The probe: one KDE-like kernel block (a matmul of augmented coordinates, then exp and a row
# sum), the hot loop of Algorithm 2's targets; its per-entry cost is also a fair guide to the
# score fit's minibatch matmuls. ~30 ms on one core.
_PROBE_ROWS, _PROBE_COLS, _PROBE_K = 256, 8192, 8
# More threads must beat one by this factor to be used: a tie goes to one thread, which
# wastes nothing when another process holds the other cores.
PROBE_MARGIN = 1.2


def _probe_seconds(threads: int, reps: int = 3) -> float:
    """Best-of-reps time of the probe block on `threads` intra-op threads."""
    import time

    import torch

    gen = torch.Generator().manual_seed(0)
    a = torch.randn(_PROBE_ROWS, _PROBE_K, generator=gen)
    b = torch.randn(_PROBE_K, _PROBE_COLS, generator=gen)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        best = float("inf")
        for _ in range(reps + 1):  # the first warms the thread pool
            t0 = time.perf_counter()
            e = (a @ b).sub_(8.0).exp_()
            float(e.sum())
            best = min(best, time.perf_counter() - t0)
        return best
    finally:
        torch.set_num_threads(before)


def probe_threads(available: int | None = None) -> tuple[int, float]:
    """(threads, speed-up): torch's default count when the probe block runs at least
    PROBE_MARGIN times faster on it than on one thread, else 1; and the measured ratio.

    Measured rather than fixed because it depends on what else holds the cores: on an idle
    2-core machine two threads run the unicycle's KDE blocks 1.75x and its score-fit steps
    1.8x faster than one (`python benchmarks/threads.py`), while with the other core busy
    OpenMP's waits make two threads slower than one, several times so for small blocks.
    """
    import torch

    n = int(available or torch.get_num_threads())
    if n <= 1:
        return 1, 1.0
    ratio = _probe_seconds(1) / max(_probe_seconds(n), 1e-9)
    return (n if ratio >= PROBE_MARGIN else 1), ratio


@contextmanager
def compute_threads(device) -> Iterator[dict]:
    """The thread count of Algorithm 2's KDE targets and score fit while the block runs
    (restored after): the user's `--threads` when given, else on a CPU `probe_threads()`.
    Yields {"threads": n, "probe_speedup": ratio or None} for the artifact's meta.
    """
    import torch

    before = torch.get_num_threads()
    info = {"threads": before, "probe_speedup": None}
    if str(device).startswith("cpu") and chosen_threads() == 0:
        n, ratio = probe_threads(before)
        info = {"threads": n, "probe_speedup": round(ratio, 3)}
        torch.set_num_threads(n)
    try:
        yield info
    finally:
        torch.set_num_threads(before)
