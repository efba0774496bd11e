"""The handover's float32 screen, one pass over every kernel against the tiers, side by side.

    python benchmarks/handover_screen.py                       # the shipped obstacle unicycle
    python benchmarks/handover_screen.py PROBLEM --times 40 --out F.json

The rollout's handover (stages/train/handover.py) screens every particle at every field
evaluation with the forward KDE density of the two snapshots around T - t: most of an obstacle
rollout's time. The tiered screen adds the kernels in tiers and drops a row once a partial
sum clears it. Here both screens run on the same states, in this process, one after the other
at each of `--times` times evenly over [0, T): the states are the particles of a second forward
run (forward.seed + 1000) at the snapshot nearest T - t, the cloud a rollout that follows the
forward law meets, `--particles` of them (the rollout's count by default). Printed: per time
the share of rows kept, the kernel terms and the seconds of each screen; then the totals and
their ratios. The two screens must keep the same rows (the script fails otherwise). No train
stage is needed: the screen reads the forward stage alone (run here unless cached).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


class _Inner:
    algorithm = "score"  # the screen never calls the inner law


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("problem", nargs="?", type=Path, default=ROOT / "problems" / "unicycle_obstacles.yaml")
    ap.add_argument("--cache-dir", type=Path, help="the cache (default: ./.diffplan or $DIFFPLAN_CACHE_DIR)")
    ap.add_argument("--times", type=int, default=40)
    ap.add_argument("--particles", type=int, default=0, help="states per time (0: rollout.particles)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    from run_all import git_state, machine_info

    import diffplan
    from diffplan.pipeline.cache import default_root
    from diffplan.stages.train.stage import _handover

    cache = diffplan.Cache(args.cache_dir or default_root())
    problem = diffplan.load_problem(args.problem, args.sets)
    if not problem.rollout.handover > 0:
        raise SystemExit(f"{args.problem}: rollout.handover is 0, there is no screen")
    pipe = diffplan.Pipeline(problem, cache=cache)
    second = diffplan.Pipeline(diffplan.load_problem(args.problem, [*args.sets,
                                                                     f"forward.seed={problem.forward.seed + 1000}"]),
                               cache=cache)
    for p in (pipe, second):
        p.get("forward")
    forward, other = pipe.load("forward"), second.load("forward")
    ctrl = _handover(_Inner(), problem, pipe.system, forward, "cpu")
    n = args.particles or problem.rollout.particles
    rows, totals = [], {"one_pass": [0.0, 0], "tiered": [0.0, 0]}
    for t in np.arange(args.times) * problem.horizon / args.times:
        k = int(np.argmin(np.abs(np.asarray(forward.times) - (problem.horizon - t))))
        x = torch.as_tensor(np.array(other.particles[k][:n]), dtype=torch.float64)
        bar = ctrl.noise.log_prob(x) + ctrl.log_level + 0.1
        kept, row = {}, {"t": float(t)}
        for name, tiered in (("one_pass", False), ("tiered", True)):
            ctrl.tiered, ctrl.kernel_terms = tiered, 0
            ctrl._tier_kdes(k)  # the tiers' KDEs once, outside the timing (one per snapshot in a rollout)
            t0 = time.perf_counter()
            kept[name] = ctrl._screen(float(t), x, bar)
            row[f"{name}_s"] = time.perf_counter() - t0
            row[f"{name}_terms"] = ctrl.kernel_terms
            totals[name][0] += row[f"{name}_s"]
            totals[name][1] += ctrl.kernel_terms
        if not torch.equal(kept["one_pass"], kept["tiered"]):
            raise SystemExit(f"t = {t:.3f}: the screens keep different rows")
        row["kept"] = len(kept["tiered"]) / len(x)
        rows.append(row)
        print(f"t = {t:6.3f}  kept {row['kept']:.3f}  terms {row['tiered_terms'] / row['one_pass_terms']:.3f} "
              f"of one pass  {row['one_pass_s']:.3f} s -> {row['tiered_s']:.3f} s", file=sys.stderr, flush=True)
    summary = {"one_pass_s": totals["one_pass"][0], "tiered_s": totals["tiered"][0],
               "one_pass_terms": totals["one_pass"][1], "tiered_terms": totals["tiered"][1],
               "speedup": totals["one_pass"][0] / totals["tiered"][0],
               "terms_ratio": totals["one_pass"][1] / totals["tiered"][1]}
    print(f"{args.problem.name}: {args.times} times x {n} states, {forward.particles.shape[1]} kernels per snapshot; "
          f"one pass {summary['one_pass_s']:.1f} s ({summary['one_pass_terms']:.3g} kernel terms), tiered "
          f"{summary['tiered_s']:.1f} s ({summary['tiered_terms']:.3g}): {summary['speedup']:.2f}x faster, "
          f"{summary['terms_ratio']:.2f}x fewer terms; the same rows kept at every time")
    if args.out:
        args.out.write_text(json.dumps({"problem": str(args.problem), "overrides": args.sets, "git": git_state(),
                                        "machine": machine_info(), "threads": torch.get_num_threads(),
                                        "summary": summary, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
