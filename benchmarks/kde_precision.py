"""How far a float32 KDE log density is from the float64 one, where the handover decides.

    python benchmarks/kde_precision.py                                   # the shipped obstacle unicycle
    python benchmarks/kde_precision.py PROBLEM --cache-dir DIR --out F.json

The handover's weight w = clamp(log C + log p_n - log phat, 0, 1) moves by as much as log phat
does, so its float32 screen (stages/train/handover.py, SCREEN) must keep a margin above the
float32 error wherever w is near 0. Per forward snapshot: 3000 seeded states uniform on the box
(the free set's indicator inside log p_n), log phat in float32 and in float64 from the same
particles and kernel, and the largest |difference| over all states and over those with
|log C + log p_n - log phat| < 2 (the band around w = 0 and w = 1); beside them the share of
states with w > 0 and with log C + log p_n - log phat > -SCREEN (those the float64 pass takes).
The problem's forward and train stages run first unless the cache holds them.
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("problem", nargs="?", type=Path, default=ROOT / "problems" / "unicycle_obstacles.yaml")
    ap.add_argument("--cache-dir", type=Path, help="the cache (default: ./.diffplan or $DIFFPLAN_CACHE_DIR)")
    ap.add_argument("--states", type=int, default=3000)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()

    from run_all import git_state, machine_info

    import diffplan
    from diffplan.numerics.kde import GaussianKDE
    from diffplan.pipeline.cache import default_root
    from diffplan.stages.train.handover import SCREEN, HandoverController

    problem = diffplan.load_problem(args.problem)
    ctrl = diffplan.Pipeline(problem, cache=diffplan.Cache(args.cache_dir or default_root())).load("train")
    if not isinstance(ctrl, HandoverController):
        raise SystemExit(f"{args.problem}: the law has no handover (rollout.handover is 0)")
    kc = ctrl.kde
    lo = np.asarray(problem.domain.lower, float)
    hi = np.asarray(problem.domain.upper, float)
    rng = np.random.default_rng(0)
    rows = []
    for k in range(len(kc.times)):
        pts = torch.as_tensor(np.array(kc.particles[k]), dtype=torch.float64)
        k32, k64 = GaussianKDE(pts.float(), **kc.kw), GaussianKDE(pts, **kc.kw)
        x = torch.as_tensor(rng.uniform(lo, hi, (args.states, len(lo))))
        lp32, lp64 = k32.log_prob(x.float()).double(), k64.log_prob(x)
        r = ctrl.noise.log_prob(x) + ctrl.log_level - lp64
        ok = torch.isfinite(r)
        err = (lp32 - lp64).abs()[ok]
        band = ok & (r.abs() < 2)
        rows.append({"snapshot": k, "tau": float(kc.times[k]), "max_error": float(err.max()),
                     "max_error_band": float((lp32 - lp64).abs()[band].max()) if band.any() else None,
                     "min_log_density": float(lp64.min()), "w_positive": float((r[ok] > 0).double().mean()),
                     "float64_pass": float((r[ok] > -SCREEN).double().mean())})
        print(f"snapshot {k:3d}  tau {kc.times[k]:7.3f}  |float32 - float64| max {rows[-1]['max_error']:.2e}"
              f"  in the band {rows[-1]['max_error_band'] or 0:.2e}  w > 0 {rows[-1]['w_positive']:.3f}"
              f"  float64 pass {rows[-1]['float64_pass']:.3f}", flush=True)
    band = [r["max_error_band"] for r in rows if r["max_error_band"] is not None]
    summary = {"max_error": max(r["max_error"] for r in rows), "max_error_band": max(band), "screen": SCREEN,
               "margin": SCREEN / max(band)}
    print(f"largest float32 error: {summary['max_error']:.2e} anywhere, {summary['max_error_band']:.2e} in the band; "
          f"the screen's margin {SCREEN} is {summary['margin']:.0f}x the latter")
    if args.out:
        args.out.write_text(json.dumps({**git_state(), "machine": machine_info(), "problem": problem.name,
                                        "command": "python benchmarks/kde_precision.py " + " ".join(sys.argv[1:]),
                                        "states": args.states, "summary": summary, "rows": rows},
                                       indent=1) + "\n")


if __name__ == "__main__":
    main()
