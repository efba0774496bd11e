"""The shipped unicycle against its settings before 2026-12-23, back to back in one process.

    python benchmarks/unicycle_candidate.py [--out benchmarks/results/FILE.json]

Until 2026-12-23 the shipped file ran 40000 forward particles, score targets at 10000 of
them (train.fit_particles) and the KDE without the walls' renormalisation (`walls: none`);
the file now runs the default 8000 particles, targets at all of them and `walls: auto`
(docs/results.md#problems-nobody-tuned, where this comparison was called the candidate).
Each run is `diffplan run` on a fresh cache (`run_all.run_one`, default seeds); the ratio of
the two wall times is the speed-up on this machine, and the metrics say what it costs.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

BEFORE = ["forward.particles=40000", "train.fit_particles=10000", "train.walls=none"]
SHOWN = ("energy_ratio", "mean_error", "cov_error", "energy_ratio_plot", "cov_error_plot")


def main(argv: list[str] | None = None) -> int:
    import run_all

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=None, help="also write the runs to this JSON file")
    args = parser.parse_args(argv)
    runs = []
    for label, overrides in (("before", BEFORE), ("shipped", [])):
        with tempfile.TemporaryDirectory() as tmp:
            print(f"== {label} {' '.join(overrides)}", file=sys.stderr, flush=True)
            runs.append(run_all.run_one(label, "unicycle.yaml", overrides, Path(tmp)))
    print("| run | total s | " + " | ".join(SHOWN) + " |")
    print("|---|---|" + "---|" * len(SHOWN))
    for r in runs:
        m = r["metrics"]
        print(f"| {r['label']} | {r['total_s']:.0f} | " + " | ".join(f"{m[k]:.3g}" for k in SHOWN) + " |")
    ratio = runs[0]["total_s"] / runs[1]["total_s"]
    print(f"\nspeed-up of the shipped file on this machine: {ratio:.2f}x (before {runs[0]['total_s']:.0f} s, "
          f"shipped {runs[1]['total_s']:.0f} s)")
    if args.out:
        doc = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "machine": run_all.machine_info(),
               "git": run_all.git_state(), "runs": runs, "speedup": ratio}
        args.out.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
