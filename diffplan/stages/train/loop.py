"""The optimisation loop shared by the two network algorithms (`score`, `kl`).

A step function computes a minibatch loss and its gradients, both pass
`_all_reduce` (the data-parallel point: summed over the processes, a no-op in
one),
Adam steps with the scheduled learning rate. Every evaluation writes a
resumable checkpoint (checkpoint.pt, train_state.json); Ctrl-C keeps the best
model so far.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch

from ...errors import NumericalError
from ...pipeline.fileio import save_torch, write_text
from ...progress import log, progress
from .common import CHECKPOINT, TRAIN_STATE

__all__ = ["LoopState", "fit"]


@dataclass
class LoopState:
    epoch: int = 0  # next epoch to run
    history: list = field(default_factory=list)  # {epoch, train, val}
    best: float = math.inf
    best_epoch: int = -1
    running: float = 0.0  # sum of the training losses since the last evaluation
    n_run: int = 0  # how many
    eval_s: float = 0.0  # seconds in evaluations and checkpoints (this process): a budget's cost model
    step_s: float = 0.0  # seconds in the steps (this process)
    step_marks: list = field(default_factory=list)  # [epoch, step_s] at each evaluation (this process)


def _all_reduce(model: torch.nn.Module, loss: float) -> float:
    """Data-parallel point: each process's loss (and its gradients) is its part of the global
    minibatch's, so both are summed over the processes, in one collective; the global loss is
    returned. Without torch.distributed: the loss, nothing done."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()):
        return loss
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    flat = torch.cat([*(g.reshape(-1) for g in grads), torch.tensor([loss], dtype=grads[0].dtype,
                                                                    device=grads[0].device)])
    dist.all_reduce(flat)
    offset = 0
    for g in grads:
        g.copy_(flat[offset:offset + g.numel()].view_as(g))
        offset += g.numel()
    return float(flat[-1])


def _lr_at(opts, epoch: int) -> float:
    if opts.lr_schedule == "cosine" and opts.epochs > 0:
        return opts.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * epoch / opts.epochs)))
    return opts.lr


def _state_copy(model) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _resume_epoch(resume: Path | None) -> int:
    if resume is None:
        return 0
    return int(json.loads((Path(resume) / TRAIN_STATE).read_text())["epoch"])


def _save_checkpoint(out: Path, model, opt, best: dict, state: LoopState) -> None:
    """checkpoint.pt (tensors and plain containers only) and train_state.json, each written to a
    temporary name and renamed, so an interrupt mid-write never leaves a torn checkpoint."""
    tmp = out / (CHECKPOINT + ".tmp")
    save_torch({"model": model.state_dict(), "optimizer": opt.state_dict(), "best": best}, tmp)
    tmp.replace(out / CHECKPOINT)
    tmp = out / (TRAIN_STATE + ".tmp")
    write_text(tmp, json.dumps({"epoch": state.epoch, "history": state.history, "best": state.best,
                                "best_epoch": state.best_epoch, "running": state.running,
                                "n_run": state.n_run}))
    tmp.replace(out / TRAIN_STATE)


def fit(model: torch.nn.Module, step: Callable[[int], float], validate: Callable[[], float], opts,
        out: Path, *, eval_every: int, label: str, resume: Path | None = None) -> tuple[LoopState, dict, bool]:
    """Adam on `step(epoch)` (which computes a minibatch loss and calls backward, returning it).

    Returns (state, best state_dict, complete). Every eval writes a checkpoint; Ctrl-C stops
    cleanly, keeping the best model so far.
    """
    opt = torch.optim.Adam(model.parameters(), lr=opts.lr)
    state = LoopState()
    best = _state_copy(model)
    if resume is not None:
        ck = torch.load(Path(resume) / CHECKPOINT, weights_only=True, map_location="cpu")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        best = ck["best"]
        st = json.loads((Path(resume) / TRAIN_STATE).read_text())
        state = LoopState(epoch=int(st["epoch"]), history=list(st["history"]), best=float(st["best"]),
                          best_epoch=int(st["best_epoch"]), running=float(st.get("running", 0.0)),
                          n_run=int(st.get("n_run", 0)))
        log(f"diffplan: train: resuming at epoch {state.epoch} of {opts.epochs}")

    def evaluate(epoch: int, train_loss: float | None) -> None:
        t0 = time.perf_counter()
        val = float(validate())
        state.history.append({"epoch": epoch, "train": train_loss, "val": val})
        state.step_marks.append([epoch, state.step_s])  # timing: not in the history, which is deterministic
        if val < state.best or not math.isfinite(state.best):
            state.best, state.best_epoch = val, epoch
            best.update(_state_copy(model))
        _save_checkpoint(out, model, opt, best, state)
        state.eval_s += time.perf_counter() - t0

    complete = True
    try:
        if not state.history:
            with torch.no_grad():
                evaluate(0, None)  # the untrained loss: what the training has to improve on
        with progress(label, total=opts.epochs) as bar:
            bar.advance(state.epoch)
            for epoch in range(state.epoch, opts.epochs):
                t_step = time.perf_counter()
                for g in opt.param_groups:
                    g["lr"] = _lr_at(opts, epoch)
                opt.zero_grad(set_to_none=True)
                loss = _all_reduce(model, step(epoch))
                if not math.isfinite(loss):
                    raise NumericalError(f"{label}: the training diverged (the loss is {loss} at epoch "
                                         f"{epoch}); the likely cause is too large a learning rate: try a "
                                         f"smaller train.lr (now {opts.lr:g})")
                opt.step()
                state.running += loss
                state.n_run += 1
                state.epoch = epoch + 1
                state.step_s += time.perf_counter() - t_step
                if state.epoch % eval_every == 0 or state.epoch == opts.epochs:
                    model.eval()
                    with torch.no_grad():
                        evaluate(state.epoch, state.running / max(state.n_run, 1))
                    model.train()
                    state.running, state.n_run = 0.0, 0
                bar.advance(1, loss=float(loss))
    except KeyboardInterrupt:
        complete = False
        log(f"diffplan: train interrupted at epoch {state.epoch}; keeping the best model "
            f"(epoch {state.best_epoch}, val {state.best:.4g})")
        _save_checkpoint(out, model, opt, best, state)
    model.eval()
    return state, best, complete
