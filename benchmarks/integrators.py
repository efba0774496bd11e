"""The rollout's ODE schemes side by side: wall time, field evaluations and accuracy, on the LTI Dirac
problem (gramian law, stiff near T) and on a small learned law (the unicycle's score network).

    python benchmarks/integrators.py       # prints a table, writes benchmarks/results/<date>-integrators-<commit>.json

For every scheme: the integration's own wall time (`integrate_s` of the rollout meta) and its field
evaluations, the accepted / rejected steps and the smallest / largest step, the metrics the rollout
reports, and the distance of each particle's end point to a reference rollout of the same particles
(rk4 on a very fine grid: REFERENCE_STEPS steps, dense_end for the Dirac target), median and largest
(float32 artifacts: distances below ~1e-6 are rounding). The figures behind the recommendation in
docs/theory.md#the-reverse-rollout and the CHANGELOG. One thread, a fresh cache; forward and train
are computed once per problem and shared by its rollouts.
"""
from __future__ import annotations

import datetime as _dt
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

REFERENCE_STEPS = 2000
# the learned law: the unicycle's score network at sizes that train in about a minute
SMALL_SCORE = ["forward.particles=4000", "forward.snapshots=50", "forward.substeps=1", "train.epochs=300",
               "train.batch_size=4096", "train.fit_particles=0", "train.extra_queries=1000"]
PROBLEMS = [
    ("lti_bistable/gramian", "problems/lti_bistable.yaml", [],
     f"rollout.integrator=rk4 rollout.grid=dense_end rollout.steps={REFERENCE_STEPS}"),
    ("unicycle/score-small", "problems/unicycle.yaml", SMALL_SCORE,
     f"rollout.integrator=rk4 rollout.grid=uniform rollout.steps={REFERENCE_STEPS}"),
]
# label -> the rollout overrides of each scheme
SCHEMES = {
    "lti_bistable/gramian": [
        "rollout.integrator=rk4 rollout.grid=uniform",
        "rollout.integrator=rk4 rollout.grid=dense_end",  # the shipped setting
        "rollout.integrator=heun rollout.grid=dense_end",
        "rollout.integrator=dopri5 rollout.rtol=1e-3",
        "rollout.integrator=dopri5",  # the default tolerances
        "rollout.integrator=dopri5 rollout.rtol=1e-6",
        "rollout.integrator=dopri5 rollout.rtol=1e-7 rollout.atol=1e-8",
    ],
    "unicycle/score-small": [
        "rollout.integrator=euler",
        "rollout.integrator=heun",
        "rollout.integrator=rk4",  # the shipped setting (uniform, dt 0.05)
        "rollout.integrator=dopri5 rollout.rtol=1e-3",
        "rollout.integrator=dopri5",
        "rollout.integrator=dopri5 rollout.max_step=1",  # no cap at dt
    ],
}
METRICS = ["energy_ratio", "mean_error", "cov_error", "in_target", "dirac_fraction", "dirac_distance_median",
           "effort_mean"]


def _distance(a: np.ndarray, b: np.ndarray, periods: dict[int, float]) -> np.ndarray:
    """Per-particle Euclidean distance, periodic coordinates by their shorter way round."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    for j, p in periods.items():
        d[:, j] = (d[:, j] + p / 2) % p - p / 2
    return np.linalg.norm(d, axis=1)


def run_problem(label: str, path: str, base: list[str], reference: str, cache_root: Path) -> list[dict]:
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem

    def rollout(extra: str):
        overrides = base + extra.split()
        prob = load_problem(ROOT / path, overrides)
        pipe = Pipeline(prob, cache=Cache(cache_root), overrides=overrides)
        art = pipe.get("rollout")
        return prob, art.meta, pipe.load("rollout").terminal

    t0 = time.perf_counter()
    prob, _, ref = rollout(reference)
    ref_s = time.perf_counter() - t0
    dom = prob.domain
    periods = {j: float(dom.upper[j] - dom.lower[j]) for j in dom.periodic} if dom.bounded else {}
    rows = []
    for extra in SCHEMES[label]:
        _, meta, terminal = rollout(extra)
        dist = _distance(terminal, ref, periods)
        m = meta["metrics"]
        rows.append({
            "problem": label, "scheme": extra, "integrator": meta["integrator"], "grid": meta["grid"],
            "integrate_s": meta["integrate_s"], "evaluations": meta["evaluations"], "steps": meta["steps"],
            "rejected_steps": meta["rejected_steps"], "dt_min": meta["dt_min"], "dt_max": meta["dt_max"],
            "rtol": meta.get("rtol"), "atol": meta.get("atol"), "max_step": meta.get("max_step"),
            "distance_to_reference_median": float(np.median(dist)),
            "distance_to_reference_max": float(dist.max()),
            "metrics": {k: m[k] for k in METRICS if k in m},
        })
    rows.append({"problem": label, "scheme": f"reference: {reference}", "wall_s": ref_s})
    return rows


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, list):
        return "/".join(_fmt(x) for x in v)
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def main() -> int:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from run_all import git_state, machine_info

    from diffplan.pipeline.threads import cpu_threads

    started = _dt.datetime.now(_dt.timezone.utc)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp, cpu_threads(1):
        for label, path, base, reference in PROBLEMS:
            rows += run_problem(label, path, base, reference, Path(tmp))
    print("| problem | scheme | integrate s | evaluations | steps (rejected) | step min / max | "
          "to reference: median / max | energy ratio | mean error | cov error | dirac fraction | effort mean |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if "metrics" not in r:
            print(f"| {r['problem']} | {r['scheme']} | {_fmt(r['wall_s'])} (whole rollout) | | | | | | | | | |")
            continue
        m = r["metrics"]
        print(f"| {r['problem']} | {r['scheme'].replace('rollout.', '')} | {_fmt(r['integrate_s'])} "
              f"| {r['evaluations']} | {r['steps']} ({r['rejected_steps']}) | {_fmt(r['dt_min'])} / "
              f"{_fmt(r['dt_max'])} | {_fmt(r['distance_to_reference_median'])} / "
              f"{_fmt(r['distance_to_reference_max'])} | {_fmt(m.get('energy_ratio'))} "
              f"| {_fmt(m.get('mean_error'))} | {_fmt(m.get('cov_error'))} | {_fmt(m.get('dirac_fraction'))} "
              f"| {_fmt(m.get('effort_mean'))} |")
    git = git_state()
    out = ROOT / "benchmarks" / "results" / f"{started:%Y-%m-%d}-integrators-{git['commit'][:7]}.json"
    out.write_text(json.dumps({"started": started.isoformat(timespec="seconds"), "git": git,
                               "machine": machine_info(), "command": "python benchmarks/integrators.py",
                               "threads": 1, "reference_steps": REFERENCE_STEPS, "runs": rows}, indent=1) + "\n")
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
