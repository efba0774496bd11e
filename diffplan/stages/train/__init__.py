"""Stage `train`: the feedback law pi(t, x), by one of four algorithms (`ALGORITHMS`, `registry.py`).

    algo = algorithm_of(problem)               # ALGORITHMS[score | kl | gramian | kde]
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
the loss and gradients pass `_all_reduce` (the data-parallel point: summed
over the processes, a no-op in one), Adam steps with the scheduled learning rate. Ctrl-C keeps the
best model so far and a resumable checkpoint (meta["complete"] is False).

Artifact: meta (JSON: algorithm, settings, network config, normalisation,
time map, loss history, wall time), weights.pt (state_dict of tensors,
loaded with weights_only=True), targets.npy (score), checkpoint.pt and
train_state.json (resume).

Modules: `registry` (`ALGORITHMS`: per algorithm its trainer, loader, forward process,
guard and handover; `resolve_algorithm`, torch-free), `common` (artifact names, seeded
streams, helpers), `controller` (the `Controller` interface, `ObstacleGuard`), `loop` (the
fit loop, checkpoints), one module per algorithm, and `stage` (`run_train`,
`load_controller`). Everything is re-exported here, each name imported when first used, so
that `registry` (and the option choices made from it) loads without torch.
"""
from __future__ import annotations

from ..._lazy import lazy_exports

_EXPORTS = {
    ".registry": ("ALGORITHMS", "Algorithm", "algorithm_of", "resolve_algorithm"),
    ".common": ("CHECKPOINT", "FORMAT", "TARGETS", "TRAIN_STATE", "WEIGHTS", "_generator", "_net_config"),
    ".controller": ("Controller", "ObstacleGuard"),
    ".gramian": ("GramianController", "train_gramian"),
    ".handover": ("HandoverController",),
    ".kde_control": ("KDEController", "train_kde"),
    ".kl": ("KLSetup", "KLTrainer", "PolicyNetController", "_reflector", "closed_loop_velocity", "energy_distance",
            "kl_setup", "train_kl"),
    ".loop": ("LoopState", "fit"),
    ".score": ("ScoreNetController", "score_targets", "train_score"),
    ".stage": ("load_controller", "run_train"),
}
__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
