"""Per stage of a full run: wall time, the work done and its rate, against this machine's own peaks.

    python benchmarks/bench_pipeline.py                          # unicycle and unicycle_obstacles
    python benchmarks/bench_pipeline.py --only unicycle.yaml --set train.epochs=500
    python benchmarks/bench_pipeline.py --device cuda
    python benchmarks/bench_pipeline.py --out benchmarks/results/FILE.json

Each problem runs the whole pipeline (check, forward, train, rollout, report)
on a fresh cache in a temporary folder, as `diffplan run` does. The work of each
stage is counted from the resolved options, not timed:

- forward: particle-steps (particles x horizon/dt x substeps) of the SDE;
- train (`score`): KDE kernel terms (snapshots x query points x KDE centres),
  one exp each, and the fit's flops (steps x batch x 6 x network parameters:
  2 per parameter forward, 4 backward);
- rollout: network evaluations (particles x steps x 4 for rk4) and their flops,
  and where the handover is on, the KDE terms its float32 screen summed (counted by the
  rollout; a one-pass screen would sum two snapshot densities at every evaluation).

Next to them, in the same process: a 4096 x 4096 float32 matmul (GFLOP/s) and
torch.exp on 1e8 floats (elements/s), on the same threads. The "of peak"
columns are the stage's rate over that: kernel terms per second against exps per
second (each term needs one exp and about 2k multiply-adds, k the augmented
width), flops per second against the matmul's. They say how far each stage is
from what this hardware does on its best kernel, not a target.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PROBLEMS = ["unicycle.yaml", "unicycle_obstacles.yaml"]


def peaks(device: str) -> dict:
    """This machine's matmul GFLOP/s and exp elements/s, best of 3."""
    def sync():
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    def best(fn, reps=3):
        fn()
        sync()
        out = math.inf
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            sync()
            out = min(out, time.perf_counter() - t0)
        return out

    a, b = torch.randn(4096, 4096, device=device), torch.randn(4096, 4096, device=device)
    mm = best(lambda: torch.matmul(a, b))
    x = torch.randn(10**8, device=device)
    ex = best(lambda: torch.exp(x))
    return {"matmul_gflops": 2 * 4096**3 / mm / 1e9, "exp_per_s": 1e8 / ex}


def work(prob, pipe) -> dict:
    """The work each stage did, from the resolved options and the artifacts' metas."""
    f, tr, ro = prob.forward, prob.train, prob.rollout
    steps = int(round(prob.horizon / prob.dt))
    out = {"forward": {"particle_steps": f.particles * steps * f.substeps}}
    meta = pipe.get("train").meta
    algorithm = pipe.material("train")["algorithm"]
    params = None
    tw = {}
    if algorithm in ("score", "kl"):
        from diffplan.numerics.nets import MLP, NetConfig

        net_meta = meta.get("net") or meta.get("init", {}).get("net")
        if net_meta:
            params = sum(p.numel() for p in MLP(NetConfig.from_json(net_meta)).parameters())
    data = meta.get("data") or meta.get("init", {}).get("data")
    if algorithm == "score" and data:
        queries = data["particles"] + data["extra_queries"]
        tw["kernel_terms"] = data["snapshots"] * queries * f.particles
        tw["fit_flops"] = meta["epochs_run"] * min(tr.batch_size, data["samples"]) * 6 * params
    out["train"] = tw
    rsteps = ro.steps or steps
    evals = ro.particles * rsteps * {"euler": 1, "heun": 2, "rk4": 4}.get(ro.integrator, 4)
    rw = {"network_evals": evals}
    if params:
        rw["flops"] = evals * 2 * params
    if ro.handover > 0:
        # what the screen summed (the rollout counts it), else two snapshot densities per evaluation
        counted = pipe.get("rollout").meta.get("metrics", {}).get("handover_screen_terms")
        rw["kernel_terms"] = counted if counted is not None else evals * 2 * f.particles
        rw["kernel_terms_one_pass"] = evals * 2 * f.particles
    out["rollout"] = rw
    return out


def run_problem(problem: str, overrides: list[str], device: str, threads: int) -> dict:
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem

    path = Path(problem) if "/" in problem else ROOT / "problems" / problem
    prob = load_problem(path, overrides)
    with tempfile.TemporaryDirectory() as d:
        pipe = Pipeline(prob, cache=Cache(Path(d)), overrides=overrides, device=device, threads=threads)
        t0 = time.perf_counter()
        for s in pipe.needed("report"):
            pipe.get(s)
        total = time.perf_counter() - t0
        walls = {s: pipe.get(s).manifest.get("wall_s") for s in pipe.needed("report")}
        timing = pipe.get("train").meta.get("timing", {})
        return {"problem": problem, "overrides": overrides, "total_s": total, "wall_s": walls,
                "train_timing": timing, "work": work(prob, pipe),
                "metrics": pipe.get("rollout").meta.get("metrics", {})}


def rows_for(r: dict, pk: dict) -> list[list[str]]:
    w, walls, tt = r["work"], r["wall_s"], r["train_timing"]
    rows = [["check", f"{walls['check']:.1f}", "", "", ""],
            ["forward", f"{walls['forward']:.1f}", f"{w['forward']['particle_steps']:.3g} particle-steps",
             f"{w['forward']['particle_steps'] / walls['forward']:.3g}/s", ""]]
    tw = w["train"]
    if "kernel_terms" in tw:
        ts, fs = tt.get("targets_s", walls["train"]), tt.get("fit_s", walls["train"])
        rows.append(["train: KDE targets", f"{ts:.1f}", f"{tw['kernel_terms']:.3g} kernel terms",
                     f"{tw['kernel_terms'] / ts:.3g}/s", f"{tw['kernel_terms'] / ts / pk['exp_per_s']:.2f} of exp"])
        rows.append(["train: fit", f"{fs:.1f}", f"{tw['fit_flops']:.3g} flops",
                     f"{tw['fit_flops'] / fs / 1e9:.3g} GFLOP/s",
                     f"{tw['fit_flops'] / fs / 1e9 / pk['matmul_gflops']:.2f} of matmul"])
        rest = walls["train"] - ts - fs
        rows.append(["train: the rest (fit diagnostics, saving)", f"{rest:.1f}", "", "", ""])
    else:
        rows.append(["train", f"{walls['train']:.1f}", "", "", ""])
    rw, rs = w["rollout"], walls["rollout"]
    desc = f"{rw['network_evals']:.3g} particle-evals"
    rate = f"{rw['network_evals'] / rs:.3g}/s"
    peak = f"{rw['flops'] / rs / 1e9 / pk['matmul_gflops']:.3f} of matmul" if "flops" in rw else ""
    if "kernel_terms" in rw:
        desc += f", {rw['kernel_terms']:.3g} handover kernel terms"
        peak = f"{rw['kernel_terms'] / rs / pk['exp_per_s']:.2f} of exp (handover)"
    rows.append(["rollout", f"{rs:.1f}", desc, rate, peak])
    rows.append(["report", f"{walls['report']:.1f}", "", "", ""])
    rows.append(["**total**", f"{r['total_s']:.1f}", "", "", ""])
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append", help="a problem file (repeatable); default: " + ", ".join(PROBLEMS))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an override for every run")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="0: diffplan's own choice (the measured default)")
    ap.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = ap.parse_args(argv)
    from diffplan.pipeline.threads import cpu_threads

    with cpu_threads(args.threads):
        pk = peaks(args.device)
        pk["threads"] = torch.get_num_threads()
    print(f"# {args.device}, {pk['threads']} threads: matmul 4096^2 {pk['matmul_gflops']:.1f} GFLOP/s, "
          f"exp {pk['exp_per_s']:.3g} elements/s", flush=True)
    results = []
    for problem in args.only or PROBLEMS:
        print(f"running {problem} ...", file=sys.stderr, flush=True)
        r = run_problem(problem, args.set, args.device, args.threads)
        results.append(r)
        m = r["metrics"]
        print(f"\n## {problem} {' '.join(args.set)}: energy ratio {m.get('energy_ratio', float('nan')):.4g}, "
              f"mean error {m.get('mean_error', float('nan')):.4g}, covariance error "
              f"{m.get('cov_error', float('nan')):.4g}\n")
        print("| stage | wall (s) | work | rate | of peak |")
        print("|---|---|---|---|---|")
        for row in rows_for(r, pk):
            print("| " + " | ".join(row) + " |")
        sys.stdout.flush()
    if args.out:
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
        args.out.write_text(json.dumps({"device": args.device, "peaks": pk, "load_average": load,
                                        "runs": results}, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
