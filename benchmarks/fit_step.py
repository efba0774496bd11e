"""Where one step of the score fit goes: the shipped unicycle's network and minibatch, op by op.

    python benchmarks/fit_step.py                # batch 16384, 128 x 3 SiLU, one thread
    python benchmarks/fit_step.py --threads 2

One step is what `train` repeats (`stages/train/score.py`): gather a minibatch of
(time, state, target) rows, the network forward, the squared error, backward,
Adam. Printed, in this one process:
- the median ms per step of that step, next to a variant that computes the
  first layer's time bias once per snapshot time (200 rows) and gathers it per
  sample, instead of embedding the time of each of the 16384 samples: the same
  function, to see what the time embedding costs;
- torch.profiler's table of the step's operators (self CPU time);
- the rate of the step's largest matmuls (batch x 128 x 128) in GFLOP/s, and of a
  4096 x 4096 float32 matmul on the same threads, for the distance to this machine.
The data are random (the step's cost does not depend on the values).
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch", type=int, default=16384)
    ap.add_argument("--snapshots", type=int, default=200)
    ap.add_argument("--rows", type=int, default=13000, help="samples per snapshot (8000 particles + 5000 extra)")
    ap.add_argument("--reps", type=int, default=6)
    args = ap.parse_args(argv)

    from torch.profiler import ProfilerActivity, profile

    from diffplan.numerics.nets import MLP, NetConfig

    torch.set_num_threads(args.threads)
    K, N, B = args.snapshots, args.rows, args.batch
    cfg = NetConfig(d=3, out=2, hidden=(128, 128, 128), activation="silu", time_features=16, time_scale=5.0,
                    center=(0.0, 0.0), scale=(1.0, 1.0), periodic=((2, 2 * math.pi),))
    net = MLP(cfg, seed=0)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(0)
    X = torch.rand(K * N, 3, generator=g) * 6 - 3
    times = torch.linspace(0, 5, K)
    k_of = torch.arange(K).repeat_interleave(N)
    Tm = times[k_of]
    Y = torch.randn(K * N, 2, generator=g)

    def per_sample(b):
        loss = (net(Tm[b], X[b]) - Y[b]).square().sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    def per_snapshot(b):
        bias = net.time_bias(times)  # (K, hidden0), then gathered per sample
        loss = (net.forward_with_bias(bias[k_of[b]], X[b]) - Y[b]).square().sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    steps = {"time embedding per sample (what train does)": per_sample,
             "time bias per snapshot, gathered": per_snapshot}
    ms = {name: [] for name in steps}
    for _ in range(args.reps):  # alternating, so a load change hits both
        for name, f in steps.items():
            t0 = time.perf_counter()
            for _ in range(10):
                f(torch.randint(K * N, (B,), generator=g))
            ms[name].append(100.0 * (time.perf_counter() - t0))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), batch {B}, network 128 x 3 SiLU")
    print("| step | ms (median of %d x 10 steps) |" % args.reps)
    print("|---|---|")
    for name, v in ms.items():
        print(f"| {name} | {statistics.median(v):.1f} |")

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(10):
            per_sample(torch.randint(K * N, (B,), generator=g))
    print()
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))

    a, w = torch.randn(B, 128), torch.randn(128, 128)
    big = torch.randn(4096, 4096)
    for label, f, flops in ((f"{B} x 128 x 128 matmul", lambda: a @ w, 2.0 * B * 128 * 128),
                            ("4096 x 4096 matmul", lambda: big @ big, 2.0 * 4096 ** 3)):
        f()
        best = math.inf
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(10):
                f()
            best = min(best, (time.perf_counter() - t0) / 10)
        print(f"{label}: {flops / best / 1e9:.1f} GFLOP/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
