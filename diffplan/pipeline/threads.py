"""CPU thread settings: the user's `--threads` choice, and the stage default it overrides."""
from __future__ import annotations

from contextlib import contextmanager
from contextvars import ContextVar
from typing import Iterator

__all__ = ["chosen_threads", "compute_threads", "cpu_threads", "intra_op_threads", "probe_threads", "PROBE_MARGIN"]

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


# The probe: one hidden layer of the score fit, forward (a matmul and a SiLU) on a slice of a
# minibatch: what the fit's intra-op threads are for. About 0.06 s in all on 2 cores.
_PROBE_ROWS, _PROBE_IN, _PROBE_OUT = 4096, 128, 128
# More threads are used unless they are slower than one (ratio < PROBE_MARGIN): where other
# work holds the cores, OpenMP's waits make them several times slower (a clear signal), while
# on an idle machine this VM measured anything from 1.1x to 1.9x for the same layer (noise
# that a higher margin would turn into a lost core).
PROBE_MARGIN = 1.0


@contextmanager
def intra_op_threads(n: int) -> Iterator[None]:
    """torch's intra-op thread count set to n while the block runs, restored after; unlike
    `cpu_threads` it records no user choice (a stage's own scheduling)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _probe_layer():
    """The probe's input and weight, seeded: (x (rows, in), w (in, out))."""
    import torch

    gen = torch.Generator().manual_seed(0)
    return torch.randn(_PROBE_ROWS, _PROBE_IN, generator=gen), torch.randn(_PROBE_IN, _PROBE_OUT, generator=gen)


def _probe_seconds(threads: int, reps: int = 5, layer=None) -> float:
    """Best-of-reps time of the probe layer (`_probe_layer()` when not given) on `threads`
    intra-op threads."""
    import time

    import torch

    x, w = layer if layer is not None else _probe_layer()
    best = float("inf")
    with intra_op_threads(threads):
        for _ in range(reps + 1):  # the first warms the thread pool
            t0 = time.perf_counter()
            float(torch.nn.functional.silu(x @ w).sum())
            best = min(best, time.perf_counter() - t0)
    return best


def probe_threads(available: int | None = None) -> tuple[int, float]:
    """(threads, speed-up): torch's default count unless the probe layer runs slower on it
    than on one thread (ratio below PROBE_MARGIN), else 1; and the measured ratio.

    Measured rather than fixed because it depends on what else holds the cores: on an idle
    2-core machine two threads ran the unicycle's score-fit step 1.4x to 1.9x faster than one
    (`python benchmarks/threads.py`), while with the other core busy OpenMP's waits make two
    threads slower than one, several times so for small tensors.
    """
    import torch

    n = int(available or torch.get_num_threads())
    if n <= 1:
        return 1, 1.0
    layer = _probe_layer()
    one = many = float("inf")
    for _ in range(3):  # interleaved, so that a drift in the machine's speed hits both alike
        one = min(one, _probe_seconds(1, reps=2, layer=layer))
        many = min(many, _probe_seconds(n, reps=2, layer=layer))
    ratio = one / max(many, 1e-9)
    return (n if ratio >= PROBE_MARGIN else 1), ratio


@contextmanager
def compute_threads(device) -> Iterator[dict]:
    """Thread counts for Algorithm 2's train stage while the block runs (restored after).

    Yields {"threads": the intra-op count set for the score fit, "workers": how many KDE
    snapshots to compute at once, one torch thread each (`score_targets(workers=)`),
    "probe_speedup": the probe's ratio or None}. With `--threads n`: n and n. Otherwise, on a
    CPU: workers = all cores (each snapshot's arithmetic is then one thread's, so the targets do
    not depend on the count, and single-threaded workers lose nothing to OpenMP's waits when
    other work holds a core), and the fit's intra-op count from `probe_threads()`.
    """
    import torch

    before = torch.get_num_threads()
    info = {"threads": before, "workers": before, "probe_speedup": None}
    if str(device).startswith("cpu") and chosen_threads() == 0:
        n, ratio = probe_threads(before)
        info = {"threads": n, "workers": before, "probe_speedup": round(ratio, 3)}
        torch.set_num_threads(n)
    elif not str(device).startswith("cpu"):
        info["workers"] = 1
    try:
        yield info
    finally:
        torch.set_num_threads(before)
