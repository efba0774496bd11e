"""The rollout's own diagnostics on every shipped problem, the test problems and the oscillator of
issue 18 (docs/theory.md#rollout-diagnostics).

    python benchmarks/rollout_diagnostics.py [--cache DIR] [--only NAME ...]
    # prints a table, writes benchmarks/results/<date>-rollout-diagnostics-<commit>.json

The figures behind the thresholds: the shipped and test problems must trip nothing (their largest
distance outside the start and target box, in spans; their largest effort ratio; their largest
judged share of particles off the forward cloud), the damped oscillator of issue 18
(tests/problems/damped_oscillator.yaml, eps 5e-5) on a uniform grid must stop with exit 4 and on a
dense_end grid must not. `--cache` reuses a cache (the forward and train
artifacts of the shipped problems take most of the time); the rollout is always rerun.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

RUNS = [(name, f"problems/{name}.yaml", []) for name in
        ("lti_bistable", "unstable_oscillator", "five_d_bilinear", "unicycle", "unicycle_obstacles")]
# tests/test_experiments.py's fast unicycle settings
FAST = ["forward.particles=1500", "forward.snapshots=20", "train.epochs=400", "train.extra_queries=1500",
        "rollout.particles=600", "rollout.target_samples=600"]
RUNS += [(f"{name} (fast)", f"problems/{name}.yaml", FAST) for name in ("unicycle", "unicycle_obstacles")]
RUNS += [(f"tests/{name}", f"tests/problems/{name}.yaml", []) for name in ("integrator2d", "room_walls")]
RUNS += [("tests/unicycle_xdot (fast)", "tests/problems/unicycle_xdot.yaml",
          ["forward.particles=4000", "forward.snapshots=50", "train.epochs=300", "train.extra_queries=1000",
           "train.fit_particles=2000"])]
RUNS += [(f"tests/damped_oscillator/{grid}", "tests/problems/damped_oscillator.yaml",
          ["rollout.eps=5e-5", f"rollout.grid={grid}"]) for grid in ("uniform", "dense_end")]


def measure(label: str, path: str, overrides: list[str], cache) -> dict:
    from diffplan.errors import DiffplanError
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem

    prob = load_problem(ROOT / path, overrides)
    row = {"label": label, "problem": path, "overrides": overrides}
    try:
        art = Pipeline(prob, cache=cache, overrides=overrides, force=("rollout",)).get("rollout")
    except DiffplanError as e:
        return {**row, "exit_code": e.exit_code, "error": str(e)}
    m = art.meta
    eff, cloud = m["effort_steps"], m["forward_cloud"]
    fractions = cloud.get("fraction") or []
    judged = [f for f in (fractions if cloud.get("judged") == "path" else fractions[-1:]) if f is not None]
    return {**row, "exit_code": 0, "max_excess_spans": eff["explosion"]["max_excess"],
            "effort_worst_ratio": eff["worst_ratio"], "effort_jump": eff["jump"],
            "cloud_judged": cloud.get("judged"), "cloud_max_fraction": max(judged, default=None),
            "cloud_fraction": cloud.get("fraction"), "cloud_left": cloud.get("left"),
            "diagnostics_s": m["diagnostics_s"], "rollout_s": m["wall_s"],
            "energy_ratio": m["metrics"].get("energy_ratio")}


def main() -> int:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from run_all import write_results

    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.threads import cpu_threads

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=None, help="reuse this cache folder (default: a fresh one)")
    ap.add_argument("--only", nargs="*", default=None, help="only the runs with these labels")
    args = ap.parse_args()
    started = _dt.datetime.now(_dt.timezone.utc)
    rows = []
    with tempfile.TemporaryDirectory() as tmp, cpu_threads(1):
        cache = Cache(args.cache or tmp)
        for label, path, overrides in RUNS:
            if args.only is None or label in args.only:
                rows.append(measure(label, path, overrides, cache))
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    f = (lambda v: "-" if v is None else f"{v:.3g}")
    print("| run | exit | outside box (spans) | effort ratio | off the forward cloud | diagnostics s | rollout s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        if r["exit_code"]:
            print(f"| {r['label']} | {r['exit_code']} | {r['error']} | | | | |")
            continue
        print(f"| {r['label']} | 0 | {f(r['max_excess_spans'])} | {f(r['effort_worst_ratio'])} "
              f"| {f(r['cloud_max_fraction'])} ({r['cloud_judged']}) | {f(r['diagnostics_s'])} | {f(r['rollout_s'])} |")
    write_results("rollout-diagnostics", started, "python benchmarks/rollout_diagnostics.py", rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
