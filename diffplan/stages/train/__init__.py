"""Stage `train`: the feedback law pi(t, x), by one of four algorithms (`ALGORITHMS`).

    algo = resolve_algorithm(problem)          # score | kl | gramian | kde
    meta = run_train(problem, system, forward, out)
    ctrl = load_controller(out, meta, problem, system, forward)
    u = ctrl(t, x)                             # t in [0, T] (controlled time), x (B, d) -> (B, m)

- `score` (Algorithm 2, `score.py`): KDE nonholonomic-score targets Y_i log p^f_{t_k}(X_j)
  at every forward snapshot (cached as targets.npy), a network s_theta(t, x)
  fitted to them by least squares; pi(t, x) = s_theta(T - t, x) - grad_c log p_n(x).
- `kl` (Algorithm 1, `kl.py`): a controller network trained by backpropagation through
  the reverse rollout, loss the KDE-KL (or energy distance) to p^f_{T - t_k}.
- `gramian` (LTI, `gramian.py`): pi(t, x) = B^T grad log p^f_{T-t}(x) from the closed-form law.
- `kde` (`kde_control.py`): Algorithm 2's controller with the KDE score evaluated on the fly.

With `rollout.handover` > 0, `load_controller` wraps a score or kl law in a
`HandoverController` (`handover.py`): the KDE field where the forward density is low.

The optimisation loop (`loop.fit`) is one function shared by the two network
algorithms: a step function computes a minibatch loss and its gradients,
gradients pass `_all_reduce_gradients` (the data-parallel point; a no-op in
one process), Adam steps with the scheduled learning rate. Ctrl-C keeps the
best model so far and a resumable checkpoint (meta["complete"] is False).

Artifact: meta (JSON: algorithm, settings, network config, normalisation,
time map, loss history, wall time), weights.pt (state_dict of tensors,
loaded with weights_only=True), targets.npy (score), checkpoint.pt and
train_state.json (resume).

Modules: `common` (artifact names, resolution, seeded streams, helpers),
`controller` (the `Controller` interface, `ObstacleGuard`), `loop` (the fit loop,
checkpoints), one module per algorithm, and `stage` (`ALGORITHMS`, `run_train`,
`load_controller`). Everything is re-exported here.
"""
from __future__ import annotations

from .common import CHECKPOINT, FORMAT, TARGETS, TRAIN_STATE, WEIGHTS, _generator, _net_config, resolve_algorithm
from .controller import Controller, ObstacleGuard
from .gramian import GramianController, train_gramian
from .handover import HandoverController
from .kde_control import KDEController, train_kde
from .kl import (KLSetup, KLTrainer, PolicyNetController, _reflector, closed_loop_velocity, energy_distance,
                 kl_setup, train_kl)
from .loop import LoopState, fit
from .score import ScoreNetController, one_cpu_thread, score_targets, train_score
from .stage import ALGORITHMS, load_controller, run_train

__all__ = [
    "ALGORITHMS", "CHECKPOINT", "FORMAT", "TARGETS", "TRAIN_STATE", "WEIGHTS",
    "Controller", "GramianController", "HandoverController", "KDEController", "KLSetup", "KLTrainer",
    "LoopState",
    "ObstacleGuard", "PolicyNetController", "ScoreNetController",
    "closed_loop_velocity", "energy_distance", "fit", "kl_setup", "load_controller", "one_cpu_thread",
    "resolve_algorithm", "run_train", "score_targets",
    "train_gramian", "train_kde", "train_kl", "train_score",
    # private helpers the benchmarks and tests reach for
    "_generator", "_net_config", "_reflector",
]
