"""`diffplan sweep` against the same runs one after another, on this machine.

    python benchmarks/sweep.py                      # 4 seeds of a small problem
    python benchmarks/sweep.py --seeds 6 --out benchmarks/results/FILE.json

Both sides in fresh caches, as a user runs them: the sequential side is `diffplan rollout --set
train.seed=S --threads 1` per seed (one cache, so the forward stage is computed once, as the
sweep shares it); the sweep side is one `diffplan sweep --grid train.seed=0,...` on a local Ray with
this machine's CPUs, one per run. Printed: both walls, their ratio, the time of a bare local Ray
start and stop, and the sweep's overhead per run, (sweep wall x CPUs - sequential wall) / runs:
what the parallel runs cost beyond the same work done one after another.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the shared small problem, with this benchmark's sizes
PROBLEM = (ROOT / "benchmarks" / "problems" / "plane.yaml").read_text() + """\
forward: {particles: 1000, snapshots: 10}
train: {algorithm: score, epochs: 600, batch_size: 1024, hidden: [64, 64], extra_queries: 0}
rollout: {particles: 500}
"""


def _cli(args, cwd):
    env = {**os.environ, "NO_COLOR": "1", "PYTHONPATH": str(ROOT), "RAY_ADDRESS": ""}
    env.pop("DIFFPLAN_CACHE_DIR", None)
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "diffplan", *args], cwd=cwd, env=env, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"diffplan {' '.join(args)}: exit {out.returncode}\n{out.stderr[-2000:]}")
    return time.perf_counter() - t0, out.stdout


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    import ray

    cpus = os.cpu_count() or 1
    seeds = [str(s) for s in range(args.seeds)]
    with tempfile.TemporaryDirectory() as a, tempfile.TemporaryDirectory() as b:
        Path(a, "p.yaml").write_text(PROBLEM)
        Path(b, "p.yaml").write_text(PROBLEM)
        seq, seq_metrics = 0.0, {}
        for s in seeds:
            wall, out = _cli(["rollout", "p.yaml", "--set", f"train.seed={s}", "--threads", "1", "--json"], a)
            seq += wall
            seq_metrics[s] = json.loads(out)["energy_ratio"]
        sweep, out = _cli(["sweep", "p.yaml", "--grid", "train.seed=" + ",".join(seeds), "--json"], b)
        sweep_metrics = {r["options"]["train.seed"]: r["metrics"]["energy_ratio"] for r in json.loads(out)["runs"]}
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    t0 = time.perf_counter()
    ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    ray.shutdown()
    bare = time.perf_counter() - t0
    doc = {"cpus": cpus, "runs": len(seeds), "sequential_s": seq, "sweep_s": sweep, "ratio": seq / sweep,
           "ray_start_stop_s": bare, "overhead_per_run_s": (sweep * cpus - seq) / len(seeds),
           "same_metrics": seq_metrics == sweep_metrics, "ray": ray.__version__}
    print(f"{len(seeds)} runs on {cpus} CPUs: sequential {seq:.1f} s, sweep {sweep:.1f} s "
          f"(sequential / sweep {seq / sweep:.2f}); a bare local Ray start and stop {bare:.1f} s; "
          f"overhead per run {doc['overhead_per_run_s']:.1f} s; same energy ratios: {doc['same_metrics']}")
    if args.out:
        args.out.write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
