"""`diffplan run --budget`: how close the run's wall time comes to the budget, on this machine.

    python benchmarks/budget.py benchmarks/untuned/brockett.yaml --budget 2m --budget 5m
    python benchmarks/budget.py FILE --budget 2m --out benchmarks/results/FILE.json

Each budget runs `diffplan run FILE --budget B` as a user would (a fresh process, a fresh cache in a
temporary folder, so the probe runs too), times the whole command, and reads back what the budget
chose and what it estimated (the lines it printed) and the figures of the rollout. The issue's
target: every run within 25% of its budget.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_one(problem: Path, budget: str, extra: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as d:
        env = {**os.environ, "NO_COLOR": "1", "PYTHONPATH": str(ROOT)}
        env.pop("DIFFPLAN_CACHE_DIR", None)
        t0 = time.perf_counter()
        out = subprocess.run([sys.executable, "-m", "diffplan", "run", str(problem.resolve()), "--budget", budget,
                              "--json", *extra], cwd=d, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        stages = []  # every entry the run wrote (the probe's included), with its wall and train timing
        for manifest in sorted(Path(d, ".diffplan").glob("*/*/manifest.json")):
            m = json.loads(manifest.read_text())
            marks = m.get("meta", {}).get("timing", {}).get("step_marks", [])
            stages.append({"stage": m.get("stage"), "wall_s": m.get("wall_s"),
                           "timing": {k: v for k, v in m.get("meta", {}).get("timing", {}).items()
                                      if isinstance(v, (int, float))},
                           # the fit's seconds per step (its steps only), where it has them
                           **({"epochs": marks[-1][0], "ms_per_step": 1e3 * marks[-1][1] / marks[-1][0]}
                              if marks and marks[-1][0] else {})})
        if out.returncode != 0:
            raise SystemExit(f"{problem} --budget {budget}: exit {out.returncode}\n{out.stderr[-3000:]}")
        lines = [ln for ln in out.stderr.splitlines() if ln.startswith(("budget", "  estimated"))]
        est = re.search(r"estimated (?:(\d+) min )?(\d+) s", "\n".join(lines))
        estimate = (int(est.group(1) or 0) * 60 + int(est.group(2))) if est else None
        metrics = json.loads(out.stdout)["metrics"]
    from diffplan.pipeline.budget import parse_duration

    seconds = parse_duration(budget)
    return {"problem": str(problem), "budget": budget, "budget_s": seconds, "wall_s": wall,
            "ratio": wall / seconds, "estimate_s": estimate, "printed": lines, "stages": stages,
            "metrics": {k: metrics.get(k) for k in ("energy_ratio", "mean_error", "cov_error")}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problem", type=Path)
    ap.add_argument("--budget", action="append", required=True, help="a budget (repeatable): 2m, 5m, 90s")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    extra = [a for s in args.set for a in ("--set", s)]
    rows = []
    print("| problem | budget | wall (s) | wall / budget | estimate (s) | chosen | energy ratio | cov error |")
    print("|---|---|---|---|---|---|---|---|")
    for b in args.budget:
        r = run_one(args.problem, b, extra)
        rows.append(r)
        chosen = next((ln.split(": ", 1)[1] for ln in r["printed"] if not ln.startswith("budget:")), "")
        m = r["metrics"]
        print(f"| {args.problem.name} | {b} | {r['wall_s']:.1f} | {r['ratio']:.2f} | {r['estimate_s']} | {chosen} | "
              f"{m.get('energy_ratio') or float('nan'):.4g} | {m.get('cov_error') or float('nan'):.3g} |", flush=True)
    if args.out:
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
        args.out.write_text(json.dumps({"cpus": os.cpu_count(), "load_average_after": load, "runs": rows},
                                       indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
