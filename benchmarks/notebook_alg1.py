"""Algorithm 1 as the authors' notebook runs it, next to diffplan's `kl`, timed in one process.

    python benchmarks/notebook_alg1.py                 # 22 baseline epochs, then diffplan until it gets there
    python benchmarks/notebook_alg1.py --epochs 5 --quick   # a smoke run

The baseline is a re-implementation, from the notebook's description, of its
training loop on the 5-D bilinear system (x1' = u1, x2' = u2, x3' = x2 u1,
x4' = x3 u1, x5' = x4 u1, box (-4, 4)^5, target N(0, 0.5 I), uniform noise):

- 700 particles drawn uniformly on the box; 100 explicit Euler steps of dt 0.05;
- the policy an MLP 6-150-200-20-2 with ReLU on (x, t);
- after every step the state clamped to the box with `torch.where`;
- the loss the mean over 20 snapshot times t_k = k T / 20 (k = 1..20) of a KDE
  estimate of KL(p^c_{t_k} || p^f_{T - t_k}): Gaussian kernels of Scott's
  bandwidth per coordinate (each cloud's std times n^(-1/9), held fixed under
  differentiation) from full pairwise distances (`torch.cdist`), leave-one-out for
  the controlled cloud, the forward cloud at T - t_k from diffplan's forward
  stage (2000 particles, 21 snapshots, the same for both runs);
- Adam at lr 5e-3, autograd anomaly detection switched on after the first
  epoch, as the notebook does.

Both runs are then scored by one yardstick, outside their timed loops: the
baseline's loss, without gradients, on one fixed seeded set of start particles
and references. Printed: the seconds per epoch of each (median), the yardstick
after each epoch, and the time diffplan's `kl` (its own estimator and rollout,
at the notebook's sizes) needs to reach the yardstick value the baseline
reaches after `--epochs` epochs, as a ratio of the two times: one row per
configuration in ROWS (its default terminal weight, the notebook's uniform
weighting, and that with a larger step on fewer particles), each the median
over its seeds (train.seed 0, 1, 2: the network's initialisation and draws).
The notebook itself is not in this repository: how close the re-implementation's
epoch time is to the notebook's own can only be measured where both run.
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BOX, D, M, DT, STEPS, SNAPS, PARTICLES = 4.0, 5, 2, 0.05, 100, 20, 700


class NotebookPolicy(nn.Module):
    """MLP 6-150-200-20-2, ReLU, on the concatenation (x, t)."""

    def __init__(self, seed: int = 0):
        super().__init__()
        torch.manual_seed(seed)
        self.layers = nn.Sequential(nn.Linear(D + 1, 150), nn.ReLU(), nn.Linear(150, 200), nn.ReLU(),
                                    nn.Linear(200, 20), nn.ReLU(), nn.Linear(20, M))

    def forward(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.layers(torch.cat([x, t[:, None]], 1))


def dynamics(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    u1, u2 = u[:, 0], u[:, 1]
    return torch.stack([u1, u2, x[:, 1] * u1, x[:, 2] * u1, x[:, 3] * u1], 1)


def log_kde(q: torch.Tensor, pts: torch.Tensor, loo: bool) -> torch.Tensor:
    """log phat(q): Gaussian kernels, Scott's bandwidth per coordinate of `pts` (detached), from
    the full distance matrix of the rescaled points."""
    h = (pts.detach().std(0) * len(pts) ** (-1.0 / (D + 4))).clamp_min(1e-6)  # (D,)
    d2 = torch.cdist(q / h, pts / h) ** 2
    logk = -0.5 * d2
    if loo:
        logk = logk + torch.diag(torch.full((len(q),), -1e30))
    n = len(pts) - (1 if loo else 0)
    return (torch.logsumexp(logk, 1) - math.log(n) - 0.5 * D * math.log(2 * math.pi)
            - torch.log(h).sum())


def rollout_loss(policy, z: torch.Tensor, refs: list[torch.Tensor]) -> torch.Tensor:
    """The notebook's loss: Euler rollout, clamped to the box, KDE-KL at the 20 snapshots."""
    every = STEPS // SNAPS
    losses = []
    for k in range(STEPS):
        t = torch.full((len(z),), k * DT)
        z = z + DT * dynamics(z, policy(t, z))
        z = torch.where(z > BOX, torch.full_like(z, BOX), torch.where(z < -BOX, torch.full_like(z, -BOX), z))
        if (k + 1) % every == 0:
            ref = refs[(k + 1) // every - 1]
            losses.append((log_kde(z, z, True) - log_kde(z, ref, False)).mean())
    return torch.stack(losses).mean()


def references(forward_particles: torch.Tensor) -> list[torch.Tensor]:
    """The forward clouds at T - t_k for k = 1..20 (forward snapshot 20 - k of 21)."""
    return [forward_particles[SNAPS - k] for k in range(1, SNAPS + 1)]


def start(gen: torch.Generator) -> torch.Tensor:
    return (torch.rand(PARTICLES, D, generator=gen) * 2 - 1) * BOX


def yardstick(policy, refs, z0) -> float:
    with torch.no_grad():
        return float(rollout_loss(policy, z0, refs))


# diffplan's rows: (label, overrides beyond the notebook's sizes, seeds). diffplan weights its
# terminal snapshot 10x by default (train.terminal_weight), a different objective from the
# notebook's uniform mean that the yardstick measures; the first row keeps it, the others use
# the notebook's weighting.
ROWS = [
    ("diffplan `kl`, its default terminal weight 10", [], 1),
    ("diffplan `kl`, the notebook's weighting (terminal_weight 1)", ["train.terminal_weight=1"], 3),
    ("the same, lr 1e-2 and 350 particles", ["train.terminal_weight=1", "train.lr=1e-2", "train.particles=350"], 3),
    ("the same, lr 1e-2 and 200 particles", ["train.terminal_weight=1", "train.lr=1e-2", "train.particles=200"], 3),
    ("the same, lr 2e-2 and 350 particles", ["train.terminal_weight=1", "train.lr=2e-2", "train.particles=350"], 3),
]


def _diffplan_until(overrides, seed, goal, refs, z_eval, max_epochs, fwd, system) -> dict:
    """diffplan's `kl` epochs (train.seed `seed`) until the yardstick reaches `goal`."""
    from diffplan.numerics.nets import MLP
    from diffplan.problem.loader import load_problem
    from diffplan.stages.train import KLTrainer, _generator, _net_config

    problem = load_problem(ROOT / "problems" / "five_d_bilinear.yaml", overrides + [f"train.seed={seed}"])
    net = MLP(_net_config(problem, problem.train, system.m, problem.horizon, fwd.particles), seed=seed)
    trainer = KLTrainer(problem, system, fwd, net)
    opt = torch.optim.Adam(net.parameters(), lr=problem.train.lr)
    times, mark = [], math.inf
    for e in range(max_epochs):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        trainer.epoch_loss(_generator(seed, 3, e)).backward()
        opt.step()
        times.append(time.perf_counter() - t0)
        mark = yardstick(lambda t, x: net(t, x), refs, z_eval)
        if mark <= goal:
            break
    return {"reached": mark <= goal, "epochs": len(times), "seconds": round(sum(times), 2),
            "s_per_epoch": statistics.median(times), "mark": mark}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=22, help="baseline epochs (the notebook's 22)")
    ap.add_argument("--max-diffplan-epochs", type=int, default=400)
    ap.add_argument("--quick", action="store_true", help="diffplan's first row only, one seed (a smoke run)")
    args = ap.parse_args(argv)

    from diffplan.numerics.system import compile_system
    from diffplan.problem.loader import load_problem
    from diffplan.stages.forward.stage import load_forward, run_forward

    overrides = ["horizon=5.0", "dt=0.05", "forward.particles=2000", "forward.snapshots=21",
                 "train.algorithm=kl", "train.loss=kl", "train.particles=700", "train.loss_snapshots=20",
                 "train.hidden=[150,200,20]", "train.activation=relu", "train.lr=5e-3"]
    problem = load_problem(ROOT / "problems" / "five_d_bilinear.yaml", overrides)
    system = compile_system(problem)
    out = Path(tempfile.mkdtemp(prefix="nb_fwd_"))
    fwd = load_forward(out, run_forward(problem, system, out))
    ref_all = torch.as_tensor(np.array(fwd.particles), dtype=torch.float32)
    refs = references(ref_all)
    z_eval = start(torch.Generator().manual_seed(12345))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads", file=sys.stderr)

    # ---- the baseline, as the notebook runs it
    policy = NotebookPolicy(seed=0)
    opt = torch.optim.Adam(policy.parameters(), lr=5e-3)
    gen = torch.Generator().manual_seed(0)
    base_times, base_marks = [], []
    try:
        for e in range(args.epochs):
            t0 = time.perf_counter()
            opt.zero_grad()
            loss = rollout_loss(policy, start(gen), refs)
            loss.backward()
            opt.step()
            base_times.append(time.perf_counter() - t0)
            if e == 0:
                torch.autograd.set_detect_anomaly(True)  # the notebook turns it on after its first epoch
            base_marks.append(yardstick(policy, refs, z_eval))
            print(f"baseline epoch {e + 1}: {base_times[-1]:.2f} s, loss {float(loss.detach()):.4g}, "
                  f"yardstick {base_marks[-1]:.4g}", file=sys.stderr, flush=True)
    finally:
        torch.autograd.set_detect_anomaly(False)
    goal = base_marks[-1]
    base_total = sum(base_times)

    # ---- diffplan's kl, scored by the same yardstick: each row one configuration over seeds
    rows = []
    for label, extra, seeds in ROWS[: 1 if args.quick else None]:
        runs = [_diffplan_until(overrides + extra, seed, goal, refs, z_eval, args.max_diffplan_epochs, fwd, system)
                for seed in range(seeds if not args.quick else 1)]
        rows.append((label, runs))
        for seed, r in enumerate(runs):
            print(f"{label}, seed {seed}: {r}", file=sys.stderr, flush=True)

    print("| run | seeds | s/epoch (median) | epochs (median) | seconds (median) | yardstick | "
          "time to the baseline's loss |")
    print("|---|---|---|---|---|---|---|")
    print(f"| notebook loop (re-implemented) | 1 | {statistics.median(base_times):.3f} | {args.epochs} | "
          f"{base_total:.1f} | {goal:.4g} | 1x |")
    for label, runs in rows:
        done = [r for r in runs if r["reached"]]
        per = statistics.median(r["s_per_epoch"] for r in runs)
        if len(done) == len(runs):
            secs = statistics.median(r["seconds"] for r in runs)
            each = ", ".join(f"{r['seconds']:.1f}" for r in runs)
            print(f"| {label} | {len(runs)} | {per:.3f} | {statistics.median(r['epochs'] for r in runs):g} | "
                  f"{secs:.1f} ({each}) | "
                  f"{max(r['mark'] for r in runs):.4g} | {base_total / secs:.1f}x faster |")
        else:
            print(f"| {label} | {len(runs)} | {per:.3f} | not reached by {len(runs) - len(done)} of {len(runs)} "
                  f"in {args.max_diffplan_epochs} | | | |")
    print(f"\nbaseline per epoch {statistics.median(base_times):.3f} s (median of {args.epochs})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
