"""Thread policy: Algorithm 2's two hot loops on one thread and on all cores, and what the probe says.

    python benchmarks/threads.py            # the unicycle's sizes (about a minute on 2 cores)
    python benchmarks/threads.py --quick    # smaller blocks

Times, best of --reps, in this one process:
- KDE snapshots of the unicycle's score targets (the leave-one-out score at
  `fit` particles and the score at `extra` points, of a KDE of `centres` points
  in (x, y, periodic theta)), one per core: one after another on one thread;
  on all intra-op threads; and what `train` does, one snapshot per core, each
  in a thread of its own on one torch thread (`score_targets(workers=n)`);
- one score-fit step (forward, backward, Adam) of the default network on a
  minibatch of `batch` samples;
- `pipeline.threads.probe_threads`, the 0.06 s measurement `train` makes before
  it chooses the fit's threads (all cores unless they are slower than one).
The ratios are what `compute_threads` bets on. The 1-minute load average is
printed with them: with the other cores busy the ratios fall below 1, which is
what the probe is there to see.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from diffplan.numerics.kde import GaussianKDE  # noqa: E402
from diffplan.numerics.nets import MLP, NetConfig  # noqa: E402
from diffplan.pipeline.threads import PROBE_MARGIN, probe_threads  # noqa: E402


def best_of(fn, reps: int) -> float:
    fn()  # warm-up: thread pool, allocator
    best = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def kde_snapshots(centres: int, fit: int, extra: int, n: int, workers: int):
    """n snapshots' KDE scores; workers > 1: a thread pool, each on one torch thread."""
    from concurrent.futures import ThreadPoolExecutor

    from diffplan.pipeline.threads import intra_op_threads

    gen = torch.Generator().manual_seed(0)
    lo, span = torch.tensor([-3.0, -3.0, -math.pi]), torch.tensor([6.0, 6.0, 2 * math.pi])
    clouds = [torch.rand(centres, 3, generator=gen) * span + lo for _ in range(n)]
    q = torch.rand(extra, 3, generator=gen) * 6 - 3

    def one(pts):
        kde = GaussianKDE(pts, bandwidth="scott", periodic=((2, 2 * math.pi),), scale=0.75)
        kde.score(pts[:fit], leave_one_out=True)
        kde.score(q)

    def run():
        if workers == 1:
            for pts in clouds:
                one(pts)
            return
        with intra_op_threads(1), ThreadPoolExecutor(workers) as pool:
            list(pool.map(one, clouds))
    return run


def fit_step(batch: int):
    cfg = NetConfig(d=3, out=2, hidden=(128, 128, 128), activation="silu", time_features=16, time_scale=5.0,
                    periodic=((2, 2 * math.pi),), center=(0.0, 0.0, 0.0), scale=(1.0, 1.0, 1.0))
    net = MLP(cfg, seed=0)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(1)
    t, x, y = torch.rand(batch, generator=gen) * 5, torch.randn(batch, 3, generator=gen), torch.randn(batch, 2,
                                                                                                        generator=gen)

    def run():
        opt.zero_grad(set_to_none=True)
        (net(t, x) - y).square().sum(-1).mean().backward()
        opt.step()
    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller blocks (seconds)")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args(argv)
    cores = torch.get_num_threads()
    centres, fit, extra, batch = (8000, 1000, 500, 4096) if args.quick else (40000, 4000, 2000, 16384)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, {cores} threads by default, load average {load:.2f}", file=sys.stderr)
    rows = []
    snaps = f"{cores} KDE snapshots ({centres} centres, {fit}+{extra} queries)"
    for name, make, many_mode in [
            (f"{snaps}, on {cores} intra-op threads", kde_snapshots(centres, fit, extra, cores, 1), "intra"),
            (f"{snaps}, one per thread (what train does)", kde_snapshots(centres, fit, extra, cores, cores), "pool"),
            (f"score-fit step (batch {batch}, 128x3 MLP), on {cores} intra-op threads", fit_step(batch), "intra")]:
        torch.set_num_threads(1)
        one = best_of(make if many_mode == "intra" else kde_snapshots(centres, fit, extra, cores, 1), args.reps)
        torch.set_num_threads(cores)
        many = best_of(make, args.reps)
        rows.append((name, one, many, one / many))
    n, ratio = probe_threads(cores)
    print(f"| work | 1 thread (s) | {cores} cores (s) | speed-up |")
    print("|---|---|---|---|")
    for name, one, many, r in rows:
        print(f"| {name} | {one:.3f} | {many:.3f} | {r:.2f}x |")
    print(f"| probe_threads (the 0.06 s check train makes) | | | {ratio:.2f}x -> {n} thread(s) "
          f"(margin {PROBE_MARGIN}) |")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"load average after: {load:.2f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
