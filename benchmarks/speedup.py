"""End-to-end speed-up against an earlier commit: both `diffplan run`s on this machine, back to back.

    python benchmarks/speedup.py --baseline 8802cc5 problems/unicycle.yaml
    python benchmarks/speedup.py --baseline 8802cc5 problems/unicycle.yaml --set train.seed=1 --out F.json
    python benchmarks/speedup.py --baseline 8802cc5 problems/unicycle.yaml --set-current forward.snapshots=100

The baseline commit is checked out into a temporary git worktree (removed
after); each tree runs `python -m diffplan run PROBLEM --json` in a child
process with a fresh cache of its own and that tree on PYTHONPATH, the current
tree first, then the baseline, with the same environment (no --threads: each
uses its own default). Printed: each run's wall time (interpreter start
included, install excluded), the time of every stage from the artifacts'
manifests, the report's figures, and the ratio of the two wall times. Machines
here differ by 2x and more in speed: only the ratio carries over, and only when
the machine was otherwise idle (the load averages are printed with it).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ("energy_ratio", "mean_error", "cov_error", "energy_ratio_plot", "cov_error_plot", "in_target")


def stage_walls(cache: Path) -> dict:
    """wall_s of every stage whose manifest records one, by stage name (the folder's)."""
    out = {}
    for m in sorted(cache.glob("*/*/manifest.json")):
        try:
            wall = json.loads(m.read_text()).get("wall_s")
        except (OSError, ValueError):
            continue
        if wall is not None:
            out[m.parent.parent.name] = round(float(wall), 2)
    return out


def run_tree(tree: Path, problem: Path, overrides: list[str], cache: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree), DIFFPLAN_CACHE_DIR=str(cache))
    env.pop("DIFFPLAN_THREADS", None)
    args = [sys.executable, "-m", "diffplan", "run", str(problem), "--json"]
    for ov in overrides:
        args += ["--set", ov]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    t0 = time.perf_counter()
    proc = subprocess.run(args, cwd=tree, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{tree}: diffplan run exited {proc.returncode}:\n{proc.stderr[-2000:]}")
    metrics = json.loads(proc.stdout)["metrics"]
    return {"tree": str(tree), "wall_s": round(wall, 2), "stages": stage_walls(cache),
            "metrics": {k: metrics.get(k) for k in FIGURES}, "load_before": load,
            "load_after": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}


def git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(ROOT), *args], check=True, capture_output=True, text=True).stdout.strip()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problem", type=Path, help="a problem file, relative to the repository root")
    ap.add_argument("--baseline", required=True, help="the commit to compare against")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an override for both runs")
    ap.add_argument("--set-current", action="append", default=[], metavar="KEY=VALUE",
                    help="an override for the current tree's run only (a candidate setting against the "
                         "baseline's file as it was)")
    ap.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = ap.parse_args(argv)
    base = git("rev-parse", args.baseline)
    head = git("rev-parse", "HEAD")
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    with tempfile.TemporaryDirectory() as tmp:
        wt = Path(tmp) / "baseline"
        git("worktree", "add", "--detach", str(wt), base)
        try:
            print(f"current tree ({head[:7]}{' + changes' if dirty else ''}) ...", file=sys.stderr, flush=True)
            cur = run_tree(ROOT, args.problem, args.set + args.set_current, Path(tmp) / "cache-current")
            print(f"baseline ({base[:7]}) ...", file=sys.stderr, flush=True)
            old = run_tree(wt, args.problem, args.set, Path(tmp) / "cache-baseline")
        finally:
            git("worktree", "remove", "--force", str(wt))
    ratio = old["wall_s"] / cur["wall_s"]
    print(f"| | wall (s) | stages (s) | {' | '.join(FIGURES)} | load before, after |")
    print("|---|---|---|" + "---|" * len(FIGURES) + "---|")
    for name, r in ((f"baseline {base[:7]}", old), (f"current {head[:7]}{'+' if dirty else ''}", cur)):
        st = ", ".join(f"{k} {v:g}" for k, v in r["stages"].items())
        figs = " | ".join("" if r["metrics"][k] is None else f"{r['metrics'][k]:.4g}" for k in FIGURES)
        print(f"| {name} | {r['wall_s']:.1f} | {st} | {figs} | {r['load_before']:.2f}, {r['load_after']:.2f} |")
    print(f"\nspeed-up (baseline wall / current wall): {ratio:.2f}x")
    if args.out:
        args.out.write_text(json.dumps({"problem": str(args.problem), "overrides": args.set,
                                        "current_overrides": args.set_current,
                                        "baseline": base, "current": head, "current_dirty": dirty,
                                        "runs": {"baseline": old, "current": cur}, "speedup": ratio}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
