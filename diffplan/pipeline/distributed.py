"""Data-parallel training under torchrun (docs/cli.md#data-parallel-training).

    torchrun --standalone --nproc-per-node 2 -m diffplan train problem.yaml

torchrun starts the processes and sets RANK, WORLD_SIZE and the rendezvous; `train` then joins a
`torch.distributed` group (gloo on CPU, nccl on CUDA). Algorithm 2's score fit splits the KDE
targets' snapshots over the ranks and gathers them, and splits each minibatch: every rank draws the
same global minibatch (same seed), takes its share, and the gradients are summed over the ranks,
so the model is the one process's with the same global batch, to float tolerance (the sums run in
another order). Rank 0 computes the upstream stages and writes the artifact into the cache; the
other ranks compute alongside it into a scratch folder that is deleted. Algorithm 1 (`kl`) splits
each epoch's rollout particles: every rank draws the same start, rolls out its share, and the
shares' states are gathered with a gather that carries gradients (`gather_rows`), since the energy
distance and the KDE-KL are not sums over particles; its warm start (`train.init: score`) is the
split score fit above. The laws with no fit (`kde`, `gramian`) run on rank 0 alone.
"""
from __future__ import annotations

import contextlib
import io
import os
import tempfile
from pathlib import Path

from ..errors import DiffplanError

__all__ = ["launched", "world", "gather_rows", "train"]


def launched() -> bool:
    """Started by torchrun (or a launcher that sets the same variables) with more than one process."""
    try:
        return int(os.environ.get("WORLD_SIZE", "1")) > 1
    except ValueError:
        return False


def world() -> tuple[int, int]:
    """(world size, rank) of the current group; (1, 0) outside one."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size(), dist.get_rank()
    return 1, 0


def gather_rows(x, sizes: list[int]):
    """Every rank's rows of x concatenated in rank order, differentiably: rank r holds sizes[r]
    rows (the shares may differ by one; they are padded to the largest for the collective and the
    padding dropped), and the backward sends each rank the sum over ranks of its rows' gradients."""
    import warnings

    import torch
    import torch.distributed as dist
    import torch.distributed._functional_collectives as fc

    per = max(sizes)
    pad = per - x.shape[0]
    if pad:
        x = torch.cat([x, x.new_zeros((pad, *x.shape[1:]))])
    gather = getattr(fc, "all_gather_single_autograd", None) or fc.all_gather_tensor_autograd
    with warnings.catch_warnings():  # torch marks each of its autograd gathers deprecated for the next
        warnings.simplefilter("ignore", FutureWarning)
        out = gather(x.contiguous(), 0, dist.group.WORLD)
    if hasattr(out, "wait"):
        out = out.wait()
    keep = torch.cat([torch.arange(r * per, r * per + n, device=out.device) for r, n in enumerate(sizes)])
    return out.index_select(0, keep)


def _join(device: str) -> None:
    import torch
    import torch.distributed as dist

    if not dist.is_available():
        raise DiffplanError("torchrun: this torch has no torch.distributed")
    if device.startswith("cuda"):
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")


def train(pipe, *, resume: bool = False):
    """The train stage with every rank of the torchrun group: rank 0's artifact, None on the others."""
    import torch.distributed as dist

    from ..stages.train.registry import algorithm_of
    from .registry import STAGES

    algo = algorithm_of(pipe.problem).name
    if resume:
        raise DiffplanError("torchrun: --resume is for one process; rerun without torchrun to resume")
    if pipe.problem.start is not None:
        raise DiffplanError("torchrun: a problem with a `start` trains two laws; run it in one process")
    _join(pipe.device)
    try:
        size, rank = world()
        if rank == 0:
            for up in STAGES["train"].upstream_of(pipe.problem):
                pipe.get(up)
        dist.barrier()  # the upstream artifacts are in the cache for every rank
        cached = "train" not in pipe.force and pipe.cache.get("train", pipe.key("train")) is not None
        dist.barrier()  # every rank has looked before rank 0 can write
        art = None
        if rank == 0:
            art = pipe.get("train")
        elif not cached and algo in ("score", "kl"):
            with tempfile.TemporaryDirectory(prefix=f"diffplan-rank{rank}-") as tmp:
                out = Path(tmp) / "train"
                out.mkdir()
                with contextlib.redirect_stderr(io.StringIO()):  # rank 0 speaks for the group
                    pipe._produce("train", out)
        dist.barrier()
        return art
    finally:
        dist.destroy_process_group()
