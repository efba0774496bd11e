"""Training throughput with 1 and 2 torchrun ranks, on this machine.

    python benchmarks/data_parallel.py
    python benchmarks/data_parallel.py --algorithm kl
    python benchmarks/data_parallel.py --out benchmarks/results/FILE.json

Three fresh caches, the same problem (the 2-D integrator at 4000 particles; `score`: 1000 fit steps
of a global batch of 4096; `kl`: 30 epochs of Algorithm 1, 1024 particles through 40 Euler steps,
from random weights): one process with 1 thread, one process with all the machine's threads, and
`torchrun --standalone --nproc-per-node 2` with 1 thread per rank. Printed per run: the fit's wall
(timing.fit_s) and its steps per second, the KDE targets' wall (`score`), and the weights' largest
difference from the one-process run (the data-parallel model is that one to float tolerance). On a 2-core
machine two ranks are not expected to beat two threads: the figure to read is the ratio where more
cores or GPUs are at hand.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the shared small problem, with this benchmark's sizes
PROBLEM = (ROOT / "benchmarks" / "problems" / "plane.yaml").read_text() + """\
forward: {particles: 4000, snapshots: 20}
train: {algorithm: score, epochs: 1000, batch_size: 4096, hidden: [128, 128, 128], extra_queries: 0}
"""
STEPS = {"score": 1000, "kl": 30}
KL = ["--set", "train.algorithm=kl", "--set", "train.init=none", "--set", "train.kl.epochs=30",
      "--set", "train.kl.particles=1024"]


def run(d: Path, name: str, launcher: list[str], threads: int, algorithm: str) -> dict:
    env = {**os.environ, "NO_COLOR": "1", "PYTHONPATH": str(ROOT)}
    env.pop("DIFFPLAN_CACHE_DIR", None)
    out = subprocess.run([*launcher, "-m", "diffplan", "train", "p.yaml", *(KL if algorithm == "kl" else ()),
                          "--threads", str(threads), "--cache-dir", name], cwd=d, env=env, capture_output=True,
                         text=True)
    if out.returncode:
        raise SystemExit(f"{name}: exit {out.returncode}\n{out.stderr[-2000:]}")
    path = Path([ln for ln in out.stdout.splitlines() if ln.strip()][-1])
    m = json.loads((path / "manifest.json").read_text())
    t = m["meta"]["timing"]
    return {"run": name, "threads": threads, "fit_s": t["fit_s"], "targets_s": t.get("targets_s"),
            "steps_per_s": STEPS[algorithm] / t["fit_s"], "path": str(path)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algorithm", choices=sorted(STEPS), default="score")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    import torch

    cpus = os.cpu_count() or 1
    with tempfile.TemporaryDirectory() as d:
        Path(d, "p.yaml").write_text(PROBLEM)
        a = args.algorithm
        rows = [run(Path(d), "one process, 1 thread", [sys.executable], 1, a),
                run(Path(d), f"one process, {cpus} threads", [sys.executable], cpus, a),
                run(Path(d), "2 ranks, 1 thread each", [sys.executable, "-m", "torch.distributed.run",
                                                        "--standalone", "--nproc-per-node", "2"], 1, a)]
        ref = torch.load(Path(rows[0]["path"]) / "weights.pt", weights_only=True)
        for r in rows:
            w = torch.load(Path(r.pop("path")) / "weights.pt", weights_only=True)
            r["max_weight_difference"] = max(float((w[k] - ref[k]).abs().max()) for k in ref)
    print(f"train.algorithm {a}")
    print("| run | fit (s) | steps/s | KDE targets (s) | max weight difference from 1 process |")
    print("|---|---|---|---|---|")
    for r in rows:
        targets = "-" if r["targets_s"] is None else f"{r['targets_s']:.2f}"
        print(f"| {r['run']} | {r['fit_s']:.1f} | {r['steps_per_s']:.1f} | {targets} | "
              f"{r['max_weight_difference']:.2g} |")
    if args.out:
        args.out.write_text(json.dumps({"cpus": cpus, "torch": torch.__version__, "algorithm": a, "rows": rows},
                                       indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
