"""The pipeline's stages, in order: one `Stage` per stage, owning its upstream stages, the problem
sections it reads (its cache key material), how it runs and how its artifact is loaded.

`Pipeline` (runner.py) loops over `STAGES`; the cache's folders and the CLI take the names from
here. The stage modules are imported inside the functions, so that this module (and the keys it
makes) stays light.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from ..progress import log

if TYPE_CHECKING:  # pragma: no cover
    from ..problem.model import Problem
    from .cache import Artifact
    from .runner import Pipeline

__all__ = ["Stage", "STAGES"]


@dataclass(frozen=True)
class Stage:
    name: str
    upstream: tuple[str, ...]  # stages whose artifacts it reads (their keys chain into its own)
    sections: tuple[str, ...]  # exactly the problem sections it reads (its cache key material)
    resolved: Callable[["Problem"], dict[str, Any]]  # choices resolved from them, key material too
    run: Callable[["Pipeline", Path], dict[str, Any]]  # computes the artifact into out; its meta
    load: Callable[["Pipeline", "Artifact"], Any]  # what the stages downstream use of the artifact
    # upstream stages only some problems ask for (the report's robustness sweep: report.robustness)
    wants: Callable[["Problem"], tuple[str, ...]] = lambda problem: ()
    # the problem whose sections and choices it reads: the problem itself, or for the first leg's
    # stages of a `start` the start problem (None: the stage does not apply to this problem)
    of: Callable[["Problem"], "Problem | None"] = lambda problem: problem

    def upstream_of(self, problem: "Problem") -> tuple[str, ...]:
        """The stages whose artifacts it reads for this problem: `upstream`, then what it `wants`."""
        return self.upstream + self.wants(problem)


def _nothing(problem) -> dict[str, Any]:
    return {}


def _process(problem) -> dict[str, Any]:
    from ..stages.forward.processes import resolve_process

    return {"process": resolve_process(problem)}


def _bounds(problem) -> dict[str, Any]:
    """The controls' bounds, key material only where there are some (unbounded keys stay as they were)."""
    return {} if problem.bounds is None else {"bounds": problem.fingerprint("bounds")}


def _walls_at(problem) -> dict[str, Any]:
    """`train.walls: renormalize` renormalises the KDE at the obstacles too (since 2026-12-23): key
    material where there are obstacles to renormalise at (keys without them stay as they were)."""
    walls = {problem.train.walls, getattr(problem.train_init, "walls", None)}
    if not (problem.obstacles and "renormalize" in walls):
        return {}
    # since 2026-12-24 a box obstacle's kernel mass is exact (`Box.kernel_log_mass`), not a flat face
    exact = {"box_obstacle_mass": "exact"} if any(ob.kernel_mass_exact for ob in problem.obstacles) else {}
    return {"walls_at": "box and obstacles", **exact}


def _gaussian_mixture(problem) -> bool:
    """The target is a mixture of two or more Gaussian components, each with a density."""
    return problem.target.separate_modes() is not None


def _algorithm(problem) -> dict[str, Any]:
    from ..stages.train.registry import algorithm_of

    algo = algorithm_of(problem)
    # since 2026-12-25 the KDE's kernel on a mixture of Gaussians (the score targets', the `kde` law's,
    # the handover's) is whitened within the components the forward particles start at (`score.kde_groups`)
    groups = {"kde_groups": "mixture components"} if algo.name != "gramian" and _gaussian_mixture(problem) else {}
    if algo.name != "gramian" and problem.target.atoms():
        # since 2026-12-25 the score fit and the KDE fields of a target with Diracs leave out the tau = 0
        # snapshot (the Diracs themselves, no density: `score.first_snapshot`)
        groups["dirac_snapshot"] = "tau = 0 left out of the fit and its scale floor"
    return {"algorithm": algo.name, **(_bounds(problem) if algo.trains_bounded else {}),  # kl trains through them
            **_walls_at(problem), **groups}


def _algorithm_and_plot(problem) -> dict[str, Any]:
    from ..stages.train.registry import algorithm_of

    out = {"algorithm": algorithm_of(problem).name, **_bounds(problem), "plot": list(problem.plot_coords())}
    if problem.rollout.handover > 0:  # the blend's sums: float32 until 0.1.0's float64 pass
        out["handover_sums"] = "float32 screen, float64 blend"
        if problem.train.walls in ("renormalize", "domain") and (problem.domain.bounded or problem.obstacles):
            out["handover_walls"] = "renormalized"  # the field as train.walls says, since 2026-12-23
            if problem.train.walls == "renormalize" and any(ob.kernel_mass_exact for ob in problem.obstacles):
                out["handover_box_obstacle_mass"] = "exact"  # since 2026-12-24 (`Box.kernel_log_mass`)
    if any(not ob.smooth for ob in problem.obstacles):  # since 2026-12-24 the guard's shell
        out["guard_margin_box"] = 0.05  # at a box is 5% of its shortest side (1% before; a ball's: 1%)
    if problem.obstacles:  # since 2026-12-24 the guard's push out of its shell is damped where the inputs
        out["guard_push"] = "damped below 0.01 |G|_F^2 / m"  # barely move along n (was push / |G^T n|)
    if problem.obstacles and problem.rollout.grid != "uniform":  # since 2026-12-23 the guard's rate is
        out["guard_rate"] = "1 / (2 h_max)"  # 1 / (2 h) at the grid's largest step h, not at horizon / steps
    if problem.domain.bounded:  # an integrator's stage outside the box: the law at its projection
        out["outside_domain"] = "projected"
    return out


def _fixed_scheme(problem) -> bool:
    from ..solvers import INTEGRATORS

    scheme = INTEGRATORS.get(problem.rollout.integrator)
    return scheme is not None and scheme.pair is None


def _start_problem(problem) -> "Problem | None":
    return problem.start_problem


def _rollout_resolved(problem) -> dict[str, Any]:
    start = {} if problem.start is None else {  # the first leg's rollout options too (its own eps and grid)
        "start": problem.fingerprint("start"), "start_rollout": problem.start_problem.fingerprint("rollout"),
        # since 2026-12-23: the first leg's inputs within 2 x the 99th percentile at its forward
        # particles (`InputEnvelope`), no handover on it, its guard's rate from its largest step
        "first_leg": "input envelope 2 x q0.99, no handover, guard rate 1 / (2 h_max)"}
    # the time-resolved KL: the estimate that cannot go below zero (the paper's before 2026-12-22)
    # the end against the target: `target_miss` in the meta and its warning (since 2026-12-22; 2: the
    # stretch where the path strays is early, middle or late, 2026-12-23; 3: the end's variance ratio per
    # coordinate, named in the warning, 2026-12-24; 4: the advice names Algorithm 1 from the score network
    # for a score or kde law of a driftless system that needs brackets of depth 3 or more, 2026-12-24;
    # 5: a covariance miss names the entries of the end's covariance where its error lies, and the advice's
    # Algorithm 1 flags are built from AUTO_KL (the default lr no longer spelled out), 2026-12-24)
    marks: dict[str, str] = {}
    b = problem.bounds
    if b is not None and any(v == 0 for v in (*b.lower, *b.upper)):
        # since 2026-12-25: a request with the sign a one-sided bound rules out has an infinite load,
        # and the bounds' warning names it instead of a stretch
        marks["forbidden_sign"] = "infinite load, named"
    if not problem.noise.has_density:
        # since 2026-12-25 an early miss from the forward terminal law asks for a shorter horizon
        marks["early_miss"] = "shorter horizon"
    if problem.domain.bounded and problem.domain.periodic:
        # since 2026-12-25 the mean and covariance errors take each cloud around its own circular
        # mean (a start across the target's antipode was split by the target's window)
        marks["periodic_moments"] = "own window where both are concentrated"
    if problem.domain.bounded and len(problem.domain.periodic) == problem.d:
        # since 2026-12-25: a KDE none of whose coordinates is linear is normalised (its density was
        # e^kappa per coordinate too large: the kl metric, the handover's weight)
        marks["kde_torus"] = "normalised"
    if problem.target.atoms():
        # since 2026-12-25 a miss on a target with Diracs says how much of the end lies within
        # rollout.dirac_radius of each, and how far the median particle is
        marks["dirac_miss"] = "fractions and median distance named"
        from ..stages.train.registry import algorithm_of

        if algorithm_of(problem).name != "gramian":
            # since 2026-12-25 (later) the miss of a law that is not the LTI closed form names each Dirac
            # as a Gaussian of std dirac_radius / 2 and rollout.eps = 1e-3 (`diagnose._dirac_as_gaussian`)
            marks["dirac_learned"] = "a Gaussian of half the radius named; KDE fields from tau > 0"
    if problem.obstacles and _fixed_scheme(problem):
        # since 2026-12-25 a fixed step that enters an obstacle is retaken in 4, 16, 64 substeps for the
        # particles it put in (it was mirrored back and counted put back); `stage.retake_step`
        marks["obstacle_steps"] = "retaken in 4, 16, 64 substeps"
    if _gaussian_mixture(problem):
        # since 2026-12-25: the end's share and variances at each Gaussian component (`component_share`,
        # `component_variance`), and a miss gives them beside a fresh target sample's
        marks["mixture_split"] = "largest weighted density"
    return {**_algorithm_and_plot(problem), "kl_series": "mean of w - 1 - log w", "target_miss": 5, **start,
            **marks}


def _robustness_resolved(problem) -> dict[str, Any]:
    from ..stages.robustness.perturb import dynamics_parameters

    out = _algorithm_and_plot(problem)
    if problem.domain.bounded and problem.domain.periodic:
        out["periodic_moments"] = "own window where both are concentrated"  # as the rollout's
    if len(dynamics_parameters(problem)) < len(problem.parameters):
        # since 2026-12-25 a parameter that is not in the dynamics (an obstacle's radius) gets no series
        out["parameters_swept"] = list(dynamics_parameters(problem))
    if problem.obstacles:
        # since 2026-12-25 a perturbed step that enters an obstacle is retaken in 4, 16, 64 substeps, as
        # the rollout's (its process noise added after the retaken step); the sweep is always fixed-step
        out["obstacle_steps"] = "retaken in 4, 16, 64 substeps, then the noise"
    return out


def _check_resolved(problem) -> dict[str, Any]:
    # since 2026-12-24 a driftless system's default depth goes on, to 8, where only the singular set
    # lacks rank (a verdict of "not controllable" for g2 = (0, x1^2) in 2-D before); a depth the file
    # sets is kept. Since the same day (the same key) abs is shown as abs, and abs(f) = 0 as f = 0.
    # Whether the system is driftless is check's own finding, so the marker does not ask it
    out = {} if problem.check.depth else {"lie_depth": "driftless: extended where only the singular set lacks rank"}
    # since 2026-12-25 the dynamics are tested finite and real at the samples first (log(x) on a domain
    # with x < 0 read as a rank drop before)
    out["finite"] = "tested at the samples; fields with abs or sign named as not smooth"
    # since 2026-12-25 a box whose coordinates all wrap but at most one (a torus, a slab) has no edges
    # and corners, so the verdict no longer says it is not C^2 (the key moves for those problems only)
    dom = problem.domain
    if dom.bounded and problem.d - len(dom.periodic) <= 1:
        out["box_edges"] = "none: at most one coordinate has walls"
    return out


def _meta(pipe: "Pipeline", art: "Artifact") -> dict[str, Any]:
    return art.meta


def _run_check(pipe: "Pipeline", out: Path) -> dict[str, Any]:
    from ..stages.check.stage import run_check

    return run_check(pipe.problem, pipe.system)


def _run_forward(pipe: "Pipeline", out: Path) -> dict[str, Any]:
    from ..stages.forward.stage import run_forward

    return run_forward(pipe.problem, pipe.system, out, device=pipe.device)


def _load_forward(pipe: "Pipeline", art: "Artifact"):
    from ..stages.forward.stage import load_forward

    return load_forward(art.path, art.meta)


def _run_train(pipe: "Pipeline", out: Path) -> dict[str, Any]:
    from ..stages.train import run_train

    resume = None
    if pipe.resume:
        prev = pipe.cache.get("train", pipe.key("train"), allow_incomplete=True)
        resume = prev.path if prev is not None else None
        if resume is None:
            log("diffplan: --resume: no interrupted training for these settings; starting afresh")
    return run_train(pipe.problem, pipe.system, pipe.load("forward"), out, device=pipe.device, resume=resume,
                     warm=None if resume is not None else _cached_warm_start(pipe))


def _cached_warm_start(pipe: "Pipeline") -> "Artifact | None":
    """A `kl` law's warm start (train.init = score) as a cached `score` train artifact of the same
    settings and forward stage, or None: then the warm start is fitted, not repeated."""
    warm = pipe.problem.warm_start_problem()
    if warm is None:
        return None
    from .runner import Pipeline

    art = pipe.cache.get("train", Pipeline(warm, cache=pipe.cache).key("train"))
    return art if art is not None and art.meta.get("algorithm") == "score" else None


def _load_train(pipe: "Pipeline", art: "Artifact"):
    from ..stages.train import load_controller

    return load_controller(art.path, art.meta, pipe.problem, pipe.system, pipe.load("forward"),
                           device=pipe.device)


def _run_start_forward(pipe: "Pipeline", out: Path) -> dict[str, Any]:
    from ..stages.forward.stage import run_forward

    return run_forward(pipe.problem.start_problem, pipe.system, out, device=pipe.device)


def _run_start_train(pipe: "Pipeline", out: Path) -> dict[str, Any]:
    from ..stages.train import run_train

    return run_train(pipe.problem.start_problem, pipe.system, pipe.load("start_forward"), out, device=pipe.device)


def _load_start_train(pipe: "Pipeline", art: "Artifact"):
    from ..stages.train import load_controller

    return load_controller(art.path, art.meta, pipe.problem.start_problem, pipe.system, pipe.load("start_forward"),
                           device=pipe.device)


def _rollout_wants(problem) -> tuple[str, ...]:
    return ("start_forward", "start_train") if problem.start is not None else ()


def _run_rollout(pipe: "Pipeline", out: Path) -> dict[str, Any]:
    from ..stages.rollout.stage import StartLeg, run_rollout

    leg = None
    if pipe.problem.start is not None:
        leg = StartLeg(pipe.problem.start_problem, pipe.load("start_train"), pipe.load("start_forward"))
    return run_rollout(pipe.problem, pipe.system, pipe.load("train"), pipe.load("forward"), out,
                       device=pipe.device, start_leg=leg)


def _run_robustness(pipe: "Pipeline", out: Path) -> dict[str, Any]:
    from ..stages.robustness.stage import run_robustness

    return run_robustness(pipe.problem, pipe.system, pipe.load("train"), pipe.load("forward"), out,
                          device=pipe.device)


def _report_wants(problem) -> tuple[str, ...]:
    return ("robustness",) if problem.report.robustness else ()


def _load_rollout(pipe: "Pipeline", art: "Artifact"):
    from ..stages.rollout.stage import load_rollout

    return load_rollout(art.path, art.meta)


def _run_report(pipe: "Pipeline", out: Path) -> dict[str, Any]:
    from ..stages.report.stage import ReportInputs, build_report

    p = pipe.problem
    inputs = ReportInputs(
        check=pipe.load("check"),
        forward=pipe.load("forward"),
        train=pipe.get("train").meta,
        rollout=pipe.load("rollout"),
        robustness=pipe.get("robustness").meta if p.report.robustness else None,
        wall_times={s: pipe.get(s).manifest.get("wall_s") for s in pipe.needed("report") if s != "report"},
        cache_keys={s: pipe.key(s) for s in pipe.stages()},
        settings={name: p.fingerprint(name) for name, _ in p.sections},
    )
    return build_report(p, inputs, out, fmt=p.report.format)


_SYSTEM = ("states", "controls", "dynamics", "domain", "obstacles")

#: The stages in pipeline order; each has a folder of entries in the cache.
STAGES: dict[str, Stage] = {s.name: s for s in (
    Stage("check", (), _SYSTEM + ("horizon", "check"), _check_resolved, _run_check, _meta),
    Stage("forward", (), _SYSTEM + ("target", "noise", "horizon", "dt", "forward"), _process,
          _run_forward, _load_forward),
    Stage("train", ("forward",), _SYSTEM + ("target", "noise", "horizon", "dt", "train"), _algorithm,
          _run_train, _load_train),
    # the first leg of a `start` (docs/theory.md#start-distributions): the start problem's forward and law
    Stage("start_forward", (), _SYSTEM + ("target", "noise", "horizon", "dt", "forward"), _process,
          _run_start_forward, _load_forward, of=_start_problem),
    Stage("start_train", ("start_forward",), _SYSTEM + ("target", "noise", "horizon", "dt", "train"), _algorithm,
          _run_start_train, _load_start_train, of=_start_problem),
    Stage("rollout", ("forward", "train"), _SYSTEM + ("target", "noise", "horizon", "dt", "rollout"),
          _rollout_resolved, _run_rollout, _load_rollout, wants=_rollout_wants),
    Stage("robustness", ("forward", "train"),
          _SYSTEM + ("target", "noise", "horizon", "dt", "rollout", "robustness"), _robustness_resolved,
          _run_robustness, _meta),
    Stage("report", ("check", "forward", "train", "rollout"), ("report",), _nothing, _run_report, _meta,
          wants=_report_wants),
)}
