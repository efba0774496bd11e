"""What the report says, as plain data: problem facts, equations, metric rows, the template context.

No matplotlib and no Jinja2 here: `figures.py` draws, `render.py` writes text, `stage.py` runs both.
"""
from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from ...numerics.metrics import DISTANCES

if TYPE_CHECKING:  # annotations only
    from ...problem.model import Problem
    from .stage import ReportInputs

__all__ = ["forward_mixing", "train_fit", "rollout_checks", "robustness_summary",
    "format_value", "dynamics_equations", "problem_facts", "describe_target", "describe_noise", "METRIC_DOCS",
    "PAIRED_DOCS", "metric_rows", "plot_limits", "algorithm_label", "report_context",
]


def format_value(v: Any) -> str:
    """A value as the report prints it: 4 significant digits, "—" for None, lists joined by commas."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(format_value(x) for x in v)
    return str(v)


def dynamics_equations(problem) -> list[dict[str, str]]:
    """One {text, mathml} per state: dx/dt = g0(x) + G(x) u, as written after substitution."""
    import sympy

    us = [sympy.Symbol(c, real=True) for c in problem.controls]
    rows = []
    for k, s in enumerate(problem.states):
        rhs = problem.dynamics.drift[k] + sum((problem.dynamics.inputs[i][k] * us[i]
                                               for i in range(len(us))), sympy.Integer(0))
        rhs = sympy.simplify(rhs) if sympy.count_ops(rhs) < 60 else rhs
        label = f"d{sympy.pretty(sympy.Symbol(s, real=True), use_unicode=True)}/dt"
        # a placeholder of the label's width keeps multi-line right-hand sides aligned
        holder = "Q" * len(label)
        text = sympy.pretty(sympy.Eq(sympy.Symbol(holder), rhs, evaluate=False), use_unicode=True)
        text = text.replace(holder, label)
        lhs = sympy.mathml(sympy.Symbol(s, real=True), printer="presentation")
        mm = (f'<math display="block"><mrow><mover accent="true">{lhs}<mo>&#729;</mo></mover>'
              f'<mo>=</mo>{sympy.mathml(rhs, printer="presentation")}</mrow></math>')
        rows.append({"text": text, "mathml": mm})
    return rows


def _matrix_text(name: str, M) -> str:
    import sympy

    return sympy.pretty(sympy.Eq(sympy.Symbol(name), sympy.Matrix(M), evaluate=False), use_unicode=True)


def _vec(problem, v, dims=None) -> str:
    names = problem.states if dims is None else [problem.states[i] for i in dims]
    return "(" + ", ".join(f"{n}={format_value(float(x))}" for n, x in zip(names, v)) + ")"


def problem_facts(problem) -> dict[str, Any]:
    """The problem as short lines of text (domain, obstacles, target, noise, horizon)."""
    dom = problem.domain
    if dom.bounded:
        domain = ", ".join(f"{s} ∈ [{format_value(float(lo))}, {format_value(float(hi))}]"
                           + (" (periodic)" if i in dom.periodic else "")
                           for i, (s, lo, hi) in enumerate(zip(problem.states, dom.lower, dom.upper)))
    else:
        domain = f"R^{problem.d} (unbounded)"
    obstacles = [ob.describe(lambda v, dims: _vec(problem, v, dims), format_value) for ob in problem.obstacles]
    return {
        "name": problem.name, "description": problem.description, "states": list(problem.states),
        "controls": list(problem.controls),
        "bounds": problem.bounds.describe(problem.controls) if problem.bounds is not None else "",
        "parameters": ", ".join(f"{k} = {format_value(float(v))}" for k, v in problem.parameters),
        "domain": domain, "obstacles": obstacles, "target": describe_target(problem),
        "noise": describe_noise(problem), "horizon": format_value(float(problem.horizon)),
        "start": "" if problem.start is None else (
            problem.start.law.describe(format_value, lambda v: _vec(problem, v))
            + f"; first leg over {format_value(float(problem.start.horizon))} (to p_n), then the horizon to the "
              "target"),
        "dt": format_value(float(problem.dt)),
        "matrices": ([_matrix_text("A", problem.dynamics.A), _matrix_text("B", problem.dynamics.B)]
                     if problem.dynamics.is_lti else []),
    }


def describe_target(problem) -> str:
    """The target as one line of text (its kind describes itself)."""
    return problem.target.describe(format_value, lambda v: _vec(problem, v))


def describe_noise(problem) -> str:
    """The noise law p_n as one line of text (its kind describes itself)."""
    return problem.noise.describe(format_value, lambda v: _vec(problem, v))


METRIC_DOCS = {
    "energy_distance": "energy distance 2E|X-Y| - E|X-X'| - E|Y-Y'| to fresh target samples",
    "sliced_w2": "sliced Wasserstein-2 (seeded random projections)",
    "kl": "KDE estimate of KL(particles || target) (the paper's estimator)",
    "mean_error": "|mean - target mean|",
    "cov_error": "||Cov - target Cov||_F / ||target Cov||_F",
}


OTHER_DOCS = {  # metrics of a `start` (docs/theory.md#start-distributions)
    "first_leg_energy_distance": "energy distance of the first leg's end to fresh p_n samples",
    "first_leg_energy_distance_start": "energy distance of p_start to fresh p_n samples",
    "first_leg_energy_ratio": "the first leg's end against p_n: its energy distance over p_start's",
    "energy_ratio_noise": "the end's energy distance to the target over that of fresh p_n samples",
    "component_weight": "the weights of the target's Gaussian components (normalised)",
    "component_variance": "per Gaussian component, the variance of each coordinate of the end's points counted at it",
}


PAIRED_DOCS = {
    "in_target": "fraction inside the target set (95% ellipsoid / Dirac radius / box)",
    "dirac_fraction": "fraction within rollout.dirac_radius of each Dirac",
    "dirac_distance_median": "median distance to the nearest Dirac",
    "component_share": "share at each Gaussian component of the target (largest weighted density)",
}


def metric_rows(metrics: dict[str, Any]) -> tuple[list[dict], list[dict]]:
    """(rows with a baseline: value, start, ratio, doc; the other rows: value) for the tables."""
    paired = []
    for name, rname in DISTANCES.items():
        paired.append({"name": name, "doc": METRIC_DOCS[name], "value": format_value(metrics.get(name)),
                       "start": format_value(metrics.get(f"{name}_start")),
                       "ratio": format_value(metrics.get(rname))})
    for name in ("energy_distance", "sliced_w2", "kl"):
        paired.append({"name": f"{name}_plot", "doc": METRIC_DOCS[name] + ", plot coordinates only",
                       "value": format_value(metrics.get(f"{name}_plot")),
                       "start": format_value(metrics.get(f"{name}_start_plot")),
                       "ratio": format_value(metrics.get(f"{DISTANCES[name]}_plot"))})
    shown = {r["name"] for r in paired} | {f"{n}_start" for n in DISTANCES} | set(DISTANCES.values())
    shown |= {f"{n}_start_plot" for n in DISTANCES} | {f"{r}_plot" for r in DISTANCES.values()}
    for name, doc in PAIRED_DOCS.items():
        if name in metrics:
            paired.append({"name": name, "doc": doc, "value": format_value(metrics.get(name)),
                           "start": format_value(metrics.get(f"{name}_start")), "ratio": ""})
            shown |= {name, f"{name}_start"}
    other = [{"name": k, "value": format_value(v), "doc": OTHER_DOCS.get(k, "")}
             for k, v in metrics.items() if k not in shown]
    return paired, other


def plot_limits(problem, dims, clouds) -> tuple[tuple[float, float], tuple[float, float]]:
    """The domain box in the plot coordinates, or robust limits of the clouds when unbounded."""
    dom = problem.domain
    lims = []
    for k, j in enumerate(dims):
        if dom.bounded:
            lims.append((float(dom.lower[j]), float(dom.upper[j])))
            continue
        vals = np.concatenate([np.asarray(c)[:, j] for c in clouds if c is not None and len(c)])
        lo, hi = np.percentile(vals, [0.5, 99.5])
        pad = 0.08 * max(hi - lo, 1e-6)
        lims.append((float(lo - pad), float(hi + pad)))
    return lims[0], lims[1]


def algorithm_label(train: dict) -> str:
    """The train stage's algorithm, with the network it started from (train.init)."""
    algo = train.get("algorithm", "—")
    init = train.get("init")
    return f"{algo}, started from the {init['algorithm']} network" if isinstance(init, dict) else algo


def report_context(problem: Problem, inputs: ReportInputs, figs: list[dict[str, str]]) -> dict[str, Any]:
    """The template's variables: the problem, equations, check verdict, figures, metric tables, settings.

    Args:
        problem: the problem.
        inputs: the upstream artifacts' content.
        figs: the figures as `make_figures` lists them.

    Returns:
        The keyword arguments of `report.html.j2` / `report.md.j2`.
    """
    from ... import __version__

    metrics = inputs.rollout.metrics
    dist, other = metric_rows(metrics)
    check = None
    if inputs.check:
        try:
            from ..check.render import check_summary

            summary = check_summary(inputs.check)
        except Exception:  # a check result from another version: show what there is
            summary = str(inputs.check.get("verdict", ""))
        check = {"summary": summary, "status": (inputs.check.get("verdict") or {}).get("status", ""),
                 "json": json.dumps(inputs.check, indent=2, default=str)}
    train = inputs.train or {}
    rmeta = inputs.rollout.meta or {}
    fmeta = getattr(inputs.forward, "meta", None) or {}
    return {
        "version": __version__, "problem": problem_facts(problem), "equations": dynamics_equations(problem),
        "check": check, "figures": figs, "distance_rows": dist, "other_rows": other,
        "wall_times": [{"stage": k, "seconds": format_value(v)} for k, v in inputs.wall_times.items()],
        "cache_keys": [{"stage": k, "key": v} for k, v in inputs.cache_keys.items()],
        "settings": json.dumps(inputs.settings, indent=2, sort_keys=True, default=str),
        "rollout": {k: format_value(rmeta.get(k)) for k in ("start", "integrator", "grid", "steps", "rejected_steps",
                                                            "evaluations", "t_end", "dt_min", "dt_max", "rtol", "atol",
                                                            "max_step", "integrate_s", "particles") if k in rmeta},
        "algorithm": algorithm_label(train),
        "mixing": forward_mixing(fmeta.get("mixing"), float(problem.horizon)),
        "rollout_checks": rollout_checks(rmeta),
        "auto_options": [{"option": k, "value": format_value(v), "reason": why} for k, v, why in problem.resolved],
        "fit": train_fit(train),
        "robustness": robustness_summary(inputs.robustness),
    }


def robustness_summary(meta: dict[str, Any] | None) -> dict[str, Any] | None:
    """The robustness stage's table and verdicts for the page (None without the sweep)."""
    if not meta or not meta.get("rows"):
        return None
    from ..robustness.stage import COLUMNS, robustness_rows, series_line

    base = meta["baseline"]["energy_ratio"]
    rate = meta.get("recommended_rate")
    return {"rows": robustness_rows(meta), "columns": list(COLUMNS), "particles": meta.get("particles"),
            "tolerance": format_value(meta.get("tolerance")), "breaks": format_value(meta.get("breaks")),
            "lines": [series_line(s, base) for s in meta.get("series", [])],
            "rate": (f"Recommended control rate: {rate:g} Hz, the lowest tried within the tolerance." if rate else
                     "No control rate tried is within the tolerance: the law needs a faster loop than any tried.")}


def forward_mixing(mixing: dict[str, Any] | None, horizon: float) -> dict[str, str]:
    """Whether the forward law reached p_n by T, in words (docs/theory.md#does-the-forward-law-reach-p_n).

    Args:
        mixing: the forward meta's `mixing` (None for an artifact of an earlier version).
        horizon: the problem's T.

    Returns:
        {"status": "mixed" | "not_mixed" | "target_is_noise" | "unknown", "text": one or two sentences}.
    """
    from ..forward.mixing import mixing_warning, target_noise_warning

    if not mixing or mixing.get("mixed") is None:
        reason = (mixing or {}).get("reason") or "not measured (a forward artifact of an earlier version)"
        return {"status": "unknown", "text": f"Not measured: {reason}."}
    noise = target_noise_warning(mixing)
    if noise:
        return {"status": "target_is_noise", "text": noise.removeprefix("warning: forward: ").replace("\n  ", " ")}
    if mixing["mixed"]:
        return {"status": "mixed", "text": (
            f"p^f_T reached p_n: at T = {horizon:g} its energy distance to p_n is {mixing['ratio']:.2g} of "
            f"p_target's (threshold {mixing['threshold']:g}, every coordinate too).")}
    text = mixing_warning(mixing, horizon) or ""
    return {"status": "not_mixed", "text": text.removeprefix("warning: forward: ").replace("\n  ", " ")}


def train_fit(train: dict[str, Any]) -> dict[str, str]:
    """How well the learned law was fitted, in words (docs/theory.md#is-the-score-fit-good): the
    score network's held-out error against its KDE targets, or the kl loss's convergence.

    Args:
        train: the train meta (an earlier version's has neither `fit` nor `convergence`).

    Returns:
        {"status": "good" | "poor" | "unknown" | "none", "text": one or two sentences}; "none"
        for the laws with nothing fitted (gramian, kde).
    """
    from ..train.fit_quality import convergence_warning, score_fit_warning

    algo, settings = train.get("algorithm"), train.get("settings") or {}
    if algo in ("gramian", "kde"):
        return {"status": "none", "text": f"Nothing fitted: the {algo} law is computed, not learned."}
    # kl with train.init: score also has its warm start's fit, whose settings the meta does not keep
    fit, fit_settings, keys = train.get("fit"), settings, "train"
    if fit is None:  # the warm start's own options are the `train.score` block's
        fit, fit_settings, keys = (train.get("init") or {}).get("fit"), {}, "train.score"
    conv = train.get("convergence")
    texts, poor, known = [], False, False
    if fit and fit.get("verdict"):
        known = True
        warning = score_fit_warning(fit, fit_settings, keys=keys)
        poor |= warning is not None
        worst = fit.get("worst_band")
        texts.append(_one_line(warning) if warning else (
            f"The score network fits its KDE targets: held-out error {fit['held_out']['overall']:.2g} against "
            f"the targets' own noise of {fit['floor']['overall']:.2g}"
            + (f" (excess at most {fit['excess'][worst]:.2g} in any third of the forward time, threshold "
               f"{fit['threshold']:g})." if worst else ".")))
    if conv and conv.get("verdict"):
        known = True
        warning = convergence_warning(conv, settings)
        poor |= warning is not None
        texts.append(_one_line(warning) if warning else (
            f"The kl loss converged: the epochs from {conv['tail_from_epoch']} on (the last {conv['tail']:.0%} of "
            f"the learning-rate time) made {conv['tail_share']:.0%} of its improvement (threshold "
            f"{conv['still_falling']:.0%})."))
    if not known:
        reason = ((fit or {}).get("reason") or (conv or {}).get("reason")
                  or "not measured (a train artifact of an earlier version)")
        return {"status": "unknown", "text": f"Not measured: {reason}."}
    return {"status": "poor" if poor else "good", "text": " ".join(texts)}


def _one_line(warning: str) -> str:
    """A stderr warning as sentences of the report."""
    text = warning.removeprefix("warning: train: ").replace("\n  ", " ")
    return text[:1].upper() + text[1:]


def rollout_checks(rmeta: dict[str, Any]) -> list[dict[str, str]]:
    """The rollout's own diagnostics in words (docs/theory.md#rollout-diagnostics).

    Args:
        rmeta: the rollout meta (its `effort_steps` and `forward_cloud`; absent from an artifact of an
            earlier version).

    Returns:
        One {"name", "status": "ok" | "warning" | "unknown", "text"} per check: states, control effort,
        forward cloud.
    """
    from ..rollout.diagnose import effort_warning, forward_cloud_warning

    def plain(warning: str) -> str:
        return warning.removeprefix("warning: rollout: ").replace("\n  ", " ")

    eff, cloud = rmeta.get("effort_steps"), rmeta.get("forward_cloud")
    if not eff:
        old = {"status": "unknown", "text": "Not measured (a rollout artifact of an earlier version)."}
        return [{"name": name, **old} for name in ("States", "Control effort", "Forward cloud")]
    box = eff["explosion"]
    rows = [{"name": "States", "status": "ok", "text": (
        f"The farthest particle lay {box['max_excess']:.2g} spans outside the box of the start and target "
        f"clouds (a rollout beyond {box['spans']:g} stops with exit 4).")}]
    warning = effort_warning(eff)
    rows.append({"name": "Control effort", "status": "warning", "text": plain(warning)} if warning else {
        "name": "Control effort", "status": "ok", "text": (
            f"No jump: the largest step-to-step rise of max |u| is {eff['worst_ratio']:.3g} times the previous "
            f"step's and the run's median {eff['median_max_u']:.3g} (threshold {eff['threshold']:g}).")})
    warning = forward_cloud_warning(cloud)
    if warning:
        rows.append({"name": "Forward cloud", "status": "warning", "text": plain(warning)})
    elif not cloud or cloud.get("left") is None:
        rows.append({"name": "Forward cloud", "status": "unknown",
                     "text": f"Not measured: {(cloud or {}).get('reason', 'no forward stage')}."})
    else:
        where = "at every snapshot time" if cloud["judged"] == "path" else "at the end (the law fits densities)"
        rows.append({"name": "Forward cloud", "status": "ok", "text": (
            f"The particles stay in the forward cloud {where}: at most {cloud['fraction'][cloud['worst']]:.1%} "
            f"lie where p^f_(T-t) has almost no mass (threshold {cloud['threshold']:.0%}).")})
    rows.append(_target_check(rmeta, plain))
    if rmeta.get("bounds") is not None:
        rows.append(_bounds_check(rmeta, plain))
    if rmeta.get("split") is not None:
        rows.append(_first_leg_check(rmeta, plain))
    return rows


def _target_check(rmeta: dict[str, Any], plain) -> dict[str, str]:
    """The end against the target: a miss in words, or the figures that met the thresholds."""
    from ..rollout.diagnose import target_miss_warning

    miss = rmeta.get("target_miss")
    if not miss:
        return {"name": "Target", "status": "unknown", "text": "Not measured (a rollout artifact of an earlier version)."}
    warning = target_miss_warning(miss)
    if warning:
        return {"name": "Target", "status": "warning", "text": plain(warning)}
    metrics, th = rmeta.get("metrics") or {}, miss["thresholds"]
    figures = [f"energy ratio {metrics['energy_ratio']:.3g} (threshold {th['energy_ratio']:g})"]
    if metrics.get("cov_error") is not None:
        figures.append(f"covariance error {metrics['cov_error']:.3g} (threshold {th['cov_error']:g})")
    return {"name": "Target", "status": "ok", "text": "The end meets the target: " + ", ".join(figures) + "."}


FIRST_LEG_RATIO = 0.1  # the first leg's end against p_n: its energy distance over p_start's, at most this


def _first_leg_check(rmeta: dict[str, Any], plain) -> dict[str, str]:
    """A `start`'s row: did the first leg reach p_n (docs/theory.md#start-distributions)?"""
    from ..rollout.diagnose import forward_cloud_warning

    metrics = rmeta.get("metrics") or {}
    ratio = metrics.get("first_leg_energy_ratio")
    text = (f"At t = {rmeta['split']:.3g} the energy distance to p_n is {ratio:.3g} of p_start's (threshold "
            f"{FIRST_LEG_RATIO:g}).")
    put_back, every = metrics.get("obstacle_crossed_fraction_first_leg"), metrics.get("obstacle_crossed_fraction")
    if put_back is not None and every:  # where the put-backs happened, when there were some
        text += f" {put_back:.1%} of the particles were put back from an obstacle on this leg ({every:.1%} in all)."
    cloud = forward_cloud_warning(rmeta.get("start_cloud"))
    if ratio is not None and ratio > FIRST_LEG_RATIO:
        return {"name": "First leg", "status": "warning",
                "text": text + " The second leg starts away from p_n: raise start.horizon (the start's forward "
                               "stage says to what when its law has not mixed)."}
    if cloud:
        return {"name": "First leg", "status": "warning", "text": text + " " + plain(cloud)}
    return {"name": "First leg", "status": "ok", "text": text}


def _bounds_check(rmeta: dict[str, Any], plain) -> dict[str, str]:
    """The control bounds' row: how often they cut the law, and what that cost (docs/theory.md#bounded-controls)."""
    metrics, free = rmeta.get("metrics") or {}, rmeta.get("unbounded")
    cut = f"The bounds cut the law's request at {metrics.get('saturated_share', 0.0):.1%} of the particle evaluations; "
    if metrics.get("control_forbidden_share"):
        cut += (f"at {metrics['control_forbidden_share']:.1%} of them it asks for a sign the bounds rule out "
                "(a control bounded at 0 on one side). ")
    else:
        cut += f"it asks up to {metrics.get('control_load_q99') or 0.0:.3g} times them (99% of its inputs). "
    if rmeta.get("bounds_warning"):
        return {"name": "Control bounds", "status": "warning", "text": cut + plain(rmeta["bounds_warning"])}
    if free is None:
        return {"name": "Control bounds", "status": "ok",
                "text": cut + "The law was trained through the saturation (kl): there is no unbounded run to compare."}
    return {"name": "Control bounds", "status": "ok", "text": cut + (
        f"Energy ratio {metrics.get('energy_ratio', float('nan')):.3g} with them, {free['energy_ratio']:.3g} with "
        "the same law unbounded.")}
