"""Forward-stage throughput (particle-steps per second) and the peak memory of a large run.

    python benchmarks/bench_forward.py                      # 1e4, 1e5 particles; memory run at 1e6 x 5-D
    python benchmarks/bench_forward.py --sizes 1e4 1e5 1e6 --steps 20 --threads 2 --reps 5
    python benchmarks/bench_forward.py --cases "5-D system" --memory-particles 0

Throughput is measured in the stationary regime (particles drawn from p_n, so
boundary reflections happen at their long-run rate), float32, after one warm-up
step; each case is timed `--reps` times and the best and the median are
printed (the machine may be shared: compare figures from the same run). The memory figure is the peak RSS of a child process running the whole
stage (run_forward: sampling, simulation, 50 snapshots written through a
memmap) for 10^6 particles of the 5-D system.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CASES = [  # (label, problem file, overrides)
    ("unicycle", "unicycle.yaml", ["train.algorithm=score"]),
    ("unicycle+discs", "unicycle_obstacles.yaml", ["train.algorithm=score"]),
    ("5-D system", "five_d_bilinear.yaml", ["train.algorithm=score"]),
    ("5-D isotropic", "five_d_bilinear.yaml", ["train.algorithm=kl"]),
]


def throughput(problem_file: str, overrides: list[str], n: int, steps: int, batch: int,
               reps: int = 1) -> tuple[str, float, float]:
    """(process, best, median) particle-steps per second over `reps` timed runs."""
    import torch

    from diffplan.geometry.free_set import Geometry
    from diffplan.numerics.distributions.laws import noise_distribution
    from diffplan.numerics.system import compile_system
    from diffplan.problem.loader import load_problem
    from diffplan.solvers.sde import euler_maruyama
    from diffplan.stages.forward.stage import forward_sde, resolve_process

    p = load_problem(ROOT / "problems" / problem_file, overrides)
    system, geo = compile_system(p), Geometry.from_problem(p)
    sde = forward_sde(p, system)
    gen = torch.Generator().manual_seed(0)
    x = noise_distribution(p, geo).sample(n, gen, dtype=torch.float32)
    euler_maruyama(sde, x, 1, p.dt, gen, geometry=geo, batch=batch)  # warm-up
    rates = []
    for _ in range(reps):
        tic = time.perf_counter()
        euler_maruyama(sde, x, steps, p.dt, gen, geometry=geo, batch=batch)
        rates.append(n * steps / (time.perf_counter() - tic))
    return resolve_process(p), max(rates), statistics.median(rates)


MEMORY_CHILD = """
import json, resource, sys, time
sys.path.insert(0, {root!r})
from diffplan.stages.forward.stage import run_forward
from diffplan.problem.loader import load_problem
from diffplan.numerics.system import compile_system
p = load_problem({problem!r}, ["train.algorithm=score", "forward.particles={n}", "forward.snapshots=50",
                               "horizon=2.5", "dt=0.05"])
tic = time.perf_counter()
meta = run_forward(p, compile_system(p), {out!r})
print(json.dumps({{"seconds": time.perf_counter() - tic, "rate": meta["particle_steps_per_s"],
                  "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", type=float, default=[1e4, 1e5])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch", type=int, default=200_000)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--reps", type=int, default=3, help="timed runs per case (best and median reported)")
    ap.add_argument("--cases", nargs="+", default=None, help="labels of the cases to run (default all)")
    ap.add_argument("--memory-particles", type=float, default=1e6, help="0 skips the memory run")
    args = ap.parse_args()

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32, {args.steps} steps")
    print(f"{'case':<16} {'process':<10} {'particles':>10} {'best/s':>10} {'median/s':>10}  (particle-steps, {args.reps} runs)")
    for label, file, ov in CASES:
        if args.cases and label not in args.cases:
            continue
        for n in args.sizes:
            process, best, med = throughput(file, ov, int(n), args.steps, args.batch, args.reps)
            print(f"{label:<16} {process:<10} {int(n):>10} {best:>10.3g} {med:>10.3g}", flush=True)

    if args.memory_particles:
        n = int(args.memory_particles)
        with tempfile.TemporaryDirectory() as tmp:
            code = MEMORY_CHILD.format(root=str(ROOT), problem=str(ROOT / "problems" / "five_d_bilinear.yaml"),
                                       n=n, out=str(Path(tmp) / "fwd"))
            res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
            r = json.loads(res.stdout.strip().splitlines()[-1])
            size = (Path(tmp) / "fwd" / "particles.npy").stat().st_size / 2**20
        print(f"\nrun_forward, 5-D system, {n} particles x 50 snapshots (50 steps): {r['seconds']:.1f} s, "
              f"{r['rate']:.3g} particle-steps/s, peak RSS {r['maxrss_mb']:.0f} MB, particles.npy {size:.0f} MB")


if __name__ == "__main__":
    main()
