"""CPU thread settings: the user's `--threads` choice, and the stage default it overrides."""
from __future__ import annotations

from contextlib import contextmanager
from contextvars import ContextVar
from typing import Iterator

__all__ = ["chosen_threads", "cpu_threads", "one_cpu_thread"]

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


@contextmanager
def one_cpu_thread(device):
    """One intra-op thread on a CPU while the block runs (restored after), unless the user
    chose a count with `--threads`, which then wins.

    The tensors of KDE blocks and minibatch regression are too small to gain from a
    second thread, and on shared cores OpenMP waits cost 2-30x (measured: unicycle
    KDE targets 3.7 s on one thread, 122 s on two under load; a score step 32 vs
    362 ms). Algorithm 1 (`kl`) is not pinned: it runs on torch's default threads.
    """
    import torch

    threads = torch.get_num_threads()
    if str(device).startswith("cpu") and chosen_threads() == 0:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
