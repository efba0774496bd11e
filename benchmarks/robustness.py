"""What bounded controls cost and what the robustness sweep finds, on one problem, from one cache.

    python benchmarks/robustness.py problems/unicycle.yaml --cache-dir DIR --bounds "{v: 2, omega: 4}" \
        --seeds 0 1 2 --out benchmarks/results/DATE-robustness-unicycle.json [--figure docs/images/X.png]

Prints and writes:
- the rollout as shipped, with the bounds, and with the bounds and `rollout.stretch` set to the
  unbounded law's load, as the bounds warning suggests (the time-rescaled law of
  docs/theory.md#bounded-controls);
- the robustness sweep (`diffplan robustness`) at each `robustness.seed`, with the combined row
  (a 10 Hz hold, process noise 0.05 and a 10% speed-gain error, both signs), and per row the
  mean, min and max of the energy ratio over the seeds.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from diffplan.pipeline.cache import Cache  # noqa: E402
from diffplan.pipeline.runner import Pipeline  # noqa: E402
from diffplan.problem.loader import load_problem  # noqa: E402

NOISE = "[0.01, 0.02, 0.05, 0.1, 0.2, 0.5]"  # absolute sizes, so that 0.05 is a row
KEEP = ("energy_ratio", "mean_error", "cov_error", "in_target", "saturated_share", "energy_ratio_unbounded",
        "control_load_q99", "obstacle_crossed_fraction")


def rollout(problem: Path, cache: Cache, sets: list[str]) -> dict:
    pipe = Pipeline(load_problem(problem, sets), cache=cache)
    tic = time.perf_counter()
    art = pipe.get("rollout")
    unbounded = art.meta.get("unbounded") or {}  # the same law unsaturated: its load is the slow-down to try
    return {"set": sets, **{k: art.meta["metrics"].get(k) for k in KEEP}, "warnings": art.meta.get("warnings"),
            "unbounded_load_q99": unbounded.get("control_load_q99"),
            "integrate_s": art.meta.get("integrate_s"), "wall_s": time.perf_counter() - tic}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("problem", type=Path)
    ap.add_argument("--cache-dir", type=Path, required=True)
    ap.add_argument("--bounds", default="{v: 2, omega: 4}")
    ap.add_argument("--gain-control", default="v", help="the control of the combined row's gain error")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--figure", type=Path, default=None, help="the seed-0 sweep's figure (PNG)")
    args = ap.parse_args()
    cache = Cache(args.cache_dir)
    out: dict = {"problem": str(args.problem), "bounds": args.bounds, "python": platform.python_version()}

    out["shipped"] = rollout(args.problem, cache, [])
    out["bounded"] = rollout(args.problem, cache, [f"controls={args.bounds}"])
    s = out["bounded"]["unbounded_load_q99"]  # what the bounds warning suggests
    out["bounded_stretched"] = rollout(args.problem, cache, [f"controls={args.bounds}", f"rollout.stretch={s:.4g}"])
    for key in ("shipped", "bounded", "bounded_stretched"):
        r = out[key]
        print(f"{key:18s} energy ratio {r['energy_ratio']:.4g}  cov error {r['cov_error']:.3g}  "
              f"mean error {r['mean_error']:.3g}  saturated {r['saturated_share']}  ({r['wall_s']:.0f} s)")

    sweeps = []
    for seed in args.seeds:
        for sign in (1, -1):
            gain = f"gain.{args.gain_control}={0.1 * sign}"
            combined = f"robustness.combined=[control_rate=10, process_noise=0.05, {gain}]"
            sets = ([f"robustness.seed={seed}", f"robustness.process_noise={NOISE}", f"robustness.sensor_noise={NOISE}",
                     combined] if sign == 1 else  # the other sign: its combined row, and each part alone
                    [f"robustness.seed={seed}", "robustness.control_rates=[10]", "robustness.process_noise=[0.05]",
                     "robustness.sensor_noise=[0.05]", "robustness.gain_error=[-0.1]", "robustness.extend=0", combined])
            pipe = Pipeline(load_problem(args.problem, sets), cache=cache)
            tic = time.perf_counter()
            meta = pipe.robustness()
            sweeps.append({"seed": seed, "gain_sign": sign, "set": sets, "rows": meta["rows"],
                           "series": meta["series"], "recommended_rate": meta["recommended_rate"],
                           "wall_s": time.perf_counter() - tic, "sweep_wall_s": meta["wall_s"]})
            c = meta["combined"]
            print(f"seed {seed}: combined ({c['name']}) energy ratio {c['energy_ratio']:.4g}; recommended rate "
                  f"{meta['recommended_rate']} Hz; sweep {meta['wall_s']:.0f} s")
            if args.figure is not None and seed == args.seeds[0] and sign == 1:
                from diffplan.stages.report.figures import figure_robustness

                figure_robustness(meta, args.figure)
    out["sweeps"] = sweeps
    # per row (the +gain sweeps: the -gain ones differ only in the combined row), over the seeds
    plus = [sw for sw in sweeps if sw["gain_sign"] == 1]
    table = []
    for i, row in enumerate(plus[0]["rows"]):
        same = [sw["rows"][i] for sw in plus if len(sw["rows"]) > i and sw["rows"][i]["kind"] == row["kind"]
                and sw["rows"][i]["name"] == row["name"] and sw["rows"][i]["size"] == row["size"]]
        e = np.array([r["energy_ratio"] for r in same])
        table.append({"kind": row["kind"], "name": row["name"], "size": row["size"], "seeds": len(same),
                      "energy_ratio_mean": float(e.mean()), "energy_ratio_min": float(e.min()),
                      "energy_ratio_max": float(e.max()),
                      "put_back_mean": float(np.mean([r["put_back"] for r in same]))})
    out["table"] = table
    out["combined"] = [{"seed": sw["seed"], "gain_sign": sw["gain_sign"], **sw["rows"][-1]} for sw in sweeps]
    args.out.write_text(json.dumps(out, indent=1))
    print(args.out)


if __name__ == "__main__":
    main()
