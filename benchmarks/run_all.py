"""Run the paper's experiments with their shipped settings; print one table and write JSON.

    python benchmarks/run_all.py                  # all runs, fresh cache in a temp folder
    python benchmarks/run_all.py --only unicycle  # runs whose label contains 'unicycle'
    python benchmarks/run_all.py --stages         # also the forward/train stage benchmarks

Each run goes through the same pipeline as `diffplan run` (check, forward,
train, rollout, report) with a fresh cache, so the wall times are honest.
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

RUNS = [
    # label, problem, overrides, the target metrics of the experiment issue
    ("unicycle/score", "unicycle.yaml", []),
    ("unicycle/kl", "unicycle.yaml", ["train.algorithm=kl"]),
    ("unicycle_obstacles/score", "unicycle_obstacles.yaml", []),
    ("unicycle_obstacles/kl", "unicycle_obstacles.yaml", ["train.algorithm=kl"]),
    # Algorithm 1 from random weights (no warm start), at the settings it was shipped with before
    ("unicycle_obstacles/kl-cold", "unicycle_obstacles.yaml",
     ["train.algorithm=kl", "train.init=none", "train.epochs=300", "train.lr=3e-3"]),
    ("five_d_bilinear/shipped", "five_d_bilinear.yaml", []),
    ("five_d_bilinear/score", "five_d_bilinear.yaml", ["train.algorithm=score"]),
    ("lti_bistable/gramian", "lti_bistable.yaml", []),
]

COLUMNS = ["energy_ratio", "energy_ratio_plot", "mean_error", "cov_error", "cov_error_plot", "in_target",
           "dirac_fraction", "obstacle_crossed_fraction", "in_obstacle_final"]


def run_one(label: str, problem: str, overrides: list[str], cache_root: Path) -> dict:
    from diffplan.cache import Cache
    from diffplan.loader import load_problem
    from diffplan.pipeline import STAGES, Pipeline

    prob = load_problem(ROOT / "problems" / problem, overrides)
    pipe = Pipeline(prob, cache=Cache(cache_root), overrides=overrides)
    t0 = time.perf_counter()
    for stage in STAGES:
        pipe.get(stage)
    total = time.perf_counter() - t0
    walls = {s: pipe.get(s).manifest.get("wall_s") for s in STAGES}
    metrics = pipe.get("rollout").meta.get("metrics", {})
    return {"label": label, "problem": problem, "overrides": overrides, "algorithm": pipe.material("train")["algorithm"],
            "wall_s": walls, "total_s": total, "metrics": metrics,
            "report": str(pipe.get("report").path / pipe.get("report").meta.get("path", "report.html"))}


def fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, list):
        return "/".join(fmt(x) for x in v)
    return str(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="", help="run only labels containing this text")
    ap.add_argument("--json", default=str(ROOT / "benchmarks" / "results.json"), help="where to write the JSON")
    ap.add_argument("--cache-dir", default=None, help="cache folder (default: a fresh temporary one)")
    ap.add_argument("--stages", action="store_true", help="also run the stage benchmarks")
    args = ap.parse_args()

    cache_root = Path(args.cache_dir) if args.cache_dir else Path(tempfile.mkdtemp(prefix="diffplan-bench-"))
    results = []
    for label, problem, overrides in RUNS:
        if args.only and args.only not in label:
            continue
        print(f"== {label}", file=sys.stderr, flush=True)
        results.append(run_one(label, problem, overrides, cache_root))

    header = ["run", "algorithm", *COLUMNS, "forward_s", "train_s", "rollout_s", "total_s"]
    rows = []
    for r in results:
        m = r["metrics"]
        rows.append([r["label"], r["algorithm"], *[fmt(m.get(c)) for c in COLUMNS],
                     fmt(r["wall_s"]["forward"]), fmt(r["wall_s"]["train"]), fmt(r["wall_s"]["rollout"]),
                     fmt(r["total_s"])])
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, h in enumerate(header)]
    print("| " + " | ".join(h.ljust(w) for h, w in zip(header, widths)) + " |")
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for row in rows:
        print("| " + " | ".join(c.ljust(w) for c, w in zip(row, widths)) + " |")

    stage_figures = {}
    if args.stages:
        for script in ("bench_forward.py", "bench_train.py"):
            out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script)], capture_output=True, text=True)
            print(out.stdout)
            stage_figures[script] = out.stdout
    machine = {"platform": platform.platform(), "processor": platform.processor(), "python": platform.python_version()}
    try:
        import os

        machine["cpus"] = os.cpu_count()
        import torch

        machine["torch"] = torch.__version__
        machine["torch_threads"] = torch.get_num_threads()
    except Exception:  # pragma: no cover
        pass
    Path(args.json).write_text(json.dumps({"machine": machine, "runs": results, "stages": stage_figures},
                                          indent=1, default=str))
    print(f"wrote {args.json}", file=sys.stderr)


if __name__ == "__main__":
    main()
