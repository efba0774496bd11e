"""Does the forward law reach p_n? The forward stage's mixing measurement on every shipped problem
and on the under-mixed room (tests/problems/room_walls.yaml) at several horizons.

    python benchmarks/mixing.py            # prints a table, writes benchmarks/results/<date>-mixing-<commit>.json

The figures behind the threshold of docs/theory.md#does-the-forward-law-reach-p_n and the CHANGELOG:
the shipped problems must not warn, the room at horizon 5 must, and the horizon it suggests must mix.
Each run is `diffplan forward` with a fresh cache (the shipped settings; the room's own file).
"""
from __future__ import annotations

import datetime as _dt
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

RUNS = [("unicycle", "problems/unicycle.yaml", []),
        ("unicycle_obstacles", "problems/unicycle_obstacles.yaml", []),
        ("five_d_bilinear", "problems/five_d_bilinear.yaml", []),
        ("five_d_bilinear/score", "problems/five_d_bilinear.yaml", ["train.algorithm=score"]),
        ("lti_bistable", "problems/lti_bistable.yaml", []),
        *[(f"room/horizon={h}", "tests/problems/room_walls.yaml", [f"horizon={h}"]) for h in (5, 10, 20, 22, 30)]]


def main() -> int:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from run_all import write_results

    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.pipeline.threads import cpu_threads
    from diffplan.problem.loader import load_problem
    from diffplan.stages.forward.mixing import mixing_warning

    started = _dt.datetime.now(_dt.timezone.utc)
    rows = []
    with tempfile.TemporaryDirectory() as tmp, cpu_threads(1):
        for label, path, overrides in RUNS:
            prob = load_problem(ROOT / path, overrides)
            art = Pipeline(prob, cache=Cache(tmp), overrides=overrides).get("forward")
            mix = art.meta.get("mixing") or {}
            coords = mix.get("ratio_per_coordinate") or {}
            worst = max((v for v in coords.values() if v is not None), default=None)
            rows.append({"label": label, "problem": path, "overrides": overrides, "mixed": mix.get("mixed"),
                         "ratio": mix.get("ratio"), "worst_coordinate_ratio": worst,
                         "threshold": mix.get("threshold"), "suggest": mix.get("suggest"),
                         "mixing_s": mix.get("elapsed_s"), "forward_s": art.manifest.get("wall_s"),
                         "warning": mixing_warning(mix, float(prob.horizon))})
    print("| run | mixed | ratio at T | worst coordinate | suggested horizon | mixing s | forward s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        f = (lambda v: "-" if v is None else f"{v:.2g}")
        s = r["suggest"]
        sug = "-" if not s else ("at least " if s["at_least"] else "") + f"{s['horizon']:g}"
        print(f"| {r['label']} | {r['mixed']} | {f(r['ratio'])} | {f(r['worst_coordinate_ratio'])} | {sug} "
              f"| {f(r['mixing_s'])} | {f(r['forward_s'])} |")
    out = write_results("mixing", started, "python benchmarks/mixing.py", rows)
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
