"""A rollout's steps retaken round an obstacle, against the same rollout without them, side by side.

    python benchmarks/retake.py                                  # the shipped room, seed 2
    python benchmarks/retake.py PROBLEM --seed S --out F.json
    python benchmarks/retake.py problems/plane_box.yaml --seed 0 --robustness   # robustness's rollouts

With obstacles, a fixed-step rollout retakes a step that would enter an obstacle in 4, 16, 64
substeps for the particles it put in (`stages/rollout/stage.py`, `retake_step`;
docs/theory.md#handover-and-obstacle-guard). Here the same law (the cached forward and train
stages of the problem at forward.seed = train.seed = rollout.seed = S, run here unless cached)
is rolled out twice in this process, once with no retake (RETAKE_SUBSTEPS empty: each such step
mirrored back and counted, as before 2026-12-25) and once as shipped. Printed per run: the share
of the particles put back from an obstacle, the particle steps retaken (and the share of the
retake's budget left), the end's energy ratio and covariance error, the largest effort, and the
integration's seconds, for each of `--repeat` passes over the two; then the time ratio of the last
pass (the first pays one-off costs; run it on an idle machine: the integrations are timed one
after the other). With --robustness, the rollouts are `robustness`'s perturbed ones instead
(`stages/robustness/perturb.py`, robustness.particles of the start, robustness.seed 0): none, a
gain error of -70% on the first control, process noise 0.1 and a 10 Hz hold; per row the share put
back, the particle steps retaken and the seconds, then the time ratio of the rows' sum.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

FIGURES = ("obstacle_crossed_fraction", "obstacle_steps_retaken", "obstacle_retake_budget_left", "in_obstacle_final",
           "energy_ratio", "cov_error", "effort_max")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("problem", nargs="?", type=Path, default=ROOT / "problems" / "room.yaml")
    ap.add_argument("--seed", type=int, default=2, help="forward, train and rollout seed")
    ap.add_argument("--cache-dir", type=Path, help="the cache (default: ./.diffplan or $DIFFPLAN_CACHE_DIR)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--repeat", type=int, default=2, help="passes over the two (the ratio is the last pass's)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--robustness", action="store_true", help="robustness's perturbed rollouts instead")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    from run_all import git_state, machine_info

    import diffplan
    from diffplan.pipeline.cache import default_root
    from diffplan.stages.rollout import stage as rollout_stage

    seeds = [f"{s}.seed={args.seed}" for s in ("forward", "train", "rollout")]
    problem = diffplan.load_problem(args.problem, [*args.sets, *seeds])
    if not problem.obstacles:
        raise SystemExit(f"{args.problem}: no obstacles, nothing to retake")
    pipe = diffplan.Pipeline(problem, cache=diffplan.Cache(args.cache_dir or default_root()))
    forward, law = pipe.load("forward"), pipe.load("train")
    shipped = rollout_stage.RETAKE_SUBSTEPS
    if args.robustness:
        return perturbed(args, problem, pipe, forward, law, shipped)
    runs: dict[str, dict] = {}
    for rep in range(args.repeat):  # the first pass pays the one-off costs (the KDEs' tiers, caches)
        for name, substeps in (("no retake", ()), ("retake", shipped)):
            rollout_stage.RETAKE_SUBSTEPS = substeps
            with tempfile.TemporaryDirectory() as tmp:
                meta = rollout_stage.run_rollout(problem, pipe.system, law, forward, Path(tmp))
            m = meta["metrics"]
            r = runs.setdefault(name, {**{k: m.get(k) for k in FIGURES}, "integrate_s": []})
            r["integrate_s"].append(meta["integrate_s"])
            print(f"{name:>9} (pass {rep + 1}): put back {r['obstacle_crossed_fraction']:.2%}, steps retaken "
                  f"{r['obstacle_steps_retaken']} (budget left {r['obstacle_retake_budget_left']:.0%}), energy ratio "
                  f"{r['energy_ratio']:.4f}, cov error {r['cov_error']:.3f}, effort max {r['effort_max']:.0f}, "
                  f"integration {meta['integrate_s']:.1f} s", flush=True)
    rollout_stage.RETAKE_SUBSTEPS = shipped
    ratio = runs["retake"]["integrate_s"][-1] / runs["no retake"]["integrate_s"][-1]
    print(f"{args.problem.name} seed {args.seed}: the retake's integration takes {ratio:.2f} x the time without it "
          f"(pass {args.repeat})")
    if args.out:
        args.out.write_text(json.dumps({"problem": str(args.problem), "seed": args.seed, "overrides": args.sets,
                                        "git": git_state(), "machine": machine_info(),
                                        "threads": torch.get_num_threads(), "runs": runs, "time_ratio": ratio},
                                       indent=1))


def perturbed(args, problem, pipe, forward, law, shipped) -> None:
    """--robustness: the perturbed rollouts of a few rows, with and without the retake."""
    import time

    from run_all import git_state, machine_info

    from diffplan.numerics import metrics as M
    from diffplan.stages.robustness.perturb import Perturbation, perturbed_rollout
    from diffplan.stages.rollout import stage as rollout_stage

    plan = rollout_stage.rollout_plan(problem, forward)
    x0 = plan.start[: problem.robustness.particles]
    times = rollout_stage.rollout_grid(problem)
    tgt, periodic = plan.target.numpy(), M.problem_periodic(problem)
    base = M.energy_distance(x0.numpy(), tgt, periodic=periodic)
    first = problem.controls[0]
    rows = {"none": Perturbation(), f"gain {first} -70%": Perturbation(gains=((first, -0.7),)),
            "process noise 0.1": Perturbation(process_noise=0.1), "hold 10 Hz": Perturbation(control_rate=10.0)}
    runs: dict[str, dict] = {}
    for rep in range(args.repeat):
        for name, substeps in (("no retake", ()), ("retake", shipped)):
            rollout_stage.RETAKE_SUBSTEPS = substeps
            run = runs[name] = {"rows": {}, "s": 0.0}
            for row, pert in rows.items():
                tic = time.perf_counter()
                res = perturbed_rollout(problem, pipe.system, law, x0, times, pert, seed=0, geometry=plan.geometry,
                                        integrator=problem.rollout.integrator)
                s = time.perf_counter() - tic
                run["s"] += s
                end = res.terminal.numpy()
                run["rows"][row] = {"put_back": float((res.crossings.numpy() > 0).mean()), "retaken": res.retaken,
                                    "retake_budget_left": res.retake_budget_left, "s": s,
                                    "energy_ratio": M.ratio(M.energy_distance(end, tgt, periodic=periodic), base)}
                r = run["rows"][row]
                print(f"{name:>9} (pass {rep + 1}) {row:>20}: put back {r['put_back']:.2%}, steps retaken "
                      f"{r['retaken']} (budget left {r['retake_budget_left']:.0%}), energy ratio "
                      f"{r['energy_ratio']:.4f}, {s:.1f} s", flush=True)
    rollout_stage.RETAKE_SUBSTEPS = shipped
    ratio = runs["retake"]["s"] / runs["no retake"]["s"]
    print(f"{args.problem.name} seed {args.seed}: robustness's rollouts with the retake take {ratio:.2f} x the time "
          f"without it (pass {args.repeat}, {len(rows)} rows)")
    if args.out:
        args.out.write_text(json.dumps({"problem": str(args.problem), "seed": args.seed, "overrides": args.sets,
                                        "robustness": True, "particles": int(len(x0)), "git": git_state(),
                                        "machine": machine_info(), "threads": torch.get_num_threads(),
                                        "runs": runs, "time_ratio": ratio}, indent=1))


if __name__ == "__main__":
    main()
