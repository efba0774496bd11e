"""A `start`'s first leg under the three things that keep it to what its law knows.

    python benchmarks/first_leg.py [examples/unicycle_obstacles_start.yaml] --cache-dir D [--set K=V ...]

Runs the pipeline up to both legs' laws (from the cache when they are there), then the first
leg alone (p_start -> p_n, the rollout's own start draws and grid), four ways, cumulatively:

- `as before 2026-12-23`: with the handover the problem's rollout.handover gives the target's
  law, no input envelope, the obstacle guard's rate 1 / (2 T1 / steps);
- `no handover`: as the first leg runs now, but without the envelope and with the old rate;
- `+ guard rate`: the guard's rate 1 / (2 h), h the grid's largest step;
- `+ envelope`: the shipped first leg (`InputEnvelope` too).

Per variant: the share of particles put back from an obstacle, how many end within 0.05 of one
(for uniform draws of p_n: about 1% of them on the obstacle unicycle), the first leg's end
against p_n (energy distance over p_start's), the largest per-step speed of any particle and the
99th percentile of each particle's largest, and the wall time. Figures go to stdout, the JSON to
benchmarks/results/<date>-first-leg-<commit>.json (--out to choose).
docs/theory.md#start-distributions says why each is there.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

VARIANTS = ("as before 2026-12-23", "no handover", "+ guard rate", "+ envelope")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problem", nargs="?", default=str(ROOT / "examples" / "unicycle_obstacles_start.yaml"))
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--cache-dir", default=None,
                    help="cache folder, as diffplan's (default ./.diffplan or $DIFFPLAN_CACHE_DIR)")
    ap.add_argument("--out", default=None, help="the results file (default benchmarks/results/...)")
    args = ap.parse_args(argv)

    from run_all import git_state, machine_info

    from diffplan.numerics import metrics as M
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem
    from diffplan.stages.rollout.stage import closed_loop, reverse_rollout, rollout_plan, two_leg_plan
    from diffplan.stages.train.controller import TwoLegs
    from diffplan.stages.train.stage import _handover, guard_rate

    started = datetime.now(timezone.utc)
    problem = load_problem(args.problem, args.overrides)
    if problem.start is None:
        raise SystemExit(f"{args.problem}: no `start:`, so no first leg")
    sp = problem.start_problem
    pipe = Pipeline(problem, cache=Cache(args.cache_dir) if args.cache_dir else None, overrides=args.overrides)
    for stage in ("forward", "train", "start_forward", "start_train"):
        pipe.get(stage)
    second, start_forward = pipe.load("train"), pipe.load("start_forward")
    plan = rollout_plan(problem, pipe.load("forward"))
    split = pipe.load("start_train").design.t_end
    whole = two_leg_plan(problem, plan, split)
    times = whole.times[: int(np.sum(whole.times <= split + 1e-12))]
    steps = sp.rollout.steps or max(1, round(float(sp.horizon) / sp.dt))
    old_rate = 0.5 * steps / (float(sp.horizon) * float(sp.rollout.stretch))
    noise = plan.start.cpu().numpy()  # fresh p_n draws: what the first leg should end as
    start = whole.start.cpu().numpy()
    periodic = M.problem_periodic(problem)
    base = M.energy_distance(start, noise, periodic=periodic)
    runs = []
    shipped = pipe.load("start_train")  # the shipped first leg: no handover, the envelope, the new rate
    envelope = shipped.envelope  # (the loaded law is one object: each variant sets what it changes)
    for name in VARIANTS:
        law = shipped
        if name == VARIANTS[0] and problem.rollout.handover > 0:
            with_handover = replace(sp, rollout=replace(sp.rollout, handover=problem.rollout.handover))
            law = _handover(law, with_handover, pipe.system, start_forward, pipe.device)
            law.guard, law.design = shipped.guard, shipped.design
        law.envelope = envelope if name == VARIANTS[3] else None
        if law.guard is not None:
            law.guard.rate = old_rate if name in VARIANTS[:2] else guard_rate(sp)
        t0 = time.perf_counter()
        res = reverse_rollout(closed_loop(pipe.system, TwoLegs(law, second)), whole.start, times,
                              geometry=plan.geometry, n_traj=len(whole.start), label=f"first leg: {name}")
        wall = time.perf_counter() - t0
        end = res.terminal.cpu().numpy()
        near = 0
        for ob in problem.obstacles:
            dist, _ = ob.distance_normal(res.terminal[:, list(ob.dims)], {})
            near += int((dist < 0.05).sum())
        traj = res.trajectories.cpu().numpy()  # (S, N, d): every step while S <= MAX_STORED_TIMES
        tt = np.asarray(res.times)[res.stored_index]
        step = np.diff(traj, axis=0)
        for i, period in periodic:
            step[..., i] = (step[..., i] + period / 2) % period - period / 2
        speed = np.linalg.norm(step, axis=2) / np.diff(tt)[:, None]  # (S - 1, N)
        fastest = speed.max(0)
        run = {"variant": name, "put_back": float((res.crossings.cpu().numpy() > 0).mean()),
               "within_0.05": near, "particles": len(end),
               "first_leg_energy_ratio": float(M.energy_distance(end, noise, periodic=periodic) / base),
               "speed_max": float(fastest.max()), "speed_q99": float(np.quantile(fastest, 0.99)),
               "guard_rate": None if law.guard is None else float(law.guard.rate), "wall_s": wall}
        runs.append(run)
        print(f"{name:>22}: put back {run['put_back']:.2%}, within 0.05 of an obstacle {near} of {len(end)}, "
              f"first leg {run['first_leg_energy_ratio']:.3f}, speed max {run['speed_max']:.0f} "
              f"(q99 {run['speed_q99']:.1f}), {wall:.1f} s", flush=True)
    git = git_state()
    out = Path(args.out) if args.out else (ROOT / "benchmarks" / "results"
                                           / f"{started:%Y-%m-%d}-first-leg-{git['commit'][:7]}.json")
    out.write_text(json.dumps({"started": started.isoformat(timespec="seconds"), "git": git,
                               "machine": machine_info(), "command": " ".join(["python", *sys.argv]),
                               "problem": str(args.problem), "overrides": args.overrides,
                               "keys": {s: pipe.key(s) for s in ("forward", "train", "start_forward", "start_train")},
                               "steps": len(times) - 1, "runs": runs}, indent=1) + "\n")
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
