"""Past the horizon: does the law hold what the rollout reached (docs/theory.md#outside-the-design)?

    python benchmarks/hold_past_horizon.py [PROBLEM] [--extra 1.0] [--set KEY=VALUE ...] [--out F.json]

Runs the problem's pipeline (the cache reused), then goes on from the rollout's terminal
particles for another `extra` x T with the same law and integrator: a driftless system gets
u = 0 there (diffplan's policy), and, for comparison, the law at T - eps instead. Printed:
the energy distance of the particles to the target samples at T and at (1 + extra) T, for
Dirac targets the share within 0.05 of a Dirac and the split, or where a rollout diverged.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def _diracs(problem) -> np.ndarray | None:
    """The target's Dirac atoms (d,) each, when every component is one."""
    atoms = problem.target.atoms()
    return np.asarray(atoms, float) if atoms and len(atoms) == len(getattr(problem.target, "means", atoms)) else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("problem", nargs="?", type=Path, default=ROOT / "problems" / "lti_bistable.yaml")
    ap.add_argument("--extra", type=float, default=1.0, help="how long past T, in units of T")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--cache-dir", type=Path, help="the cache (default: ./.diffplan or $DIFFPLAN_CACHE_DIR)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()

    from run_all import git_state, machine_info

    import diffplan
    from diffplan.errors import NumericalError
    from diffplan.numerics import metrics as M
    from diffplan.pipeline.cache import default_root
    from diffplan.stages.rollout.stage import closed_loop, reverse_rollout, rollout_plan

    problem = diffplan.load_problem(args.problem, overrides=args.sets)
    pipe = diffplan.Pipeline(problem, cache=diffplan.Cache(args.cache_dir or default_root()))
    ctrl, ro, forward = pipe.load("train"), pipe.load("rollout"), pipe.load("forward")
    plan = rollout_plan(problem, forward)
    T = float(problem.horizon)
    steps = len(plan.times) - 1
    times = np.linspace(T, (1 + args.extra) * T, steps + 1)
    # past the law's last time (and its rounding allowance) from the first stage on
    times[0] = np.nextafter(max(T, ctrl.design.t_stop), np.inf)
    x_T = torch.as_tensor(np.asarray(ro.terminal), dtype=torch.float64)
    periodic = M.problem_periodic(problem)
    target = ro.target
    diracs = _diracs(problem)

    def figures(x: np.ndarray) -> dict:
        fig = {"energy_distance": M.energy_distance(x, target, periodic=periodic)}
        if diracs is not None:
            dist = np.linalg.norm(x[:, None, :] - diracs[None], axis=2)
            fig["within_0.05"] = float((dist.min(1) <= 0.05).mean())
            fig["split"] = [float((dist.argmin(1) == k).mean()) for k in range(len(diracs))]
        return fig

    class LastLaw:  # the alternative policy: the law at t_end = T - eps, past T too
        guard = None

        def __call__(self, t, x):
            return ctrl(ctrl.design.t_end, x)

    row = {"problem": problem.name, "horizon": T, "extra": args.extra, "steps": steps, "step": float(times[1] - T),
           "driftless": ctrl.design.holds_states, "at_T": figures(x_T.numpy())}
    print(f"at T: {row['at_T']}", flush=True)
    for name, law in (("u = 0 (diffplan's policy)", ctrl), ("the law at T - eps", LastLaw())):
        try:
            res = reverse_rollout(closed_loop(pipe.system, law), x_T, times, integrator=problem.rollout.integrator,
                                  geometry=plan.geometry, label="past T")
            row[name] = {"at_end": figures(res.terminal.numpy())}
        except NumericalError as err:
            row[name] = {"diverged": str(err)}
        print(f"{name}: {row[name]}", flush=True)
    if args.out:
        args.out.write_text(json.dumps({**git_state(), "machine": machine_info(),
                                        "command": "python benchmarks/hold_past_horizon.py " + " ".join(sys.argv[1:]),
                                        **row}, indent=1) + "\n")


if __name__ == "__main__":
    main()
