"""Run the paper's experiments with their shipped settings; print one table and write a results file.

    python benchmarks/run_all.py                  # all runs, fresh cache in a temp folder
    python benchmarks/run_all.py --only unicycle  # runs whose label contains 'unicycle'
    python benchmarks/run_all.py --only /score,/shipped  # runs whose label contains either
    python benchmarks/run_all.py --stages         # also the forward/train stage benchmarks
    python benchmarks/run_all.py --render FILE    # the README's results table from a results file
    python benchmarks/run_all.py --suite untuned  # problems with no stage options (benchmarks/untuned/)
    python benchmarks/run_all.py --suite start    # start distributions: p_start -> p_n -> p_target
    python benchmarks/run_all.py --small --threads 1 --out A.json   # every run at toy sizes (minutes)
    python benchmarks/run_all.py --small --threads 1 --compare A.json  # same figures as A, to 1e-6?
    python benchmarks/run_all.py --seeds 5        # each run over seeds 0-4 with `diffplan sweep` (Ray)
    python benchmarks/run_all.py --suite untuned --set train.walls=none --out B.json  # every run with that too

`--small` appends `SMALL` overrides to every run: the same code paths (every
algorithm, warm start, guard, handover) at sizes that take minutes in all. With
the thread count pinned it is deterministic, so `--compare` is the check that a
change which should not move a float (a refactor) did not: every metric and
every cache key of every run equal to the file's, to `--rtol` relative.

Each run goes through the same pipeline as `diffplan run` (check, forward,
train, rollout, report) with a fresh cache, so the wall times are honest.

The results file is `benchmarks/results/<date>-<commit>.json`: the machine
(processor, cores, memory), the versions (Python, torch, numpy, scipy, sympy,
the git commit and whether the tree was dirty), and for every run its
overrides, every metric of the rollout and the wall time of every stage. The
README's results table is `--render` of the committed files it names (a test
checks that they agree), so every figure in it traces back to a run. With
several files, a later file's run replaces an earlier file's of the same label
(a row measured again after its problem changed keeps the other rows' file).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT))

RUNS = [
    # label, problem, overrides, the row's name in the README table
    ("unicycle/score", "unicycle.yaml", [], "unicycle, `score` (shipped)"),
    # the kl rows from random weights keep the forward stage they were measured with (the
    # problem files once set it; `auto` gives Algorithm 1 alone one substep and uniform snapshots;
    # the unicycle's file had 40000 forward particles until 2026-12-23, and until 2026-12-24 the rest
    # of these: the row's keys are those it was measured with)
    ("unicycle/kl", "unicycle.yaml", ["train.algorithm=kl", "forward.substeps=4", "forward.spacing=dense_start",
                                      "forward.particles=40000", "forward.snapshots=100", "train.loss=energy",
                                      "train.epochs=400", "train.lr=3e-3", "train.batch_size=16384",
                                      "train.extra_queries=5000"],
     "unicycle, `kl` (energy loss)"),
    ("unicycle_obstacles/score", "unicycle_obstacles.yaml", [], "unicycle_obstacles, `score` (shipped)"),
    # the file's score-fit keys set back to the defaults' (what the file would be without them)
    ("unicycle_obstacles/defaults", "unicycle_obstacles.yaml",
     ["train.epochs=2000", "train.batch_size=4096", "train.lr=1e-3", "train.extra_queries=auto",
      "train.bandwidth_scale=auto", "train.walls=auto"],
     "unicycle_obstacles, `score`, the file's train keys at the defaults"),
    # only the fit's length and step (epochs, batch, lr) and its extra queries at the defaults'
    ("unicycle_obstacles/default-fit", "unicycle_obstacles.yaml",
     ["train.epochs=2000", "train.batch_size=4096", "train.lr=1e-3", "train.extra_queries=auto"],
     "unicycle_obstacles, `score`, the file's epochs, batch, lr and extra queries at the defaults"),
    ("unicycle_obstacles/kl", "unicycle_obstacles.yaml", ["train.algorithm=kl"],
     "unicycle_obstacles, `kl` (energy loss, from the score network)"),
    # Algorithm 1 from random weights (no warm start), at the settings it was shipped with before
    ("unicycle_obstacles/kl-cold", "unicycle_obstacles.yaml",
     ["train.algorithm=kl", "train.init=none", "train.epochs=300", "train.lr=3e-3", "forward.substeps=4",
      "forward.spacing=dense_start"],
     "unicycle_obstacles, `kl` from random weights (`kl-cold`)"),
    ("five_d_bilinear/shipped", "five_d_bilinear.yaml", [], "five_d_bilinear, `kl` (shipped, energy loss)"),
    ("five_d_bilinear/score", "five_d_bilinear.yaml", ["train.algorithm=score"], "five_d_bilinear, `score`"),
    ("lti_bistable/gramian", "lti_bistable.yaml", [], "lti_bistable, `gramian` (shipped)"),
    ("unstable_oscillator/gramian", "unstable_oscillator.yaml", [], "unstable_oscillator, `gramian` (shipped)"),
    ("plane_box/score", "plane_box.yaml", [], "plane_box, `score` (shipped)"),
    ("car/kl", "car.yaml", [], "car, `kl` from the score fit (shipped)"),
    ("room/score", "room.yaml", [], "room, `score` (shipped)"),
]
# Problems nobody tuned (issue 18): files written from docs/problem-format.md alone, with no stage
# option; what the defaults reach on them, and which warnings they print.
UNTUNED = [
    ("untuned/unicycle_plain", "benchmarks/untuned/unicycle_plain.yaml", [], "unicycle, no tuning keys"),
    ("untuned/car", "benchmarks/untuned/car.yaml", [], "kinematic car with steering (4-D)"),
    ("untuned/bot_box", "benchmarks/untuned/bot_box.yaml", [], "unicycle around a box, off-centre target"),
    ("untuned/brockett", "benchmarks/untuned/brockett.yaml", [], "Brockett integrator"),
    ("untuned/trailer", "benchmarks/untuned/trailer.yaml", [], "unicycle with a trailer (4-D)"),
    ("untuned/chained5", "benchmarks/untuned/chained5.yaml", [], "five-dimensional chained form (depth 4)"),
    ("untuned/room_passage", "benchmarks/untuned/room_passage.yaml", [], "room with a narrow passage"),
    ("untuned/unstable_oscillator", "problems/unstable_oscillator.yaml", [],
     "unstable oscillator, three Diracs (`gramian`)"),
    ("untuned/pendulum", "benchmarks/untuned/pendulum.yaml", [],
     "damped pendulum to upright (drift, `noise: forward`)"),
    ("untuned/bounded_ball", "benchmarks/untuned/bounded_ball.yaml", [],
     "bounded point robot around a ball, uniform box target"),
    ("untuned/plane", "benchmarks/untuned/plane_from_noise.yaml", [], "fully actuated plane, centred Gaussian"),
    ("untuned/plane_corner", "benchmarks/untuned/plane_corner.yaml", [],
     "fully actuated plane, Gaussian near a corner"),
    ("untuned/obstacles_plain", "benchmarks/untuned/obstacles_plain.yaml", [],
     "obstacle unicycle, no tuning keys"),
    ("untuned/plane_box", "benchmarks/untuned/plane_box.yaml", [], "fully actuated plane around a box"),
    ("untuned/plane_tight", "benchmarks/untuned/plane_tight.yaml", [],
     "fully actuated plane, tight Gaussian (std 0.1)"),
    # six more written from the docs on 2026-12-25 (docs/results.md#six-more-files-written-from-the-docs-2026-12-25)
    ("untuned/plane_two_modes", "benchmarks/untuned/plane_two_modes.yaml", [],
     "fully actuated plane, two-mode Gaussian mixture"),
    ("untuned/unicycle_offcentre", "benchmarks/untuned/unicycle_offcentre.yaml", [],
     "unicycle, off-centre target with a heading"),
    ("untuned/sphere3d", "benchmarks/untuned/sphere3d.yaml", [], "point robots in 3-D around a sphere"),
    ("untuned/double_integrator", "benchmarks/untuned/double_integrator.yaml", [],
     "double integrator on the plane (`gramian`)"),
    ("untuned/plane_rational", "benchmarks/untuned/plane_rational.yaml", [],
     "plane with rational and exponential input fields"),
    ("untuned/chained4", "benchmarks/untuned/chained4.yaml", [], "four-dimensional chained form (depth 3)"),
    # four more on 2026-12-25 (docs/results.md#a-torus-drifts-and-a-ring-2026-12-25)
    ("untuned/torus2", "benchmarks/untuned/torus2.yaml", [], "two angles on a torus, coupled inputs"),
    ("untuned/torus_obstacle", "benchmarks/untuned/torus_obstacle.yaml", [],
     "two angles on a torus, a disc across the seam"),
    ("untuned/van_der_pol", "benchmarks/untuned/van_der_pol.yaml", ["horizon=0.54"],
     "Van der Pol on R^2, at the horizon its forward stage names"),
    ("untuned/dubins_open", "benchmarks/untuned/dubins_open.yaml", [], "Dubins-like car (speed as a drift) on R^3"),
    ("untuned/ring_samples", "benchmarks/untuned/ring_samples.yaml", [],
     "unicycle, bounded controls, a ring of samples"),
    ("untuned/unicycle_forward_only", "benchmarks/untuned/unicycle_forward_only.yaml", [],
     "unicycle that only drives forward (v in [0, 1.5])"),
    ("untuned/two_unicycles", "benchmarks/untuned/two_unicycles.yaml", [], "two unicycles as one 6-D system"),
    ("untuned/lti1_diracs", "benchmarks/untuned/lti1_diracs.yaml", [], "unstable scalar LTI onto two Diracs"),
    ("untuned/quad2d", "benchmarks/untuned/quad2d.yaml", [], "planar quadrotor (gravity as the drift) on R^6"),
    # three more on 2026-12-25 (docs/results.md#diracs-for-a-learned-law-2026-12-25)
    ("untuned/plane_diracs", "benchmarks/untuned/plane_diracs.yaml", [], "fully actuated plane onto two Diracs"),
    ("untuned/unicycle_dirac", "benchmarks/untuned/unicycle_dirac.yaml", [], "unicycle parked at one point (a Dirac)"),
    ("untuned/brockett_mixture", "benchmarks/untuned/brockett_mixture.yaml", [],
     "Brockett integrator, two Gaussians along z"),
    ("untuned/big_plane", "benchmarks/untuned/big_plane.yaml", [], "fully actuated plane on a 40 x 40 field"),
    ("untuned/big_plane_190", "benchmarks/untuned/big_plane.yaml", ["horizon=190"],
     "the same at horizon 190, where its forward law mixes"),
    ("untuned/quad2d_short", "benchmarks/untuned/quad2d.yaml", ["horizon=0.5"],
     "planar quadrotor at horizon 0.5, a quarter of the file's"),
    # three more on 2026-12-25 (docs/results.md#mixtures-a-heading-window-and-a-current-2026-12-25)
    ("untuned/unicycle_seam", "benchmarks/untuned/unicycle_seam.yaml", [],
     "unicycle, heading on [0, 2 pi], parked across the seam"),
    ("untuned/unicycle_parking", "benchmarks/untuned/unicycle_parking.yaml", [],
     "unicycle to two parking spots (a Gaussian mixture)"),
    ("untuned/unicycle_current", "benchmarks/untuned/unicycle_current.yaml", [],
     "unicycle in a current (a drift), horizon 3"),
    ("untuned/unicycle_current_075", "benchmarks/untuned/unicycle_current.yaml", ["horizon=0.75"],
     "the same at horizon 0.75, where its misses' advice led"),
    # two more on 2026-12-25 (docs/results.md#a-predator-prey-system-and-a-rolling-disc-2026-12-25)
    ("untuned/lotka_volterra", "benchmarks/untuned/lotka_volterra.yaml", [],
     "predator-prey (a drift, state-scaled inputs), horizon 5"),
    ("untuned/lotka_volterra_12", "benchmarks/untuned/lotka_volterra.yaml", ["horizon=1.2"],
     "the same at horizon 1.2, where its misses' advice led"),
    ("untuned/rolling_disc", "benchmarks/untuned/rolling_disc.yaml", [], "rolling disc (4-D, depth 3)"),
]
# Start distributions (issue 22): p_start -> p_n -> p_target, the two examples with the shipped
# problems' settings and two files with no stage options
START = [
    ("start/unicycle", "examples/unicycle_start.yaml", [], "unicycle from a corner blob, shipped settings"),
    ("start/unicycle_obstacles", "examples/unicycle_obstacles_start.yaml", [],
     "obstacle unicycle from left of the discs, shipped settings"),
    ("start/unicycle_corner", "benchmarks/untuned/unicycle_corner_start.yaml", [],
     "unicycle from a corner blob, no stage options"),
    ("start/plane", "benchmarks/untuned/plane_start.yaml", [], "plane from a corner blob, no stage options"),
    ("start/plane_norm", "benchmarks/untuned/plane_norm_start.yaml", [],
     "plane, input norm at most 3, two clusters to a uniform square, no stage options"),
    ("start/torus", "benchmarks/untuned/torus_start.yaml", [],
     "torus, from a blob across both seams, no stage options"),
]
SUITES = {"shipped": RUNS, "untuned": UNTUNED, "start": START}
TITLES = {label: title for suite in SUITES.values() for label, _, _, title in suite}

# toy sizes for --small: a few minutes for all runs on 2 cores
SMALL = ["forward.particles=1500", "forward.snapshots=12", "train.epochs=12", "train.batch_size=512",
         "train.fit_particles=0", "train.extra_queries=100", "train.particles=200", "train.kl.epochs=3",
         "train.kl.particles=200", "rollout.particles=300", "rollout.target_samples=300"]

COLUMNS = ["energy_ratio", "energy_ratio_plot", "mean_error", "cov_error", "cov_error_plot", "in_target",
           "dirac_fraction", "obstacle_crossed_fraction", "in_obstacle_final"]


def run_one(label: str, problem: str, overrides: list[str], cache_root: Path) -> dict:
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem

    prob = load_problem(ROOT / problem if "/" in problem else ROOT / "problems" / problem, overrides)
    pipe = Pipeline(prob, cache=Cache(cache_root), overrides=overrides)
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    t0 = time.perf_counter()
    for stage in pipe.needed("report"):
        pipe.get(stage)
    total = time.perf_counter() - t0
    load_after = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    walls = {s: pipe.get(s).manifest.get("wall_s") for s in pipe.needed("report")}
    metrics = pipe.get("rollout").meta.get("metrics", {})
    return {"label": label, "problem": problem, "overrides": overrides,
            "algorithm": pipe.material("train")["algorithm"], "obstacles": len(prob.obstacles),
            "keys": {s: pipe.key(s) for s in pipe.needed("report")},
            "wall_s": walls, "total_s": total, "metrics": metrics,
            # what each stage warned (kept in its artifact's meta, as the runner prints it again)
            "warnings": [w for s in pipe.needed("report") for w in pipe.get(s).meta.get("warnings", ())],
            "auto": [[k, v] for k, v, _ in prob.resolved],
            # the 1-minute load average before and after: wall times on a loaded machine are not comparable
            "load_average": [load_before, load_after]}


SEED_KEYS = "forward.seed+train.seed+rollout.seed"  # one seed for every stage's draws, swept together


def run_seeds(label: str, problem: str, overrides: list[str], cache_root: Path, seeds: int, threads: int,
              first: int = 0) -> dict:
    """The run over seeds first .. first + seeds - 1 (every stage's seed the same), as `diffplan sweep` runs it: a
    Ray task per seed on this machine's CPUs (`threads` each, default 1); the metrics are the
    means, `over_seeds` their mean, std, min and max, `seed_runs` each seed's metrics and keys."""
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.sweep import parse_axis, run_sweep

    path = ROOT / problem if "/" in problem else ROOT / "problems" / problem
    axis = parse_axis(f"{SEED_KEYS}=" + ",".join(str(s) for s in range(first, first + seeds)))
    t0 = time.perf_counter()
    result = run_sweep(path, [axis], overrides, cache=Cache(cache_root), cpus_per_task=max(1, threads))
    total = time.perf_counter() - t0
    (group,) = result.groups
    from diffplan.problem.loader import load_problem
    from diffplan.stages.train.registry import algorithm_of

    prob = load_problem(path, overrides)
    return {"label": label, "problem": problem, "overrides": overrides, "algorithm": algorithm_of(prob).name,
            "obstacles": len(prob.obstacles), "seeds": seeds, "first_seed": first, "wall_s": {}, "total_s": total,
            # the means; a metric that is not one number (dirac_fraction: one per Dirac) from seed 0
            "metrics": {**result.runs[0]["metrics"], **{m: st["mean"] for m, st in group["metrics"].items()}},
            "over_seeds": group["metrics"],
            "seed_runs": [{"seed": r["options"][SEED_KEYS], "metrics": r["metrics"], "rollout_key": r["rollout_key"],
                           "warnings": r["warnings"]} for r in result.runs]}


def machine_info() -> dict:
    """What the figures were measured on: enough to tell two machines apart."""
    info: dict = {"platform": platform.platform(), "machine": platform.machine(),
                  "python": platform.python_version(), "cpus": os.cpu_count()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["processor"] = line.split(":", 1)[1].strip()
                break
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                info["memory_gib"] = round(int(line.split()[1]) / 2**20, 1)
                break
    except OSError:
        info["processor"] = platform.processor()
    import numpy
    import scipy
    import sympy
    import torch

    info["versions"] = {"torch": torch.__version__, "numpy": numpy.__version__, "scipy": scipy.__version__,
                        "sympy": sympy.__version__}
    info["torch_threads"] = torch.get_num_threads()
    info["cuda"] = torch.cuda.is_available()
    return info


def git_state() -> dict:
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout.strip()

    return {"commit": git("rev-parse", "HEAD"), "dirty": bool(git("status", "--porcelain", "--untracked-files=no"))}


# ----------------------------------------------------------------------------- rendering
def one_thread_pipelines(runs):
    """For each run (label, problem path from the repository root, overrides, ...): (run, problem,
    its Pipeline) on one thread, every run with the same fresh cache (removed afterwards)."""
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.pipeline.threads import cpu_threads
    from diffplan.problem.loader import load_problem

    root = Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory() as tmp, cpu_threads(1):
        for run in runs:
            prob = load_problem(root / run[1], run[2])
            yield run, prob, Pipeline(prob, cache=Cache(tmp), overrides=run[2])


def print_markdown_table(header: list[str], rows: list[list[str]]) -> None:
    """A Markdown table on stdout: the header, the rule, a line per row."""
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(row) + " |")


def write_results(kind: str, started, command: str, runs: list[dict], **extra) -> Path:
    """benchmarks/results/<date>-<kind>-<commit>.json: the runs with the commit, machine and command."""
    git = git_state()
    out = Path(__file__).resolve().parent / "results" / f"{started:%Y-%m-%d}-{kind}-{git['commit'][:7]}.json"
    out.write_text(json.dumps({"started": started.isoformat(timespec="seconds"), "git": git,
                               "machine": machine_info(), "command": command, **extra, "runs": runs},
                              indent=1, default=str) + "\n")
    print(f"wrote {out}", file=sys.stderr)
    return out


def _sig(v, digits: int = 2) -> str:
    """`digits` significant figures, no exponent for the sizes a table holds."""
    if v is None:
        return "-"
    if v == 0:
        return "0"
    from math import floor, log10

    places = max(digits - 1 - int(floor(log10(abs(v)))), 0)
    return f"{v:.{places}f}"


def _seconds(v) -> str:
    if v is None:
        return "-"
    return f"{v:.1f}" if v < 10 else f"{v:.0f}"


def _percent(v) -> str:
    if v is None:
        return "-"
    return "0" if v == 0 else f"{100 * v:.2g}%"


TABLE_HEADER = ("| run | energy ratio | energy ratio (plot) | mean error | cov error | cov error (plot) "
                "| ever into an obstacle | train s | total s |")


UNTUNED_HEADER = ("| problem (no stage options) | algorithm | energy ratio | energy ratio (plot) | mean error "
                  "| cov error | ever into an obstacle | warnings | total s |")


def render_untuned(doc: dict) -> str:
    """The table of the untuned suite: what the defaults reach, and what the tool warned."""
    lines = [UNTUNED_HEADER, "|" + "---|" * 9]
    for r in doc["runs"]:
        m = r["metrics"]
        dirac = "dirac_fraction" in m
        warned = sorted({w.split(":")[1].strip() for w in r.get("warnings", [])})
        cells = [TITLES.get(r["label"], r["label"]), f"`{r['algorithm']}`", _sig(m.get("energy_ratio")),
                 _sig(m.get("energy_ratio_plot")),
                 *(["-", "-"] if dirac else [_sig(m.get("mean_error")), _sig(m.get("cov_error"))]),
                 _percent(m.get("obstacle_crossed_fraction")) if r.get("obstacles") else "-",
                 ", ".join(warned) or "none", _seconds(r["total_s"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


START_HEADER = ("| problem | start mean to target mean | first leg vs p_n | energy ratio vs p_n's "
                "| cov error | cov error (plot) | put back from an obstacle | stages s |")


def render_start(doc: dict) -> str:
    """The table of the start suite: the first leg's end against p_n, the end against the target
    (`energy_ratio_noise`: over fresh p_n samples' distance, the ratio a run from p_n is judged by).
    "stages s" sums the stages' own wall times, each from its artifact: a run that took some of them
    from the cache of an earlier run of the same keys still shows what they cost there."""
    lines = [START_HEADER, "|" + "---|" * 8]
    for r in doc["runs"]:
        m = r["metrics"]
        cells = [TITLES.get(r["label"], r["label"]), _sig(m.get("mean_error_start")),
                 _sig(m.get("first_leg_energy_ratio")), _sig(m.get("energy_ratio_noise")), _sig(m.get("cov_error")),
                 _sig(m.get("cov_error_plot")),
                 _percent(m.get("obstacle_crossed_fraction")) if r.get("obstacles") else "-",
                 _seconds(sum(v for v in r["wall_s"].values() if v is not None))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def merge_results(docs: list[dict]) -> dict:
    """One results document from several: a later document's run replaces an earlier one's of the same
    label, in the earlier one's place; the first document's header (suite, commit, machine) is kept."""
    merged = {**docs[0], "runs": list(docs[0]["runs"])}
    for doc in docs[1:]:
        if doc.get("suite", "shipped") != merged.get("suite", "shipped"):
            raise ValueError(f"results of suite {doc.get('suite')!r} among {merged.get('suite')!r}")
        for run in doc["runs"]:
            at = [i for i, r in enumerate(merged["runs"]) if r["label"] == run["label"]]
            if at:
                merged["runs"][at[0]] = run
            else:
                merged["runs"].append(run)
    return merged


def render_files(paths: list[Path]) -> str:
    """The table of `merge_results` of the results files at `paths`."""
    return render_table(merge_results([json.loads(Path(p).read_text()) for p in paths]))


def render_table(doc: dict) -> str:
    """The README's results table: one row per run of a results file."""
    if doc.get("suite") == "untuned":
        return render_untuned(doc)
    if doc.get("suite") == "start":
        return render_start(doc)
    lines = [TABLE_HEADER, "|" + "---|" * 9]
    for r in doc["runs"]:
        m = r["metrics"]
        has_obstacles = bool(r.get("obstacles"))
        dirac = "dirac_fraction" in m  # mean and covariance of a Dirac mixture: not the figure that counts
        stats = r.get("over_seeds")

        def cell(name: str) -> str:  # over seeds: mean +- std
            if stats and stats.get(name) and stats[name].get("std") is not None:
                return f"{_sig(stats[name]['mean'])} ± {_sig(stats[name]['std'], 1)}"
            return _sig(m.get(name))

        k = r.get("first_seed", 0)
        cells = [TITLES.get(r["label"], r["label"]) + (f" (seeds {k}-{k + r['seeds'] - 1})" if stats else ""),
                 cell("energy_ratio"), cell("energy_ratio_plot"),
                 *(["-", "-", "-"] if dirac else [cell("mean_error"), cell("cov_error"), cell("cov_error_plot")]),
                 _percent(m.get("obstacle_crossed_fraction")) if has_obstacles else "-",
                 _seconds(r["wall_s"].get("train")), _seconds(r["total_s"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, list):
        return "/".join(fmt(x) for x in v)
    return str(v)


def print_wide_table(results: list[dict]) -> None:
    header = ["run", "algorithm", *COLUMNS, "forward_s", "train_s", "rollout_s", "total_s"]
    rows = []
    for r in results:
        m = r["metrics"]
        rows.append([r["label"], r["algorithm"], *[fmt(m.get(c)) for c in COLUMNS],
                     fmt(r["wall_s"].get("forward")), fmt(r["wall_s"].get("train")), fmt(r["wall_s"].get("rollout")),
                     fmt(r["total_s"])])
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, h in enumerate(header)]
    print("| " + " | ".join(h.ljust(w) for h, w in zip(header, widths)) + " |")
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for row in rows:
        print("| " + " | ".join(c.ljust(w) for c, w in zip(row, widths)) + " |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="",
                    help="run only labels containing this text (several, comma-separated: any of them)")
    ap.add_argument("--suite", default="shipped", choices=sorted(SUITES),
                    help="shipped: the paper's experiments; untuned: problems with no stage options; "
                         "start: start distributions")
    ap.add_argument("--out", default=None,
                    help="where to write the results (default benchmarks/results/<date>-<commit>.json)")
    ap.add_argument("--cache-dir", default=None, help="cache folder (default: a fresh temporary one)")
    ap.add_argument("--stages", action="store_true", help="also run the stage benchmarks")
    ap.add_argument("--render", metavar="FILE", nargs="+", default=None,
                    help="print the README's results table from results files (a later file's run replaces an "
                         "earlier's of the same label) and exit")
    ap.add_argument("--small", action="store_true", help="every run at toy sizes (SMALL overrides)")
    ap.add_argument("--threads", type=int, default=0, help="pin torch's CPU threads (0: its default)")
    ap.add_argument("--compare", metavar="FILE", default=None,
                    help="after the runs, check every metric and cache key against this results file")
    ap.add_argument("--rtol", type=float, default=1e-6, help="relative tolerance of --compare")
    ap.add_argument("--seeds", type=int, default=0, metavar="N",
                    help="each run over seeds 0 .. N-1 with diffplan sweep (the [sweep] extra): mean +- std")
    ap.add_argument("--first-seed", type=int, default=0, metavar="K",
                    help="with --seeds N: seeds K .. K+N-1 instead of 0 .. N-1 (to extend an earlier file)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="an override appended to every run's (repeatable), after --small's")
    args = ap.parse_args(argv)

    if args.render:
        print(render_files(args.render))
        return 0

    started = _dt.datetime.now(_dt.timezone.utc)
    cache_root = Path(args.cache_dir) if args.cache_dir else Path(tempfile.mkdtemp(prefix="diffplan-bench-"))
    results = []
    from diffplan.pipeline.threads import cpu_threads

    with cpu_threads(args.threads):
        for label, problem, overrides, _ in SUITES[args.suite]:
            if args.only and not any(part and part in label for part in args.only.split(",")):
                continue
            print(f"== {label}", file=sys.stderr, flush=True)
            sets = [*overrides, *(SMALL if args.small else []), *args.sets]
            results.append(run_seeds(label, problem, sets, cache_root, args.seeds, args.threads, args.first_seed)
                           if args.seeds
                           else run_one(label, problem, sets, cache_root))
    print_wide_table(results)

    stage_figures = {}
    if args.stages:
        for script in ("bench_forward.py", "bench_train.py"):
            out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script)], capture_output=True, text=True)
            print(out.stdout)
            stage_figures[script] = out.stdout
    git = git_state()
    doc = {"started": started.isoformat(timespec="seconds"), "git": git, "machine": machine_info(),
           "command": " ".join(["python", "benchmarks/run_all.py", *(argv if argv is not None else sys.argv[1:])]),
           "suite": args.suite, "runs": results, "stages": stage_figures}
    name = f"{started:%Y-%m-%d}-{'' if args.suite == 'shipped' else args.suite + '-'}{git['commit'][:7] or 'nogit'}"
    name += "".join("-" + s.replace("=", "-").replace(".", "_") for s in args.sets)
    out = Path(args.out) if args.out else RESULTS / f"{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, default=str) + "\n")
    os.replace(tmp, out)
    print(f"wrote {out}", file=sys.stderr)
    if args.compare:
        differences = compare(json.loads(Path(args.compare).read_text()), doc, args.rtol)
        for line in differences:
            print(line)
        print(f"{len(differences)} difference(s) from {args.compare} (rtol {args.rtol:g})", file=sys.stderr)
        return 1 if differences else 0
    return 0


def compare(before: dict, after: dict, rtol: float) -> list[str]:
    """Every metric and cache key of `after`'s runs that differs from `before`'s, one line each."""
    import math

    old = {r["label"]: r for r in before["runs"]}
    lines = []
    for r in after["runs"]:
        b = old.get(r["label"])
        if b is None:
            lines.append(f"{r['label']}: not in the earlier file")
            continue
        for stage, key in r.get("keys", {}).items():
            if b.get("keys", {}).get(stage) != key:
                lines.append(f"{r['label']}: {stage} key {b['keys'].get(stage, '-')[:12]} -> {key[:12]}")
        for name in sorted(set(b["metrics"]) | set(r["metrics"])):
            x, y = b["metrics"].get(name), r["metrics"].get(name)
            xs = x if isinstance(x, list) else [x]
            ys = y if isinstance(y, list) else [y]
            same = len(xs) == len(ys) and all(
                (u == v) or (isinstance(u, (int, float)) and isinstance(v, (int, float))
                             and math.isclose(u, v, rel_tol=rtol, abs_tol=1e-12))
                for u, v in zip(xs, ys))
            if not same:
                lines.append(f"{r['label']}: {name} {x} -> {y}")
    return lines


if __name__ == "__main__":
    sys.exit(main())
