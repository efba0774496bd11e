"""`auto` stage options, resolved from the problem when it is read (docs/problem-format.md#auto-options).

    stages, resolved = resolve_auto(stages, dynamics=..., target=..., horizon=..., dt=..., states=...)

Each rule turns an option whose value is `auto` into a number or a name, and says why, in one
line. The stages, the cache keys and `diffplan status` see the resolved value: writing the
value `auto` resolves to in the file changes no key. A rule reads only what defines the
problem (dynamics, target, horizon, dt) and the other options, never a stage's results, so
resolving is cheap and the same file always resolves the same way.

The rules (each constant is stated in the docs):

- `forward.substeps`, `forward.spacing`, `train.extra_queries`: where the law is fitted to KDE
  scores of the forward snapshots (`score`, `kde`, and `kl`'s warm start from `score`),
  `SCORE_SUBSTEPS` SDE steps per dt, snapshots refined towards t = 0 (`dense_start`) and
  `SCORE_EXTRA_QUERIES` extra target points per snapshot (`score` only); otherwise 1, `uniform`
  and 0, the defaults before `auto`. Measured on problems nobody tuned
  (docs/results.md#problems-nobody-tuned).
- `train.bandwidth_scale`: `SCORE_BANDWIDTH_SCALE` for `score` and `kl`'s warm start from it,
  else 1 (docs/results.md#the-kernels-width-2026-12-24).
- `train.walls`: `renormalize` for a law fitted to KDE scores on a domain with walls (at box
  obstacles too, whose kernel mass is exact: `BOX_WALLS_REASON`), but `domain` (the domain's walls
  only) for `score` and the warm start where an obstacle is not a box (`DOMAIN_WALLS_REASON`); else `none`.
- `forward.spacing: fine_start` and more `forward.substeps` for a target narrower than one dt of the
  forward noise: where the target's time scale tau = s2 / (2 lambda) (s2 its smallest variance,
  lambda as for `rollout.eps` at its centres) is below dt, a law fitted to KDE scores by `score` or
  `kde` gets its snapshots on the SDE's own steps near t = 0 and ceil(dt / tau) substeps (at least
  `SCORE_SUBSTEPS`, at most `MAX_SUBSTEPS`), so the first snapshot after the target comes within
  tau of it (`target_time_scale`), when it records at least `FINE_START_MIN_SNAPSHOTS` snapshots.
  Not for `kl`, whose loss compares its rollout with snapshots on the dt grid.
- `forward.snapshots`: `DEFAULT_SNAPSHOTS`, or horizon / dt * substeps + 1 when the forward
  simulation has fewer steps than that.
- `rollout.eps`: 0 for a target with a density. For a target with Dirac (singular) components
  at points x_k, the reverse law is singular at T, so the rollout stops at T - eps. The forward
  law that the rollout's end mirrors has spread about each Dirac, at small s,
  sqrt(2 s lambda) (its diffusion is sqrt(2) G(x_k), or sqrt(2) I, lambda the largest of 1 and
  the eigenvalues of G(x_k) G(x_k)^T). eps makes that spread `dirac_radius / DIRAC_SPREAD`:
  eps = dirac_radius^2 / (2 DIRAC_SPREAD^2 lambda), at most `MAX_EPS_FRACTION` of the horizon.
- `train.algorithm`: `gramian` for an LTI system on R^d with no obstacles; `kl` from the score
  network (`stage_options.AUTO_KL`) for a driftless system that needs Lie brackets of depth
  `KL_DEPTH` (3) or more (`bracket_depth`), where a law fitted to KDE scores steers weakly; else `score`.
- `rollout.handover`, `rollout.handover_bandwidth_scale`: `HANDOVER` and `HANDOVER_BANDWIDTH_SCALE`
  where obstacles are present, the law is `score` or `kl` and p_n has a density: behind an obstacle
  few forward particles go, and a network fitted to them knows little there; else 0 (off). A
  handover set by hand gets the narrower kernel too. `rollout.steps`: `HANDOVER_STEPS` x horizon / dt
  where the handover is on at obstacles, else 0 (horizon / dt). Measured on the problems with obstacles
  (docs/results.md#the-handover-by-default-at-obstacles-2026-12-25).
- `rollout.grid`: `dense_end` (steps refined towards T - eps) when eps > 0, else `uniform`:
  near a Dirac the field grows like 1/(T - t), which a uniform explicit grid does not resolve.
  With an adaptive integrator (dopri5), which chooses its own steps, `uniform` (unused).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import sympy

from ..solvers import INTEGRATORS
from ..stages.forward.processes import PROCESSES

__all__ = ["AUTO", "DEFAULT_PARTICLES", "DEFAULT_SNAPSHOTS", "DIRAC_SPREAD", "MAX_EPS_FRACTION", "SCORE_PARTICLES",
           "SCORE_SUBSTEPS", "SCORE_EXTRA_QUERIES", "SCORE_BANDWIDTH_SCALE", "Resolved", "resolve_auto",
           "dirac_eps", "gram_eigenvalue", "bracket_depth", "target_time_scale", "MAX_SUBSTEPS",
           "FINE_START_MIN_SNAPSHOTS", "HANDOVER", "HANDOVER_BANDWIDTH_SCALE", "HANDOVER_STEPS"]

AUTO = "auto"
DEFAULT_SNAPSHOTS = 50
DIRAC_SPREAD = 4.0  # the forward spread about a Dirac at s = eps is dirac_radius / DIRAC_SPREAD
MAX_EPS_FRACTION = 0.01  # eps is at most this share of the horizon
SCORE_SUBSTEPS = 4  # forward SDE steps per dt where the law is fitted to KDE scores
MAX_SUBSTEPS = 64  # the most SDE steps per dt the tight-target rule asks for (target_time_scale)
FINE_START_MIN_SNAPSHOTS = 20  # fewer snapshots spread down to one substep leave the rest of [0, T] too bare: a
# start's first leg on integrator2d (5 snapshots) ended at energy ratio 0.25 with fine_start, 0.094 without,
# and 0.028 with fine_start at 20 snapshots
SCORE_EXTRA_QUERIES = 2000  # score: points per snapshot drawn from p_n where the KDE score is a target too
SCORE_BANDWIDTH_SCALE = 0.75  # score: the targets' KDE bandwidth times this. With the 1 + h^2 deconvolution
# the narrower kernel's smaller bias wins over its noise: the untuned unicycle's covariance error over
# seeds 0-2 went from 0.31, 0.35, 0.38 to 0.072, 0.14, 0.16; Brockett's from 0.46, 0.30, 0.28 to 0.50,
# 0.36, 0.35 (docs/results.md#the-kernels-width-2026-12-24)
DEFAULT_PARTICLES = 2000  # forward particles of a law that is not fitted to KDE scores
SCORE_PARTICLES = 8000  # forward particles where the law is fitted to KDE scores (score, kde, kl from score):
# on the untuned unicycle 2000 left the end 1.9 times too wide in x and y (covariance error 0.37), 8000 met
# every target (docs/results.md#problems-nobody-tuned)

HANDOVER = 0.1  # rollout.handover where obstacles are present: the KDE field takes over where the forward
# density is below this times p_n's
HANDOVER_STEPS = 2  # rollout.steps where the handover is on at obstacles, times horizon / dt (the obstacle
# unicycle's tuned 400): on the plane around a box (seed 0) horizon / dt put 0.4% of the particles back from the
# box, twice that 0.05%. Four times was tried and not kept: the yard put 2.2% back there, 0 at twice
# (benchmarks/results/2026-12-25-handover-default.md)
HANDOVER_BANDWIDTH_SCALE = 0.35  # its kernel: train.bandwidth times this. On the obstacle unicycle with no
# tuning key (seed 0) the covariance error went 0.86 -> 0.47 with the handover at the fit's kernel (0.35% of
# the particles put back from a disc) and -> 0.32 with this one (none put back)
# (docs/results.md#the-handover-by-default-at-obstacles-2026-12-25)

DOMAIN_WALLS_REASON = ("with obstacles that are not all boxes, renormalised at the domain's walls only (`domain`): a "
                       "ball's kernel mass is a flat-face approximation, and with it the end was further off on "
                       "every ball problem measured (docs/results.md#the-kde-at-a-boxs-corners-2026-12-24)")
BOX_WALLS_REASON = ("at the obstacles too, every one a box, whose kernel mass is exact (one minus the product of the "
                    "marginal masses in its intervals; docs/results.md#the-kde-at-a-boxs-corners-2026-12-24)")

#: (option path, resolved value, reason) of each option that was `auto`
Resolved = tuple[str, Any, str]


def dirac_eps(atoms: Sequence[Sequence[float]], inputs: Sequence[Sequence[sympy.Expr]],
              states: Sequence[str], dirac_radius: float, horizon: float) -> tuple[float, float]:
    """The auto `rollout.eps` for Dirac components at `atoms`, and the lambda it used.

    Args:
        atoms: the Dirac points (state order).
        inputs: the input vector fields g_i (one tuple of d expressions per control).
        states: the state names (the symbols of the expressions).
        dirac_radius: `rollout.dirac_radius`.
        horizon: T.

    Returns:
        (eps, lambda): eps = dirac_radius^2 / (2 DIRAC_SPREAD^2 lambda), capped at
        MAX_EPS_FRACTION * T; lambda = max(1, largest eigenvalue of G G^T over the atoms).
    """
    lam = gram_eigenvalue(atoms, inputs, states)
    eps = dirac_radius ** 2 / (2.0 * DIRAC_SPREAD ** 2 * lam)
    return min(eps, MAX_EPS_FRACTION * horizon), lam


def gram_eigenvalue(points: Sequence[Sequence[float]], inputs: Sequence[Sequence[sympy.Expr]],
                    states: Sequence[str]) -> float:
    """max(1, the largest eigenvalue of G G^T over `points`): how fast the forward noise spreads there."""
    syms = [sympy.Symbol(s, real=True) for s in states]
    G = sympy.Matrix([list(g) for g in inputs]).T  # (d, m)
    fn = sympy.lambdify(syms, G, modules="numpy")
    lam = 1.0
    for x in points:
        with np.errstate(all="ignore"):  # numpy floats: 1/x at x = 0 is inf, not a ZeroDivisionError
            g = np.array(fn(*[np.float64(v) for v in x]), dtype=float).reshape(len(states), -1)
        if np.isfinite(g).all():
            lam = max(lam, float(np.linalg.eigvalsh(g @ g.T).max()))
    return lam


def target_time_scale(target: Any, inputs: Sequence[Sequence[sympy.Expr]], states: Sequence[str]) -> float | None:
    """tau = s2 / (2 lambda): the forward time in which the noise adds the target's smallest variance s2
    (`spread()`) at its centres, lambda = `gram_eigenvalue` there; None for a target with Dirac components
    (`rollout.eps` handles those) or no spread. Where tau < dt, a score fitted to snapshots a dt apart
    interpolates across a first gap in which the law's variance near the target grows by 1 + dt / tau
    or more (docs/theory.md#the-forward-processes)."""
    if target.atoms():
        return None
    s2, centres = target.spread()
    if not s2 > 0:
        return None
    return float(s2) / (2.0 * gram_eigenvalue(centres, inputs, states))


BRACKET_POINTS = 32  # random points of the domain where `bracket_depth` measures the rank
RANK_TOL = 1e-8  # its rank tolerance: check's default `check.tol`, with check's `point_rank`
MAX_BRACKET_DEPTH = 4


def bracket_depth(inputs: Sequence[Sequence[sympy.Expr]], states: Sequence[str], domain: Any = None,
                  max_depth: int = MAX_BRACKET_DEPTH, seed: int = 0) -> int | None:
    """The smallest depth k at which the input fields g_i and their Lie brackets up to depth k span
    R^d at 90% of `BRACKET_POINTS` random points of the domain (its box shrunk by 5% each side, or
    standard normal points on R^d): 1 when the g_i alone span it (fully actuated), 2 for the
    unicycle, 3 for a car with steering. None when depth `max_depth` does not reach it. The same
    count as `check`'s `full_rank_at_samples_depth`, from right-nested brackets [g_i, B]
    (`numerics.symbolic.lie_bracket`, with check's `point_rank`) evaluated with numpy (no torch, a
    few hundredths of a second for the shipped systems)."""
    from ..numerics.symbolic import lie_bracket
    from ..stages.check.lie import point_rank

    syms = [sympy.Symbol(s, real=True) for s in states]
    d = len(syms)
    gens = [sympy.Matrix(list(g)) for g in inputs]
    rng = np.random.default_rng(seed)
    if domain is not None and getattr(domain, "bounded", False):
        lo, hi = np.asarray(domain.lower, float), np.asarray(domain.upper, float)
        pts = lo + (hi - lo) * (0.05 + 0.9 * rng.random((BRACKET_POINTS, d)))
    else:
        pts = rng.standard_normal((BRACKET_POINTS, d))

    def values(f: sympy.Matrix) -> np.ndarray:
        fn = sympy.lambdify(syms, list(f), modules="numpy")
        with np.errstate(all="ignore"):
            return np.array([np.broadcast_to(np.asarray(fn(*x), dtype=float), (d,)) for x in pts])

    cols: list[np.ndarray] = []
    level = gens
    for depth in range(1, max_depth + 1):
        cols += [values(f) for f in level]
        V = np.stack(cols, 2)  # (points, d, fields)
        finite = np.isfinite(V).all((1, 2))
        if not finite.any():
            return None
        if (point_rank(V[finite], RANK_TOL) >= d).mean() >= 0.9:
            return depth
        brackets = (lie_bracket(g, f, syms) for g in gens for f in level)  # [g, f]
        level = [b for b in brackets if any(e != 0 for e in b)]
        if not level:
            return None
    return None


def resolve_auto(stages: Mapping[str, Any], train_init: Any, *, dynamics: Any, target: Any, horizon: float,
                 dt: float, states: Sequence[str], closed_form: bool, walls: bool = False, obstacles: Sequence = (),
                 depth=None, noise_density: bool = True, no_handover: str = "",
                 auto_kl: Sequence[tuple[str, Any]] = ()) -> tuple[dict[str, Any], Any, tuple[Resolved, ...]]:
    """Every `auto` option of the stage options, resolved.

    Args:
        stages: the stage options by section (`forward`, `rollout`, ...), as read.
        train_init: the warm start's `TrainOptions` (train.init = score), or None.
        dynamics: the problem's `Dynamics` (its input fields).
        target: the target spec (its `atoms()`).
        horizon: T.
        dt: the base step.
        states: the state names.
        closed_form: the LTI closed form applies (for `train.algorithm: auto`).
        walls: the domain has walls the forward process reflects at (a box with a coordinate that
            does not wrap around), for `train.walls: auto`.
        obstacles: the problem's obstacle shapes, for `train.walls: auto` (`domain` for a score fit
            unless every one's kernel mass is exact, `Shape.kernel_mass_exact`: boxes).
        noise_density: p_n has a density (not `noise: forward`), for `rollout.handover: auto`, which
            compares the forward density with it.
        no_handover: why `rollout.handover: auto` is 0 whatever the problem (a start's first leg), or "".
        depth: a callable giving the bracket depth of a driftless system (None with a drift), for
            `train.algorithm: auto` (kl from the score network at `KL_DEPTH` or more); None: not asked.
        auto_kl: (option, value) of each of Algorithm 1's settings the reader set because auto
            picked it (`stage_options.AUTO_KL`), listed as resolved.

    Returns:
        The stage options and the warm start's with no `auto` left, and (path, value, reason)
        for each one resolved.
    """
    from ..stages.train.registry import ALGORITHMS, resolve_algorithm  # torch-free

    out = dict(stages)
    resolved: list[Resolved] = []
    # an obstacle whose kernel mass is a flat-face approximation (a ball): score fits renormalise at the walls alone
    inexact = any(not ob.kernel_mass_exact for ob in obstacles)

    def put(section: str, name: str, value: Any, reason: str) -> None:
        out[section] = dataclasses.replace(out[section], **{name: value})
        resolved.append((f"{section}.{name}", value, reason))

    algo = ALGORITHMS[resolve_algorithm(out["train"].algorithm, closed_form, depth)]
    warm = train_init is not None
    fitted = algo.score_targets or warm
    why = (f"train.algorithm {algo.name}" + (" (warm start from score)" if warm else "")
           + (": its law is fitted to KDE scores of the forward snapshots" if fitted
              else ": no KDE score targets"))
    fwd = out["forward"]
    if fwd.particles == AUTO:
        put("forward", "particles", SCORE_PARTICLES if fitted else DEFAULT_PARTICLES,
            f"{why}" + (", whose scores near the target a KDE of few particles smooths most" if fitted else ""))
    # a target narrower than one dt of the forward noise: the snapshots near t = 0 on the SDE's own steps
    tau = target_time_scale(target, dynamics.inputs, states) if fitted and algo.name != "kl" else None
    snapshots = DEFAULT_SNAPSHOTS if fwd.snapshots == AUTO else fwd.snapshots
    tight = tau is not None and tau < dt and snapshots >= FINE_START_MIN_SNAPSHOTS
    tight_why = (f"; the target's time scale tau = s2 / (2 lambda) = {tau:.3g} is below dt = {dt:g}" if tight else "")
    if fwd.substeps == AUTO:
        if tight and fwd.spacing in (AUTO, "fine_start"):  # the substeps serve snapshots placed on them
            sub = int(min(MAX_SUBSTEPS, max(SCORE_SUBSTEPS, math.ceil(dt / tau - 1e-9))))
            put("forward", "substeps", sub, f"{why}{tight_why}: ceil(dt / tau) steps per dt (at least "
                                            f"{SCORE_SUBSTEPS}, at most {MAX_SUBSTEPS}), a substep within tau")
        else:
            put("forward", "substeps", SCORE_SUBSTEPS if fitted else 1,
                f"{why}" + (", which a finer forward simulation sharpens" if fitted else ""))
    if fwd.spacing == AUTO:
        if tight:
            put("forward", "spacing", "fine_start", f"{why}{tight_why}: snapshots refined towards t = 0 down to "
                                                   "one substep, not one dt")
        else:
            put("forward", "spacing", "dense_start" if fitted else "uniform",
                f"{why}" + (", most of whose change is near t = 0" if fitted else ""))
    if out["train"].extra_queries == AUTO:
        put("train", "extra_queries", SCORE_EXTRA_QUERIES if algo.name == "score" else 0,
            f"train.algorithm {algo.name}" + (": targets where few forward particles go, too"
                                              if algo.name == "score" else ": not a score fit"))
    if out["train"].bandwidth_scale == AUTO:
        put("train", "bandwidth_scale", SCORE_BANDWIDTH_SCALE if algo.name == "score" else 1.0,
            f"train.algorithm {algo.name}" + (": a narrower kernel for the score targets, less smoothing bias "
                                              "(the 1 + h^2 deconvolution corrects the rest)" if algo.name == "score"
                                              else ": the KDE's own bandwidth"))
    if warm and train_init.bandwidth_scale == AUTO:
        train_init = dataclasses.replace(train_init, bandwidth_scale=SCORE_BANDWIDTH_SCALE)
        resolved.append(("train.init.bandwidth_scale", SCORE_BANDWIDTH_SCALE, "the warm start is a score fit"))
    if out["train"].walls == AUTO:
        fit = algo.score_targets and walls
        domain_only = fit and inexact and algo.name == "score"
        put("train", "walls", "domain" if domain_only else "renormalize" if fit else "none",
            (f"train.algorithm {algo.name} on a bounded domain: its KDE scores near a wall miss the kernel's mass "
             "outside it" + (f"; {DOMAIN_WALLS_REASON}" if domain_only
                             else f"; {BOX_WALLS_REASON}" if obstacles else "")) if fit
            else ("no walls" if not walls else f"train.algorithm {algo.name}: no KDE scores"))
    if warm and train_init.walls == AUTO:
        init_walls = ("domain" if inexact else "renormalize") if walls else "none"
        train_init = dataclasses.replace(train_init, walls=init_walls)
        resolved.append(("train.init.walls", train_init.walls, "the warm start is a score fit"
                         + ((f" on a bounded domain; {DOMAIN_WALLS_REASON}" if init_walls == "domain"
                             else " on a bounded domain")
                            if walls else ", no walls")))
    if warm and train_init.extra_queries == AUTO:
        train_init = dataclasses.replace(train_init, extra_queries=SCORE_EXTRA_QUERIES)
        resolved.append(("train.init.extra_queries", SCORE_EXTRA_QUERIES, "the warm start is a score fit"))
    fwd = out["forward"]
    if fwd.snapshots == AUTO:
        steps = max(1, int(round(horizon / dt))) * fwd.substeps
        if steps + 1 >= DEFAULT_SNAPSHOTS:
            put("forward", "snapshots", DEFAULT_SNAPSHOTS, f"the default {DEFAULT_SNAPSHOTS}")
        else:
            put("forward", "snapshots", steps + 1,
                f"every step: horizon / dt * substeps = {steps} steps, fewer than the default "
                f"{DEFAULT_SNAPSHOTS}")
    ro = out["rollout"]
    if ro.eps == AUTO:
        atoms = target.atoms()
        if not atoms:
            put("rollout", "eps", 0.0, "the target has a density: the rollout runs to T")
        else:
            eps, lam = dirac_eps(atoms, dynamics.inputs, states, ro.dirac_radius, horizon)
            capped = " (capped at 1% of the horizon)" if eps >= MAX_EPS_FRACTION * horizon else ""
            put("rollout", "eps", _two_digits(eps),
                f"{len(atoms)} Dirac component(s): the forward spread sqrt(2 eps lambda) about them "
                f"(lambda = {lam:.3g}) is dirac_radius / {DIRAC_SPREAD:g} = {ro.dirac_radius / DIRAC_SPREAD:.3g}"
                f"{capped}")
        ro = out["rollout"]
    if ro.grid == AUTO:
        if INTEGRATORS[ro.integrator].pair is not None:
            put("rollout", "grid", "uniform", f"rollout.integrator = {ro.integrator} chooses its own steps: "
                                              "the grid is unused")
        elif ro.eps > 0:
            put("rollout", "grid", "dense_end", f"eps = {ro.eps:g} > 0: steps refined towards T - eps, where "
                                                "the field of a Dirac target grows like 1 / (T - t)")
        else:
            put("rollout", "grid", "uniform", "eps = 0: the field stays bounded up to T")
    if ro.handover == AUTO:
        if not obstacles:
            put("rollout", "handover", 0.0, "no obstacles")
        elif no_handover:
            put("rollout", "handover", 0.0, no_handover)
        elif not algo.handover:
            put("rollout", "handover", 0.0, f"train.algorithm {algo.name}: no learned law to hand over from")
        elif not noise_density:
            put("rollout", "handover", 0.0, "noise: forward has no density p_n to compare the forward density with")
        else:
            put("rollout", "handover", HANDOVER,
                f"obstacles, and a train.algorithm {algo.name} network, which knows little where few forward "
                f"particles go (behind them): there the law hands over to the KDE field")
        ro = out["rollout"]
    if ro.steps == AUTO:
        if ro.handover > 0 and obstacles:
            put("rollout", "steps", HANDOVER_STEPS * max(1, int(round(horizon / dt))),
                f"the handover at obstacles: its KDE field turns faster than the network's, so {HANDOVER_STEPS} x "
                "horizon / dt steps (and the obstacle guard's rate with them) keep the particles out")
        else:
            put("rollout", "steps", 0, "horizon / dt")
        ro = out["rollout"]
    if ro.handover_bandwidth_scale == AUTO:
        if ro.handover > 0:
            put("rollout", "handover_bandwidth_scale", HANDOVER_BANDWIDTH_SCALE,
                "the handover's KDE field: with the fit's kernel more particles were put back from the "
                "obstacles (measured)")
        else:
            put("rollout", "handover_bandwidth_scale", 0.0, "no handover: unused")
        ro = out["rollout"]
    # last, so that the rules above read `auto` where they ask which algorithm was chosen; in place,
    # so that writing the chosen value in the file changes no key
    if out["train"].algorithm == AUTO:
        if algo.name == "kl":
            k = depth() if callable(depth) else depth
            put("train", "algorithm", algo.name,
                f"a driftless system whose input fields span every direction only with Lie brackets of depth {k} "
                f"(3 or more), which a law fitted to KDE scores steers weakly: Algorithm 1 from Algorithm 2's "
                f"network, its loss on the rollout itself")
            why_kl = {"init": "auto picked kl: it starts from the score network (fitted with the options above "
                              "the kl block)",
                      "epochs": "auto picked kl: a short fine-tune of the score network (the top-level epochs are "
                                "the score fit's)",
                      "loss": "auto picked kl: the energy distance, far better than the KDE-KL from a warm start"}
            for name, value in auto_kl:
                resolved.append((f"train.kl.{name}", value, why_kl[name]))
        else:
            put("train", "algorithm", algo.name,
                "an LTI system on R^d with no obstacles: the closed form" if algo.name == "gramian"
                else "not an LTI system on R^d with no obstacles: Algorithm 2")
    process = algo.forward_process(out["train"].init)
    # gramian's lti process is no value a file can write: it stays auto (and its key as it was)
    if out["forward"].process == AUTO and PROCESSES.get(process):
        put("forward", "process", process,
            f"the process train.algorithm {algo.name} reverses"
            + (" (its warm start from score)" if algo.warm_start and out["train"].init == "score" else ""))
    return out, train_init, tuple(resolved)


def _two_digits(x: float) -> float:
    """x rounded down to two significant digits, so the value reads as a setting."""
    if x <= 0:
        return 0.0
    step = 10.0 ** (math.floor(math.log10(x)) - 1)
    return float(f"{math.floor(x / step + 1e-9) * step:.2g}")
