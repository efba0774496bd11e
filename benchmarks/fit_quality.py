"""Is the training good? The train stage's fit measurement against the rollout it gives, on small
variants of the problems (the full-size ones take minutes to hours each on 2 cores).

    python benchmarks/fit_quality.py          # prints a table, writes benchmarks/results/<date>-fit-<commit>.json

The figures behind the thresholds of docs/theory.md#is-the-score-fit-good: the excess of the
score network's held-out error over its targets' noise against the terminal energy ratio, as
train.epochs grows; and the kl loss's convergence verdict. Each run is `diffplan rollout` (or
`train` for the kl runs) with a fresh cache, one thread.
"""
from __future__ import annotations

import datetime as _dt
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SQUARE = ["train.algorithm=score", "forward.particles=2000", "forward.snapshots=20", "rollout.particles=1000"]
UNICYCLE = ["forward.particles=5000", "forward.snapshots=50", "train.fit_particles=0", "train.extra_queries=1000",
            "train.batch_size=4096", "rollout.particles=1000"]
RUNS = [*[(f"integrator2d/epochs={e}", "tests/problems/integrator2d.yaml", [*SQUARE, f"train.epochs={e}"], True)
          for e in (5, 20, 50, 150, 500)],
        *[(f"unicycle/epochs={e}", "problems/unicycle.yaml", [*UNICYCLE, f"train.epochs={e}"], True)
          for e in (5, 100, 400)],
        ("unicycle_obstacles/epochs=400", "problems/unicycle_obstacles.yaml",
         ["forward.particles=5000", "forward.snapshots=50", "train.extra_queries=1000", "train.batch_size=4096",
          "train.epochs=400", "rollout.particles=1000"], True),
        ("unicycle_obstacles/kl", "problems/unicycle_obstacles.yaml",
         ["train.algorithm=kl", "forward.particles=5000", "forward.snapshots=50", "train.extra_queries=1000",
          "train.batch_size=4096", "train.epochs=400", "train.kl.epochs=120", "train.kl.particles=500"], False),
        ("five_d_bilinear/kl", "problems/five_d_bilinear.yaml", ["train.particles=200"], False)]


def main() -> int:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from run_all import one_thread_pipelines, print_markdown_table, write_results

    started = _dt.datetime.now(_dt.timezone.utc)
    rows = []
    for (label, path, overrides, rollout), _, pipe in one_thread_pipelines(RUNS):
        train = pipe.get("train")
        meta = train.meta
        fit = meta.get("fit") or (meta.get("init") or {}).get("fit") or {}
        metrics = pipe.get("rollout").meta.get("metrics", {}) if rollout else {}
        rows.append({"label": label, "problem": path, "overrides": overrides, "algorithm": meta.get("algorithm"),
                     "fit": fit, "convergence": meta.get("convergence"),
                     "energy_ratio": metrics.get("energy_ratio"), "cov_error": metrics.get("cov_error"),
                     "train_s": train.manifest.get("wall_s")})
    f = (lambda v: "-" if v is None else f"{v:.2g}")
    table = []
    for r in rows:
        fit, conv = r["fit"], r["convergence"] or {}
        bands = ("early", "middle", "late")
        held = ", ".join(f(fit["held_out"][b]) for b in bands) if fit.get("held_out") else "-"
        noise = ", ".join(f(fit["floor"][b]) for b in bands) if fit.get("floor") else "-"
        worst = fit.get("worst_band")
        verdict = str(fit.get("verdict"))
        if conv.get("verdict"):
            verdict += f"; kl {conv['verdict']} (tail share {f(conv.get('tail_share'))})"
        table.append([r["label"], verdict, held, noise, f(fit["excess"][worst]) if worst else "-",
                      f(r["energy_ratio"]), f(r["cov_error"])])
    print_markdown_table(["run", "verdict", "held-out (early, middle, late)", "noise", "worst excess",
                          "energy ratio", "cov error"], table)
    write_results("fit", started, "python benchmarks/fit_quality.py", rows, threads=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
