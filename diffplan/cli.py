"""The `diffplan` command line: parses, renders, maps errors to exit codes.

Heavy imports (torch, sympy, matplotlib) happen inside the commands so that
`diffplan --help` is instant. Results and `--json` documents go to stdout;
progress, logs and human summaries to stderr.

Exit codes (the table is `diffplan.errors`): 0 ok, 1 a check failed, 2 invalid
input or a refused size, 3 internal error, 4 numerical failure, 130 interrupted.
Any unexpected exception is one line (`internal error: ...`, and the file that
holds its traceback) and exit 3; `--debug` shows the traceback instead.
"""
from __future__ import annotations

import functools
import os
import sys
from pathlib import Path
from typing import Callable, List, Optional

import typer

from .errors import EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_INVALID, DiffplanError, exit_codes_line

__all__ = [
    "ProblemArg", "SetOpt", "JsonOpt", "CacheOpt", "DeviceOpt", "ThreadsOpt", "ForceOpt", "check", "forward",
    "train", "rollout", "robustness", "report", "run", "sweep", "export", "status", "clean", "init", "main",
]

app = typer.Typer(
    name="diffplan",
    help="Feedback control and planning of nonlinear systems by score-matching diffusion.\n\n"
         "A problem file declares the dynamics, domain, obstacles, target and horizon; the stages "
         "check -> forward -> train -> rollout -> report turn it into a feedback law and a report. "
         "Each stage caches its artifact (default ./.diffplan, or $DIFFPLAN_CACHE_DIR).\n\n"
         f"Exit codes: {exit_codes_line()}.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)

ProblemArg = typer.Argument(..., help="The problem file (YAML).", exists=False, dir_okay=False)
SetOpt = typer.Option(None, "--set", help="Override an option: --set train.epochs=200 (repeatable).",
                      metavar="KEY=VALUE")
JsonOpt = typer.Option(False, "--json", help="Print a JSON document on stdout.")
CacheOpt = typer.Option(None, "--cache-dir", help="Cache folder (default ./.diffplan or $DIFFPLAN_CACHE_DIR).",
                        envvar="DIFFPLAN_CACHE_DIR", show_envvar=True)
DeviceOpt = typer.Option("cpu", "--device", help="Where tensors are made: cpu or cuda.")
ThreadsOpt = typer.Option(0, "--threads", min=0, envvar="DIFFPLAN_THREADS", show_envvar=True, metavar="N",
                          help="CPU threads torch uses while a stage computes (0: torch's default, all "
                               "cores). On a busy machine fewer can be faster. Not part of any cache key. "
                               "Without it, Algorithm 2's KDE targets run one snapshot per core and its score "
                               "fit uses all cores unless a 0.06 s probe finds them slower than one.")
ForceOpt = typer.Option(False, "--force", help="Recompute this stage even if it is cached.")
BudgetOpt = typer.Option(None, "--budget", metavar="TIME",
                         help="About how long the run may take (90s, 5m, 1h; or `budget:` in the file): the "
                              "particles and epochs are scaled to it from a short measured probe run, and "
                              "printed before the run starts. Sizes given with --set are kept.")


def _stderr():
    from rich.console import Console

    return Console(stderr=True, highlight=False)


def _stdout():
    from rich.console import Console

    return Console(highlight=False)


_DEBUG = {"on": False}


def _print_version(value: bool) -> None:
    if value:
        from . import __version__

        typer.echo(f"diffplan {__version__}")
        raise typer.Exit()


@app.callback()
def _options(debug: bool = typer.Option(False, "--debug", envvar="DIFFPLAN_DEBUG",
                                        help="Show the traceback of an internal error instead of one line."),
             version: bool = typer.Option(False, "--version", is_eager=True, callback=_print_version,
                                          help="Print diffplan's version and exit.")):
    _DEBUG["on"] = debug


def _write_traceback(exc: BaseException) -> Path | None:
    """The full traceback of an internal error, in a file of its own (None if even that fails)."""
    import tempfile
    import time
    import traceback

    from . import __version__

    text = (f"diffplan {__version__}, python {sys.version.split()[0]}, argv {sys.argv!r}\n\n"
            + "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))
    try:
        fd, name = tempfile.mkstemp(prefix=f"diffplan-internal-error-{time.strftime('%Y%m%d-%H%M%S')}-",
                                    suffix=".txt")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        return Path(name)
    except OSError:
        return None


def _guard(fn: Callable) -> Callable:
    """One place that maps errors to exit codes and messages (never a traceback, unless --debug)."""
    passthrough = tuple(e for e in (typer.Exit, getattr(typer, "Abort", None), getattr(typer, "TyperException", None))
                        if isinstance(e, type))

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except DiffplanError as exc:
            print(f"error: {exc}", file=sys.stderr)
            raise typer.Exit(exc.exit_code)
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            raise typer.Exit(EXIT_INTERRUPTED)
        except passthrough:  # typer's own exits and usage errors
            raise
        except MemoryError:
            print("error: out of memory; use fewer particles (forward.particles, rollout.particles) or a "
                  "smaller batch", file=sys.stderr)
            raise typer.Exit(EXIT_INVALID)
        except Exception as exc:
            if _DEBUG["on"]:
                raise
            where = _write_traceback(exc)
            msg = str(exc).splitlines()[0] if str(exc) else ""
            print(f"internal error: {type(exc).__name__}: {msg} (a bug in diffplan; "
                  + (f"the traceback is in {where}; " if where else "")
                  + "rerun with --debug to see it, and report it with that file and the problem file)",
                  file=sys.stderr)
            raise typer.Exit(EXIT_INTERNAL)

    return wrapper


def _check_device(device: str) -> str:
    if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
        raise DiffplanError(f"--device: expected cpu or cuda, got {device!r}")
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise DiffplanError("--device cuda: no CUDA device is available here (try --device cpu)")
    return device


def _pipeline(problem_path: Path, overrides: Optional[List[str]], cache_dir: Optional[Path],
              device: str = "cpu", force: tuple[str, ...] = (), resume: bool = False, threads: int = 0,
              budget: Optional[str] = None, measure: bool = True):
    """The pipeline of the problem with the overrides; with a budget (--budget or `budget:`), the sizes
    it chooses are --set strings after the user's (measure False: only from a probe already cached)."""
    import dataclasses

    from .problem.loader import load_problem

    overrides = list(overrides or [])
    if budget is not None:
        overrides.append(f"budget={budget}")
    # the file first: a mistake in it is reported before torch is imported
    problem = load_problem(problem_path, overrides)
    device = _check_device(device)
    from .pipeline.cache import Cache
    from .pipeline.runner import Pipeline
    from .progress import log

    cache = Cache(cache_dir)
    if problem.budget:
        from .pipeline.budget import plan_budget

        plan = plan_budget(problem_path, overrides, problem.budget, cache=cache, device=device, threads=threads,
                           measure=measure)
        if plan is None:
            log("budget: not planned yet (the first command that computes measures this machine)")
        else:
            for line in plan.lines():
                log(line)
            # recorded without the budget itself: `diffplan report` (no problem) then finds these sizes
            overrides = [o for o in overrides if not o.replace(" ", "").startswith("budget=")] + plan.sets
            problem = load_problem(problem_path, overrides)
            problem = dataclasses.replace(problem, resolved=tuple(problem.resolved) + plan.resolved)
    return Pipeline(problem, cache=cache, device=device, threads=threads, force=force, resume=resume,
                    overrides=overrides)


def _emit(doc) -> None:
    from .jsonutil import dumps

    sys.stdout.write(dumps(doc) + "\n")
    sys.stdout.flush()


def _artifact_doc(art) -> dict:
    return {"stage": art.stage, "key": art.key, "path": str(art.path),
            "wall_s": art.manifest.get("wall_s"), "meta": art.meta}


# ------------------------------------------------------------------------ commands
@app.command()
@_guard
def check(problem: Path = ProblemArg, set_: Optional[List[str]] = SetOpt, json_: bool = JsonOpt,
          strict: bool = typer.Option(False, "--strict", help="Exit 1 on any boundary failure, "
                                      "even on a set of measure zero."),
          cache_dir: Optional[Path] = CacheOpt, force: bool = ForceOpt):
    """Controllability (Lie brackets / Kalman rank) and the non-characteristic boundary.

    Example: diffplan check problems/unicycle.yaml
    """
    pipe = _pipeline(problem, set_, cache_dir, force=("check",) if force else (), measure=False)
    from .stages.check.render import render_check
    from .stages.check.stage import check_exit_code, check_failure

    art = pipe.get("check")
    # the key leaves out the name: a cached verdict of another file with the same system is this
    # file's verdict, under this file's name; `failure`: why the exit code is 1, and what to change
    result = {**art.meta, "problem": pipe.problem.name}
    why = check_failure(result, strict=strict)
    if json_:
        _emit({**result, "failure": why})
    else:
        render_check(result, _stdout())
    if why is not None:
        _stderr().print(f"check failed: {why}", markup=False)
    raise typer.Exit(check_exit_code(result, strict=strict))


@app.command()
@_guard
def forward(problem: Path = ProblemArg, set_: Optional[List[str]] = SetOpt, json_: bool = JsonOpt,
            budget: Optional[str] = BudgetOpt,
            device: str = DeviceOpt, threads: int = ThreadsOpt, cache_dir: Optional[Path] = CacheOpt,
            force: bool = ForceOpt):
    """Simulate the forward diffusion from the target and record its marginals (with a `start`,
    from p_start too; its artifact's path goes to stderr).

    Example: diffplan forward problems/unicycle.yaml --set forward.particles=20000
    """
    pipe = _pipeline(problem, set_, cache_dir, device, force=("forward", "start_forward") if force else (),
                     threads=threads, budget=budget)
    art = pipe.get("forward")
    if pipe.problem.start is not None:
        pipe.get("start_forward")
    _finish_stage(art, json_)


@app.command()
@_guard
def train(problem: Path = ProblemArg, set_: Optional[List[str]] = SetOpt, json_: bool = JsonOpt,
          budget: Optional[str] = BudgetOpt,
          device: str = DeviceOpt, threads: int = ThreadsOpt, cache_dir: Optional[Path] = CacheOpt,
          force: bool = ForceOpt, resume: bool = typer.Option(False, "--resume", help="Continue an interrupted training.")):
    """Learn the feedback law (runs forward first if needed; with a `start`, the first leg's law too,
    whose artifact's path goes to stderr).

    Example: diffplan train problems/unicycle.yaml --set train.epochs=500
    """
    from .pipeline import distributed

    pipe = _pipeline(problem, set_, cache_dir, device, force=("train", "start_train") if force else (),
                     resume=resume, threads=threads, budget=budget)
    if distributed.launched():  # under torchrun: the fit split over the ranks, rank 0 writes and prints
        art = distributed.train(pipe, resume=resume)
        if art is not None:
            _finish_stage(art, json_)
        return
    art = pipe.get("train")
    if pipe.problem.start is not None:
        pipe.get("start_train")
    _finish_stage(art, json_)


@app.command()
@_guard
def rollout(problem: Path = ProblemArg, set_: Optional[List[str]] = SetOpt, json_: bool = JsonOpt,
            budget: Optional[str] = BudgetOpt,
            device: str = DeviceOpt, threads: int = ThreadsOpt, cache_dir: Optional[Path] = CacheOpt,
            force: bool = ForceOpt):
    """Apply the learned feedback to fresh particles and measure it against the target.

    Example: diffplan rollout problems/unicycle.yaml --json | jq .energy_ratio
    """
    pipe = _pipeline(problem, set_, cache_dir, device, force=("rollout",) if force else (), threads=threads,
                     budget=budget)
    art = pipe.get("rollout")
    metrics = art.meta.get("metrics", {})
    if json_:
        _emit(metrics)
        return
    _print_metrics(metrics)
    print(art.path)


@app.command()
@_guard
def robustness(problem: Path = ProblemArg, set_: Optional[List[str]] = SetOpt, json_: bool = JsonOpt,
               budget: Optional[str] = BudgetOpt,
               device: str = DeviceOpt, threads: int = ThreadsOpt, cache_dir: Optional[Path] = CacheOpt,
               force: bool = ForceOpt):
    """Roll the law out on perturbed plants: a control rate with zero-order hold, process and sensor
    noise, gain and parameter errors, each from none to where it breaks (the `robustness:` options).

    Trains first if needed. The table goes to stderr, the artifact's path (or with --json the rows,
    series and the recommended control rate) to stdout.

    Example: diffplan robustness problems/unicycle.yaml --set 'robustness.combined=[control_rate=10]'
    """
    from .stages.robustness.stage import robustness_table

    pipe = _pipeline(problem, set_, cache_dir, device, force=("robustness",) if force else (), threads=threads,
                     budget=budget)
    art = pipe.get("robustness")
    if json_:
        _emit({k: art.meta.get(k) for k in ("rows", "series", "combined", "recommended_rate", "tolerance",
                                             "breaks", "particles")})
        return
    _stderr().print(robustness_table(art.meta))
    rate = art.meta.get("recommended_rate")
    _stderr().print("recommended control rate: " + (f"{rate:g} Hz (the lowest within the tolerance)" if rate
                                                    else "none of the rates tried is within the tolerance"))
    print(art.path)


@app.command()
@_guard
def report(problem: Optional[Path] = typer.Argument(None, help="The problem file; default: the most "
                                                     "recent rollout in the cache."),
           set_: Optional[List[str]] = SetOpt, json_: bool = JsonOpt,
           fmt: Optional[str] = typer.Option(None, "--format", help="html (default) or md."),
           animate: Optional[bool] = typer.Option(None, "--animate/--no-animate", help="The swarm's animation at "
                                                  "the top (default: report.animate, on)."),
           device: str = DeviceOpt, threads: int = ThreadsOpt, cache_dir: Optional[Path] = CacheOpt,
           force: bool = ForceOpt):
    """Write the HTML (or Markdown) report with figures and metrics; print its path.

    Example: diffplan report problems/unicycle.yaml   (or just: diffplan report)
    """
    from .pipeline.cache import Cache
    from .pipeline.runner import latest_problem_ref

    overrides = list(set_ or [])
    if problem is None:
        ref = latest_problem_ref(Cache(cache_dir))
        if ref is None or not ref.get("source"):
            raise DiffplanError("no rollout in the cache to report on: run `diffplan run PROBLEM` first, "
                                "or name a problem file")
        problem = Path(ref["source"])
        overrides = list(ref.get("overrides", [])) + overrides
    if fmt is not None:
        if fmt not in ("html", "md"):
            raise DiffplanError(f"--format: expected html or md, got {fmt!r}")
        overrides.append(f"report.format={fmt}")
    if animate is not None:
        overrides.append(f"report.animate={str(animate).lower()}")
    pipe = _pipeline(problem, overrides, cache_dir, device, force=("report",) if force else (),
                     threads=threads)
    art = pipe.get("report")
    _finish_report(pipe, art, json_)


@app.command()
@_guard
def run(problem: Path = ProblemArg, set_: Optional[List[str]] = SetOpt, json_: bool = JsonOpt,
        budget: Optional[str] = BudgetOpt,
        device: str = DeviceOpt, threads: int = ThreadsOpt, cache_dir: Optional[Path] = CacheOpt,
        no_check: bool = typer.Option(False, "--no-check", help="Go on even if `check` fails."),
        strict: bool = typer.Option(False, "--strict", help="Any boundary failure fails the check.")):
    """Run check, forward, train, rollout and report, reusing the cache; print the report path.

    Example: diffplan run problems/unicycle.yaml
    """
    from .errors import CheckFailed

    pipe = _pipeline(problem, set_, cache_dir, device, threads=threads, budget=budget)
    from .stages.check.render import check_summary
    from .stages.check.stage import check_failure

    result = pipe.get("check").meta
    _stderr().print(f"check: {check_summary(result)}")
    why = check_failure(result, strict=strict)
    if why is not None and not no_check:
        raise CheckFailed(f"check failed: {why} (`diffplan check` shows where); --no-check runs anyway")
    for stage in pipe.needed("report"):  # in pipeline order, report last
        art = pipe.get(stage)
    if not json_:
        _print_metrics(pipe.get("rollout").meta.get("metrics", {}))
    _finish_report(pipe, art, json_)


@app.command()
@_guard
def sweep(problem: Path = ProblemArg,
          grid: List[str] = typer.Option(..., "--grid", metavar="KEY=V1,V2,...",
                                         help="Sweep an option over these values (repeatable: every combination)."),
          set_: Optional[List[str]] = SetOpt, json_: bool = JsonOpt,
          csv_: bool = typer.Option(False, "--csv", help="Print one CSV row per run on stdout."),
          address: Optional[str] = typer.Option(None, "--address", envvar="RAY_ADDRESS", show_envvar=True,
                                                help="A running Ray cluster to join (default: a local Ray "
                                                     "started here with this machine's CPUs)."),
          cpus: int = typer.Option(1, "--cpus-per-run", min=1, metavar="N",
                                   help="CPUs each run declares to Ray, and its torch threads."),
          report: Optional[Path] = typer.Option(None, "--report", metavar="FILE.html",
                                                help="Also write an HTML report: the tables and a figure of "
                                                     "each metric against each swept value."),
          device: str = DeviceOpt, cache_dir: Optional[Path] = CacheOpt):
    r"""Run the pipeline of every combination of the --grid values as Ray tasks; a table of their metrics.

    Over the keys ending in `.seed` it gives mean +- std, min and max. Needs Ray, the extra
    pip install -e '.\[sweep]'. Example: diffplan sweep problems/unicycle.yaml --grid train.seed=0,1,2
    """
    from .pipeline.cache import Cache
    from .pipeline.sweep import csv_text, markdown, parse_axis, run_sweep, write_report
    from .progress import log

    if json_ and csv_:
        raise DiffplanError("--json and --csv: choose one")
    if report is not None and not report.absolute().parent.is_dir():
        raise DiffplanError(f"--report {report}: the folder {report.absolute().parent} does not exist")
    axes = [parse_axis(g) for g in grid]
    result = run_sweep(problem, axes, list(set_ or []), cache=Cache(cache_dir), device=_check_device(device),
                       cpus_per_task=cpus, address=address)
    if report is not None:
        log(f"sweep: report {write_report(result, report, name=problem.stem, sets=list(set_ or []))}")
    if json_:
        _emit(result.to_json())
    elif csv_:
        sys.stdout.write(csv_text(result))
    else:
        print(markdown(result))


@app.command()
@_guard
def export(problem: Path = ProblemArg, set_: Optional[List[str]] = SetOpt, json_: bool = JsonOpt,
           budget: Optional[str] = BudgetOpt,
           fmt: str = typer.Option("onnx", "--format", help="onnx (needs the `export` extra) or torch "
                                   "(a torch.export .pt2)."),
           output: Optional[Path] = typer.Option(None, "--output", "-o", help="The file to write "
                                                 "(default ./PROBLEM.onnx or .pt2); its sidecar is FILE.json."),
           device: str = DeviceOpt, threads: int = ThreadsOpt, cache_dir: Optional[Path] = CacheOpt):
    """Write the feedback law u = pi(t, x) as a file, with a sidecar, checked against the in-process law.

    Trains first if needed. Exits 1 when the file's parity error exceeds 1e-4 or its rollout's
    energy ratio is more than 10% from `diffplan rollout`'s (the files are written anyway).

    Example: diffplan export problems/unicycle.yaml -o policy.onnx
    """
    from .stages.export.formats import FORMATS

    if fmt not in FORMATS:
        raise DiffplanError(f"--format: expected one of {', '.join(sorted(FORMATS))}, got {fmt!r}")
    FORMATS[fmt].require()  # before anything is trained
    pipe = _pipeline(problem, set_, cache_dir, device, threads=threads, budget=budget)
    from .stages.export.stage import export_law, sidecar_path

    path = output or Path(f"{pipe.problem.name}{FORMATS[fmt].suffix}")
    sidecar = export_law(pipe, path, fmt=fmt)
    if json_:
        _emit(sidecar)
        return
    par = sidecar["parity"]
    _stderr().print(f"export: parity error {par['error']:.3g} on {par['points']} points; energy ratio "
                    f"{par['rollout']['energy_ratio_file']:.4g} (rollout {par['rollout']['energy_ratio_rollout']:.4g})")
    print(path)
    print(sidecar_path(path))


@app.command()
@_guard
def status(problem: Path = ProblemArg, set_: Optional[List[str]] = SetOpt, json_: bool = JsonOpt,
           budget: Optional[str] = BudgetOpt, cache_dir: Optional[Path] = CacheOpt):
    """List each stage as cached / stale / missing, and why it is stale.

    Example: diffplan status problems/unicycle.yaml --set horizon=8
    """
    pipe = _pipeline(problem, set_, cache_dir, budget=budget, measure=False)
    rows = pipe.status()
    if json_:
        _emit(rows)
        return
    from rich.table import Table

    table = Table(title=f"{pipe.problem.name}: cache {pipe.cache.root}")
    for col in ("stage", "state", "key", "why"):
        table.add_column(col)
    colours = {"cached": "green", "stale": "yellow", "missing": "red", "incomplete": "yellow"}
    for r in rows:
        table.add_row(r["stage"], f"[{colours[r['state']]}]{r['state']}[/]", r["key"][:12],
                      "; ".join(r["reasons"]))
    _stdout().print(table)
    auto = [a for r in rows for a in r["auto"]]
    if auto:
        chosen = Table(title="options chosen by auto")
        for col in ("option", "value", "why"):
            chosen.add_column(col)
        for a in auto:
            chosen.add_row(a["option"], str(a["value"]), a["reason"])
        _stdout().print(chosen)


@app.command()
@_guard
def clean(problem: Optional[Path] = typer.Argument(None, help="Remove only this problem's entries."),
          set_: Optional[List[str]] = SetOpt, cache_dir: Optional[Path] = CacheOpt):
    """Remove cache entries (all of them, or one problem's).

    Example: diffplan clean problems/unicycle.yaml
    """
    from .pipeline.cache import Cache

    if problem is None:
        cache = Cache(cache_dir)
        n = cache.clear()
        print(f"removed {n} entr{'y' if n == 1 else 'ies'} from {cache.root}", file=sys.stderr)
        return
    pipe = _pipeline(problem, set_, cache_dir, measure=False)
    n = pipe.clean()
    print(f"removed {n} entr{'y' if n == 1 else 'ies'} of {pipe.problem.name}", file=sys.stderr)


@app.command()
@_guard
def init(name: str = typer.Argument(..., help="Name of the new problem (file NAME.yaml)."),
         like: Optional[Path] = typer.Option(None, "--like", help="Start from this problem's settings."),
         output: Optional[Path] = typer.Option(None, "--output", "-o", help="Where to write it "
                                               "(default ./NAME.yaml)."),
         overwrite: bool = typer.Option(False, "--force", help="Overwrite an existing file.")):
    """Write a new, commented problem file (valid as written).

    Example: diffplan init my_robot --like problems/unicycle.yaml
    """
    from .problem.loader import load_problem, load_problem_text
    from .problem.writer import render_init

    base = load_problem(like) if like else None
    text = render_init(name, base)
    path = output or Path(f"{name}.yaml")
    if path.exists() and not overwrite:
        raise DiffplanError(f"{path} exists; use --force to overwrite it")
    if not path.parent.is_dir():
        raise DiffplanError(f"--output: the folder {path.parent} does not exist; create it first")
    load_problem_text(text, file=str(path), base_dir=path.parent)  # written files are always valid
    from .pipeline.fileio import replace_text

    replace_text(path, text)
    print(path)


# ----------------------------------------------------------------------- rendering
def _finish_stage(art, json_: bool) -> None:
    if json_:
        _emit(_artifact_doc(art))
    else:
        wall = art.manifest.get("wall_s")
        _stderr().print(f"{art.stage}: {art.key[:12]}" + (f"  ({wall:.1f} s)" if wall else ""))
        print(art.path)


def _finish_report(pipe, art, json_: bool) -> None:
    path = art.path / art.meta.get("path", "report.html")
    if json_:
        _emit({"report": str(path), "metrics": pipe.get("rollout").meta.get("metrics", {})})
    else:
        print(path)


def _print_metrics(metrics: dict) -> None:
    try:
        from .stages.report.render import summary_table
    except ImportError:  # pragma: no cover - report stage not installed
        return
    _stderr().print(summary_table(metrics))


def main() -> None:
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
