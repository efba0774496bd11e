"""Train-stage speed: Algorithm 1 seconds per epoch, Algorithm 2 KDE-target and fit times.

    python benchmarks/bench_train.py                 # the full figures
    python benchmarks/bench_train.py --quick         # a smoke run (fewer epochs, smaller clouds)
    python benchmarks/bench_train.py --device cuda

Algorithm 1 runs the authors' notebook setting: the 5-D bilinear system, 700
particles, dt 0.05, 100 steps, 20 loss snapshots, MLP 150-200-20 (ReLU),
float32. Figures are printed per loss (kl, energy) and torch thread count. The
comparison with the notebook's own loop, run in the same process, is
`benchmarks/notebook_alg1.py`. Algorithm 2 times the
KDE targets and the network fit on the unicycle for 2,000 and 20,000 particles.
Timings on a shared machine are noisy: run it on an idle one for numbers to quote.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from diffplan.numerics.nets import MLP  # noqa: E402
from diffplan.numerics.system import compile_system  # noqa: E402
from diffplan.problem.loader import load_problem  # noqa: E402
from diffplan.stages.forward.stage import load_forward, run_forward  # noqa: E402
from diffplan.stages.train import KLTrainer, _generator, _net_config, run_train  # noqa: E402


def _forward(problem, device):
    out = Path(tempfile.mkdtemp(prefix="bench_fwd_"))
    meta = run_forward(problem, compile_system(problem), out, device=device)
    return load_forward(out, meta)


def bench_kl(epochs: int, device: str, threads: list[int]) -> None:
    base = ["horizon=5.0", "dt=0.05", "forward.particles=2000", "forward.snapshots=21",
            "train.particles=700", "train.loss_snapshots=20", "train.hidden=[150,200,20]",
            "train.activation=relu", "train.lr=5e-3"]
    print("Algorithm 1, 5-D bilinear: 700 particles, dt 0.05, 100 steps, 20 snapshots, MLP 150-200-20, "
          f"float32, {device}")
    fwd = None
    for loss in ("kl", "energy"):
        problem = load_problem(ROOT / "problems" / "five_d_bilinear.yaml",
                               base + [f"train.loss={loss}", "train.algorithm=kl"])
        if fwd is None:
            fwd = _forward(problem, device)
        system = compile_system(problem)
        for n_threads in threads:
            torch.set_num_threads(n_threads)
            net = MLP(_net_config(problem, problem.train, system.m, problem.horizon, fwd.particles),
                      seed=0).to(device)
            trainer = KLTrainer(problem, system, fwd, net, device=device)
            opt = torch.optim.Adam(net.parameters(), lr=problem.train.lr)
            losses, times = [], []
            for e in range(epochs + 2):
                t0 = time.perf_counter()
                opt.zero_grad(set_to_none=True)
                val = trainer.epoch_loss(_generator(0, 3, e))
                val.backward()
                opt.step()
                if device.startswith("cuda"):
                    torch.cuda.synchronize()
                if e >= 2:  # the first two pay for lazy initialisation
                    times.append(time.perf_counter() - t0)
                losses.append(float(val.detach()))
            first, last = statistics.mean(losses[:3]), statistics.mean(losses[-3:])
            print(f"  loss {loss:6s} threads {n_threads}: {statistics.median(times):.3f} s/epoch "
                  f"(median of {len(times)}); "
                  f"loss {first:.4g} -> {last:.4g} over {len(losses)} epochs")


def bench_score(sizes: list[int], fit_epochs: int, device: str) -> None:
    print(f"Algorithm 2, unicycle: KDE targets at 50 snapshots and a {fit_epochs}-step fit "
          f"(MLP 128-128-128, batch 4096), {device}, {torch.get_num_threads()} threads")
    for n in sizes:
        problem = load_problem(ROOT / "problems" / "unicycle.yaml",
                               [f"forward.particles={n}", "forward.snapshots=50",
                                f"train.epochs={fit_epochs}", "train.algorithm=score"])
        fwd = _forward(problem, device)
        out = Path(tempfile.mkdtemp(prefix="bench_train_"))
        meta = run_train(problem, compile_system(problem), fwd, out, device=device)
        t = meta["timing"]
        print(f"  N = {n:6d}: targets {t['targets_s']:.1f} s ({50 * n} scores), fit {t['fit_s']:.1f} s "
              f"({1e3 * t['fit_s'] / fit_epochs:.1f} ms/step); held-out relative error "
              f"{meta['validation']['relative_error']:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few epochs and smaller clouds")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--only", choices=("kl", "score"), default=None)
    ap.add_argument("--threads", type=int, default=0, help="torch threads for Algorithm 2 (0: torch's default)")
    args = ap.parse_args()
    threads = sorted({1, torch.get_num_threads()})
    if args.only in (None, "kl"):
        bench_kl(5 if args.quick else 20, args.device, threads)
    torch.set_num_threads(args.threads or max(threads))
    if args.only in (None, "score"):
        bench_score([2_000] if args.quick else [2_000, 20_000], 100 if args.quick else 2000, args.device)


if __name__ == "__main__":
    main()
