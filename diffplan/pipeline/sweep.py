"""`diffplan sweep`: every combination of a grid of options, each pipeline a Ray task (docs/cli.md#sweeps).

    diffplan sweep problems/unicycle.yaml --grid train.seed=0,1,2 --grid train.epochs=500,1000

    axes = [parse_axis("train.seed=0,1,2")]
    result = run_sweep("problems/unicycle.yaml", axes, [], cache=Cache(".diffplan"))
    result.runs      # one row per combination: its options and the rollout's metrics
    result.groups    # over the seed keys (every key ending in `.seed`): mean, std, min, max

Ray is the engine (`pip install -e '.[sweep]'`): an embedded local Ray with this machine's CPUs by
default, or a running cluster (`address`, or `$RAY_ADDRESS`), whose nodes then share the cache
folder. Each task declares its CPUs and sets its torch threads to them; a task whose worker dies is
retried by Ray. The combinations share their stages through the cache (content-addressed, safe
under concurrent writers): a forward stage that several combinations need runs once, as a Ray
task the others depend on, and a sweep interrupted and run again computes only what is missing.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import itertools
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..errors import EXIT_INTERNAL, DiffplanError, ProblemError

__all__ = ["Axis", "SweepResult", "parse_axis", "combinations", "run_sweep", "summarise", "markdown", "csv_text",
           "write_report", "SHOWN_METRICS", "TASK_RETRIES"]

#: the metrics the Markdown table shows (all scalar metrics go to --json and --csv)
SHOWN_METRICS = ("energy_ratio", "mean_error", "cov_error", "in_target", "in_obstacle_final")
TASK_RETRIES = 3  # Ray reruns a task whose worker died this many times


@dataclasses.dataclass(frozen=True)
class Axis:
    """One `--grid KEY=V1,V2,...`: the key and its values, as the texts `--set` reads. Keys joined
    by `+` (forward.seed+train.seed=0,1,2) move together: each value is given to every one."""

    key: str
    values: tuple[str, ...]

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(self.key.split("+"))

    @property
    def is_seed(self) -> bool:
        return all(k.endswith(".seed") or k == "seed" for k in self.keys)

    def sets(self, value: str) -> tuple[str, ...]:
        return tuple(f"{k}={value}" for k in self.keys)


def _split_top(text: str) -> list[str]:
    """Split at the commas outside brackets and quotes: "[32, 32],[64, 64]" -> two values."""
    out, depth, quote, cur = [], 0, "", []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur).strip())
    return out


def parse_axis(spec: str) -> Axis:
    """`KEY=V1,V2,...` -> Axis; each value is read as `--set KEY=V` reads it."""
    from ..problem.overrides import parse_override

    key, sep, text = spec.partition("=")
    label = f"--grid {key.strip() or spec}"
    values = tuple(_split_top(text)) if sep else ()
    if not sep or not text.strip() or any(v == "" for v in values):
        raise ProblemError("expected KEY=V1,V2,... (values separated by commas), e.g. train.seed=0,1,2",
                           file=label)
    if len(set(values)) != len(values):
        raise ProblemError(f"a value is repeated in {text!r}", file=label)
    axis = Axis("+".join(k.strip() for k in key.split("+")), values)
    for v in values:
        try:
            for s in axis.sets(v):
                parse_override(s)  # a bad key path or value fails here, named
        except ProblemError as exc:
            raise ProblemError(exc.message, path=exc.path, file=label) from None
    return axis


def combinations(axes: Sequence[Axis]) -> list[tuple[str, ...]]:
    """Every combination as `--set` strings, the first axis slowest."""
    keys = [k for a in axes for k in a.keys]
    if len(set(keys)) != len(keys):
        raise ProblemError("a key is swept twice", file=f"--grid {next(k for k in keys if keys.count(k) > 1)}")
    return [tuple(s for a, v in zip(axes, vals) for s in a.sets(v))
            for vals in itertools.product(*(a.values for a in axes))]


@dataclasses.dataclass
class SweepResult:
    """The sweep's runs (options, keys, metrics) and their summary over the seed keys."""

    axes: list[Axis]
    runs: list[dict[str, Any]]
    groups: list[dict[str, Any]]

    def to_json(self) -> dict[str, Any]:
        return {"axes": [{"key": a.key, "values": list(a.values)} for a in self.axes], "runs": self.runs,
                "groups": self.groups}


def _require_ray():
    try:
        import ray
    except ImportError:
        raise DiffplanError("sweep: Ray is not installed; install the extra: pip install -e '.[sweep]' "
                            "(or pip install 'ray[default]')") from None
    return ray


def _task(stage: str, path: str, overrides: Sequence[str], cache_root: str, device: str, threads: int,
          *upstream) -> dict[str, Any]:
    """One pipeline up to `stage`, in a Ray worker (upstream: the tasks it waits for)."""
    import torch

    torch.set_num_threads(max(1, threads))
    return _run_one(stage, path, overrides, cache_root, device, threads)


def _run_one(stage: str, path: str, overrides: Sequence[str], cache_root: str, device: str,
             threads: int) -> dict[str, Any]:
    """One pipeline up to `stage`: its key, metrics and warnings, or its error and exit code."""
    from ..problem.loader import load_problem
    from .cache import Cache
    from .runner import Pipeline

    pipe = Pipeline(load_problem(path, list(overrides)), cache=Cache(cache_root), device=device, threads=threads,
                    overrides=list(overrides))
    with contextlib.redirect_stderr(io.StringIO()) as err:  # a worker's progress lines are not the sweep's
        try:
            art = pipe.get(stage)
        except DiffplanError as exc:  # the user's kind of failure: its message and exit code, to the driver
            return {"error": str(exc), "exit_code": exc.exit_code}
    warnings = [ln for ln in err.getvalue().splitlines() if ln.startswith("warning:")]
    return {"key": art.key, "metrics": art.meta.get("metrics", {}) if stage == "rollout" else {},
            "warnings": warnings}


def run_sweep(path: str | Path, axes: Sequence[Axis], overrides: Sequence[str], *, cache, device: str = "cpu",
              cpus_per_task: int = 1, address: str | None = None, num_cpus: int | None = None) -> SweepResult:
    """Run the rollout of every combination of `axes` (after the `overrides`) as Ray tasks.

    Args:
        path: the problem file.
        axes: the swept options.
        overrides: `--set` strings every combination shares (before the swept ones).
        cache: the `Cache` (on a cluster: a folder every node sees).
        device: cpu or cuda (a task then asks Ray for one GPU).
        cpus_per_task: the CPUs each task declares, and its torch threads.
        address: a running Ray cluster (None: $RAY_ADDRESS, else a local Ray started here).
        num_cpus: the local Ray's CPUs (None: this machine's).

    Returns:
        The `SweepResult`.
    """
    from ..problem.loader import load_problem
    from ..progress import log, progress
    from .runner import Pipeline

    ray = _require_ray()
    path = str(Path(path).absolute())
    combos = combinations(axes)
    # every combination is loaded (so a bad value fails before any work) and its forward key found
    pipes = [Pipeline(load_problem(path, [*overrides, *c]), cache=cache, device=device) for c in combos]
    forward_keys = [p.key("forward") for p in pipes]
    # the runs a previous sweep (or run) finished: their tasks find the cache and compute nothing
    cached = sum(cache.get("rollout", p.key("rollout")) is not None for p in pipes)
    if cached == len(pipes):  # nothing to compute: read every run here, with no Ray to start
        log(f"sweep: {len(pipes)} runs (0 forward stages shared, {cached} cached): nothing to compute, "
            "Ray not started")
        root = str(cache.root)
        outs = [_run_one("rollout", path, [*overrides, *c], root, device, cpus_per_task) for c in combos]
        return _result(axes, combos, outs)
    address = address or os.environ.get("RAY_ADDRESS") or None
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no report to Ray's servers unless the user asks
    # Ray's own messages (a worker died, ...) go to stderr: stdout is for data
    with contextlib.redirect_stdout(sys.stderr):
        started = not ray.is_initialized()
        if started:
            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR",
                                  "configure_logging": True}
            if address:
                ray.init(address=address, **kw)
            else:
                ray.init(num_cpus=num_cpus or os.cpu_count() or 1, **kw)
        try:
            gpus = 1 if device.startswith("cuda") else 0
            remote = ray.remote(num_cpus=cpus_per_task, num_gpus=gpus, max_retries=TASK_RETRIES)(_task)
            root = str(cache.root)
            shared: dict[str, Any] = {}  # forward key -> the task that computes it, where two runs need it
            for key, c in zip(forward_keys, combos):
                if forward_keys.count(key) > 1 and key not in shared and cache.get("forward", key) is None:
                    shared[key] = remote.remote("forward", path, [*overrides, *c], root, device, cpus_per_task)
            refs = [remote.remote("rollout", path, [*overrides, *c], root, device, cpus_per_task,
                                  *([shared[k]] if k in shared else [])) for k, c in zip(forward_keys, combos)]
            log(f"sweep: {len(refs)} runs ({len(shared)} forward stage{'' if len(shared) == 1 else 's'} shared, "
                f"{cached} cached) on {int(ray.cluster_resources().get('CPU', 0))} CPUs, {cpus_per_task} per run")
            pending = list(refs)
            try:
                with progress("sweep", total=len(refs)) as bar:
                    while pending:
                        done, pending = ray.wait(pending, num_returns=1)
                        bar.advance(len(done))
                outs = ray.get(refs)
            except ray.exceptions.RayError as exc:  # a worker that died more often than Ray retries it, ...
                first = (str(exc).strip().splitlines() or [""])[0]
                err = DiffplanError(f"sweep: a run failed in Ray ({type(exc).__name__}: {first}); the runs "
                                    f"done are cached, a rerun computes the rest")
                err.exit_code = EXIT_INTERNAL
                raise err from None
        finally:
            if started:
                ray.shutdown()
    return _result(axes, combos, outs)


def _result(axes: Sequence[Axis], combos: list[tuple[str, ...]], outs: list[dict[str, Any]]) -> SweepResult:
    """The runs' outcomes as a `SweepResult`; the first failed run raised with its exit code."""
    failed = [(c, out) for c, out in zip(combos, outs) if "error" in out]
    if failed:
        c, out = failed[0]
        err = DiffplanError(f"sweep: {len(failed)} of {len(combos)} runs failed; the first, {' '.join(c)}: "
                            f"{out['error']}")
        err.exit_code = out["exit_code"]
        raise err
    runs = []
    for vals, out in zip(itertools.product(*(a.values for a in axes)), outs):
        values = dict(zip([a.key for a in axes], vals))
        runs.append({"options": values, "rollout_key": out["key"],
                     "metrics": out["metrics"], "warnings": out["warnings"]})
    return SweepResult(list(axes), runs, summarise(list(axes), runs))


def _scalar(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def summarise(axes: Sequence[Axis], runs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Over the seed axes: one group per combination of the other axes, with each metric's mean,
    standard deviation (n - 1 in the denominator; None for one run), min and max. No seed axis: []."""
    if not any(a.is_seed for a in axes):
        return []
    others = [a.key for a in axes if not a.is_seed]
    groups: dict[tuple, list[dict]] = {}
    for r in runs:
        groups.setdefault(tuple(r["options"][k] for k in others), []).append(r)
    out = []
    for vals, members in groups.items():
        names = [m for m in members[0]["metrics"] if all(_scalar(r["metrics"].get(m)) for r in members)]
        stats = {}
        for m in names:
            xs = [float(r["metrics"][m]) for r in members]
            mean = sum(xs) / len(xs)
            std = math.sqrt(sum((x - mean) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else None
            stats[m] = {"mean": mean, "std": std, "min": min(xs), "max": max(xs)}
        out.append({"options": dict(zip(others, vals)), "runs": len(members), "metrics": stats})
    return out


def markdown(result: SweepResult) -> str:
    """The runs and (with a seed axis) the groups as Markdown tables."""
    keys = [a.key for a in result.axes]
    shown = _shown(result)
    lines = ["| " + " | ".join([*keys, *shown]) + " |", "|" + "---|" * (len(keys) + len(shown))]
    for r in result.runs:
        lines.append("| " + " | ".join([*(r["options"][k] for k in keys),
                                         *(_fmt(r["metrics"].get(m)) for m in shown)]) + " |")
    if result.groups:
        others = [a.key for a in result.axes if not a.is_seed]
        seeds = ", ".join(a.key for a in result.axes if a.is_seed)
        lines += ["", f"Over {seeds}: mean +- std (min to max)", "",
                  "| " + " | ".join([*others, "runs", *shown]) + " |", "|" + "---|" * (len(others) + 1 + len(shown))]
        for g in result.groups:
            cells = []
            for m in shown:
                s = g["metrics"].get(m)
                cells.append("" if s is None else f"{_fmt(s['mean'])} +- {_fmt(s['std'])} "
                                                  f"({_fmt(s['min'])} to {_fmt(s['max'])})")
            lines.append("| " + " | ".join([*(g["options"][k] for k in others), str(g["runs"]), *cells]) + " |")
    return "\n".join(lines)


def csv_text(result: SweepResult) -> str:
    """One row per run: the swept options, then every scalar metric."""
    import csv

    keys = [a.key for a in result.axes]
    names = sorted({m for r in result.runs for m, v in r["metrics"].items() if _scalar(v)})
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*keys, *names])
    for r in result.runs:
        w.writerow([*(r["options"][k] for k in keys), *(repr(float(r["metrics"][m])) if _scalar(r["metrics"].get(m))
                                                        else "" for m in names)])
    return buf.getvalue()


def _shown(result: SweepResult) -> list[str]:
    """The SHOWN_METRICS the runs have; in_obstacle_final only where some run left a particle in an
    obstacle (else it is 0 throughout)."""
    return [m for m in SHOWN_METRICS if any(r["metrics"].get(m) for r in result.runs)
            or (m != "in_obstacle_final" and any(_scalar(r["metrics"].get(m)) for r in result.runs))]


def _fmt(x) -> str:
    if not _scalar(x):
        return "-"
    return f"{x:.4g}"


def _figure(result: SweepResult, metric: str) -> str:
    """One metric against each swept value (a panel per axis; the seed axes only when alone): a
    dot per run, the mean over the runs at each value a line. A base64 PNG."""
    import base64

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    axes = [a for a in result.axes if not a.is_seed] or list(result.axes)
    fig, panels = plt.subplots(1, len(axes), figsize=(3.6 * len(axes) + 0.6, 3.0), squeeze=False)
    for ax, axis in zip(panels[0], axes):
        pos = {v: i for i, v in enumerate(axis.values)}
        xs = [pos[r["options"][axis.key]] for r in result.runs if _scalar(r["metrics"].get(metric))]
        ys = [r["metrics"][metric] for r in result.runs if _scalar(r["metrics"].get(metric))]
        ax.plot(xs, ys, "o", color="#1f77b4", alpha=0.6, ms=5)
        means = [(i, sum(y for x, y in zip(xs, ys) if x == i) / xs.count(i)) for i in range(len(axis.values))
                 if i in xs]
        if means:
            ax.plot(*zip(*means), "-", color="#d62728", lw=1.5)
        ax.set_xticks(range(len(axis.values)), axis.values)
        ax.set_xlim(-0.5, len(axis.values) - 0.5)
        ax.set_xlabel(axis.key)
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def write_report(result: SweepResult, path: str | Path, *, name: str, sets: Sequence[str] = ()) -> Path:
    """The sweep's HTML report (figures inline), written to a scratch name and renamed into place."""
    import jinja2

    from .. import __version__
    from ..resources import template_loader
    from .fileio import replace_text

    path = Path(path)
    metrics = _shown(result)
    env = jinja2.Environment(loader=template_loader(), autoescape=True)
    html = env.get_template("sweep.html.j2").render(
        name=name, version=__version__, axes=result.axes, runs=result.runs, groups=result.groups,
        group_keys=[a.key for a in result.axes if not a.is_seed], metrics=metrics, sets=list(sets), fmt=_fmt,
        figures=[{"metric": m, "png": _figure(result, m)} for m in metrics])
    replace_text(path, html)
    return path
