"""Stage `report`: figures (matplotlib, Agg) and an HTML or Markdown page (Jinja2, `templates/`).

    meta = build_report(problem, ReportInputs(...), out, fmt="html")   # meta["path"] = "report.html"

The page is self-contained and works offline: inline CSS, the dynamics as
MathML (rendered natively by browsers; no MathJax) with a plain-text twin, and
the figures as PNG files beside it. Every figure is readable on its own:
title, axis labels with state names, legend. `summary_table(metrics)` is the
short terminal version of the metrics table.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...numerics.metrics import DISTANCES
from ...pipeline.fileio import save_figure, write_json, write_text
from ...resources import template_loader

if TYPE_CHECKING:  # annotations only
    from ...problem.model import Problem

__all__ = [
    "MAX_POINTS", "ReportInputs", "dynamics_equations", "problem_facts", "describe_target", "describe_noise",
    "METRIC_DOCS", "PAIRED_DOCS", "metric_rows", "plot_limits", "draw_scene", "figure_snapshots",
    "figure_terminal", "figure_marginals", "figure_kl", "figure_moments", "figure_loss",
    "figure_trajectories", "make_figures", "algorithm_label", "build_report", "summary_table",
]

# Scatter plots draw at most this many points per cloud (seeded subsample).
MAX_POINTS = 1500
C_CONTROLLED, C_FORWARD, C_TARGET, C_START = "tab:blue", "tab:orange", "0.55", "tab:red"


@dataclass
class ReportInputs:
    """Everything the report shows, from the upstream stages (None where a stage is absent)."""

    rollout: Any  # rollout.RolloutData
    check: dict | None = None  # check.run_check result
    forward: Any = None  # forward.ForwardData
    train: dict | None = None  # the train stage's meta ("history", "algorithm", "wall_s")
    wall_times: dict[str, float | None] = field(default_factory=dict)
    cache_keys: dict[str, str] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)  # {section: problem.fingerprint(section)}


# ------------------------------------------------------------------ text pieces
def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.4g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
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
    return "(" + ", ".join(f"{n}={_fmt(float(x))}" for n, x in zip(names, v)) + ")"


def problem_facts(problem) -> dict[str, Any]:
    """The problem as short lines of text (domain, obstacles, target, noise, horizon)."""
    dom = problem.domain
    if dom.bounded:
        domain = ", ".join(f"{s} ∈ [{_fmt(float(lo))}, {_fmt(float(hi))}]" + (" (periodic)" if i in dom.periodic else "")
                           for i, (s, lo, hi) in enumerate(zip(problem.states, dom.lower, dom.upper)))
    else:
        domain = f"R^{problem.d} (unbounded)"
    obstacles = [ob.describe(lambda v, dims: _vec(problem, v, dims), _fmt) for ob in problem.obstacles]
    return {
        "name": problem.name, "description": problem.description, "states": list(problem.states),
        "controls": list(problem.controls),
        "parameters": ", ".join(f"{k} = {_fmt(float(v))}" for k, v in problem.parameters),
        "domain": domain, "obstacles": obstacles, "target": describe_target(problem),
        "noise": describe_noise(problem), "horizon": _fmt(float(problem.horizon)), "dt": _fmt(float(problem.dt)),
        "matrices": ([_matrix_text("A", problem.dynamics.A), _matrix_text("B", problem.dynamics.B)]
                     if problem.dynamics.is_lti else []),
    }


def describe_target(problem) -> str:
    return problem.target.describe(_fmt, lambda v: _vec(problem, v))


def describe_noise(problem) -> str:
    return problem.noise.describe(_fmt, lambda v: _vec(problem, v))


METRIC_DOCS = {
    "energy_distance": "energy distance 2E|X-Y| - E|X-X'| - E|Y-Y'| to fresh target samples",
    "sliced_w2": "sliced Wasserstein-2 (seeded random projections)",
    "kl": "KDE estimate of KL(particles || target) (the paper's estimator)",
    "mean_error": "|mean - target mean|",
    "cov_error": "||Cov - target Cov||_F / ||target Cov||_F",
}


PAIRED_DOCS = {
    "in_target": "fraction inside the target set (95% ellipsoid / Dirac radius / box)",
    "dirac_fraction": "fraction within rollout.dirac_radius of each Dirac",
    "dirac_distance_median": "median distance to the nearest Dirac",
}


def metric_rows(metrics: dict[str, Any]) -> tuple[list[dict], list[dict]]:
    """(rows with a baseline: value, start, ratio, doc; the other rows: value) for the tables."""
    paired = []
    for name, rname in DISTANCES.items():
        paired.append({"name": name, "doc": METRIC_DOCS[name], "value": _fmt(metrics.get(name)),
                       "start": _fmt(metrics.get(f"{name}_start")), "ratio": _fmt(metrics.get(rname))})
    for name in ("energy_distance", "sliced_w2", "kl"):
        paired.append({"name": f"{name}_plot", "doc": METRIC_DOCS[name] + ", plot coordinates only",
                       "value": _fmt(metrics.get(f"{name}_plot")),
                       "start": _fmt(metrics.get(f"{name}_start_plot")),
                       "ratio": _fmt(metrics.get(f"{DISTANCES[name]}_plot"))})
    shown = {r["name"] for r in paired} | {f"{n}_start" for n in DISTANCES} | set(DISTANCES.values())
    shown |= {f"{n}_start_plot" for n in DISTANCES} | {f"{r}_plot" for r in DISTANCES.values()}
    for name, doc in PAIRED_DOCS.items():
        if name in metrics:
            paired.append({"name": name, "doc": doc, "value": _fmt(metrics.get(name)),
                           "start": _fmt(metrics.get(f"{name}_start")), "ratio": ""})
            shown |= {name, f"{name}_start"}
    other = [{"name": k, "value": _fmt(v)} for k, v in metrics.items() if k not in shown]
    return paired, other


# ------------------------------------------------------------------ figures
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _sub(x: np.ndarray, n: int = MAX_POINTS, seed: int = 0) -> np.ndarray:
    if len(x) <= n:
        return x
    return x[np.random.default_rng(seed).choice(len(x), n, replace=False)]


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


def draw_scene(ax, problem, dims, *, legend: bool = False) -> None:
    """Obstacles (grey, their projection where they involve other coordinates) and the target outline."""
    from matplotlib.patches import Ellipse, Rectangle

    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    a, b = dims
    for k, ob in enumerate(problem.obstacles):
        style = dict(facecolor="0.25", edgecolor="0.1", alpha=0.55, zorder=3,
                     label="obstacle" if k == 0 else None)
        ob.draw(ax, a, b, style, ((x0, x1), (y0, y1)))
    tstyle = dict(fill=False, edgecolor="tab:green", linewidth=1.8, zorder=4)
    comps, box = problem.target.outline()
    for k, (mean, cov) in enumerate(comps):
        m = np.array(mean)[[a, b]]
        c = np.array(cov)[np.ix_([a, b], [a, b])]
        if not np.any(c):
            ax.plot(*m, marker="*", markersize=15, markerfacecolor="none", markeredgecolor="tab:green",
                    markeredgewidth=1.8, zorder=5,
                    linestyle="none", label="target (Dirac)" if k == 0 else None)
        else:
            ev, vec = np.linalg.eigh(c)
            ang = math.degrees(math.atan2(vec[1, -1], vec[0, -1]))
            w, h = 4 * np.sqrt(np.maximum(ev[::-1], 0))  # 2 sigma each side
            ax.add_patch(Ellipse(m, w, h, angle=ang, label="target 2σ" if k == 0 else None, **tstyle))
    if box is not None:
        lo, hi = np.array(box[0])[[a, b]], np.array(box[1])[[a, b]]
        ax.add_patch(Rectangle(lo, *(hi - lo), label="target box", **tstyle))
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    if legend:
        ax.legend(loc="best", fontsize=7, framealpha=0.8)


def _axes_setup(ax, problem, dims, lims, title: str) -> None:
    ax.set_xlim(*lims[0])
    ax.set_ylim(*lims[1])
    ax.set_xlabel(problem.states[dims[0]])
    ax.set_ylabel(problem.states[dims[1]])
    ax.set_title(title, fontsize=9)
    ax.set_aspect("auto")


def figure_snapshots(problem, dims, times, clouds, path: Path, *, forward=None, panels: int = 6) -> Path:
    """A strip of particle snapshots (reverse, controlled time t) over the scene; the forward
    process's snapshots at T - t in a second row when given (forward = (times, particles))."""
    plt = _plt()
    S = len(times)
    pick = np.unique(np.round(np.linspace(0, S - 1, min(panels, S))).astype(int))
    rows = 2 if forward is not None else 1
    fig, axes = plt.subplots(rows, len(pick), figsize=(2.6 * len(pick), 2.6 * rows + 0.5), squeeze=False)
    lim_clouds = [clouds[0], clouds[-1]] + ([forward[1][0]] if forward is not None else [])
    lims = plot_limits(problem, dims, lim_clouds)
    T = float(problem.horizon)
    for col, j in enumerate(pick):
        ax = axes[0, col]
        _axes_setup(ax, problem, dims, lims, f"controlled, t = {times[j]:.3g}")
        pts = _sub(np.asarray(clouds[j]))
        ax.scatter(pts[:, dims[0]], pts[:, dims[1]], s=2, alpha=0.5, color=C_CONTROLLED, zorder=2,
                   label="particles", rasterized=True)
        draw_scene(ax, problem, dims, legend=(col == 0))
        if forward is not None:
            ftimes, fparts = forward
            i = int(np.argmin(np.abs(np.asarray(ftimes) - (T - times[j]))))
            ax = axes[1, col]
            _axes_setup(ax, problem, dims, lims, f"forward, s = T - t = {float(ftimes[i]):.3g}")
            pts = _sub(np.asarray(fparts[i]))
            ax.scatter(pts[:, dims[0]], pts[:, dims[1]], s=2, alpha=0.5, color=C_FORWARD, zorder=2,
                       label="forward particles", rasterized=True)
            draw_scene(ax, problem, dims, legend=(col == 0))
    fig.suptitle(f"{problem.name}: reverse (controlled) particles"
                 + (" above, forward diffusion at the matching time below" if forward is not None else ""),
                 fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def figure_terminal(problem, dims, terminal, target, start, path: Path) -> Path:
    """Terminal particles against fresh target samples (and the start, faint), plot coordinates."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 4.8))
    lims = plot_limits(problem, dims, [terminal, target, start])
    _axes_setup(ax, problem, dims, lims, f"{problem.name}: particles at the end vs target samples")
    for cloud, color, label, s, alpha in ((start, C_START, "start (t = 0)", 2, 0.15),
                                          (target, C_TARGET, "target samples", 3, 0.5),
                                          (terminal, C_CONTROLLED, "particles at T", 3, 0.6)):
        pts = _sub(np.asarray(cloud))
        ax.scatter(pts[:, dims[0]], pts[:, dims[1]], s=s, alpha=alpha, color=color, label=label, zorder=2,
                   rasterized=True)
    draw_scene(ax, problem, dims, legend=True)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def _state_panels(plt, d: int):
    """A figure with one panel per state, 3 to a row (unused panels hidden): (fig, [ax] * d)."""
    cols = min(d, 3)
    rows = math.ceil(d / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.3 * cols, 2.6 * rows), squeeze=False)
    flat = list(axes.ravel())
    for ax in flat[d:]:
        ax.axis("off")
    return fig, flat[:d]


def figure_marginals(problem, terminal, target, start, path: Path) -> Path:
    """One histogram per state: end vs target vs start."""
    plt = _plt()
    d = terminal.shape[1]
    fig, panels = _state_panels(plt, d)
    for j, ax in enumerate(panels):
        allv = np.concatenate([terminal[:, j], target[:, j], start[:, j]])
        lo, hi = np.percentile(allv, [0.5, 99.5])
        bins = np.linspace(lo, hi + 1e-9, 50)
        ax.hist(start[:, j], bins=bins, density=True, histtype="step", color=C_START, label="start")
        ax.hist(target[:, j], bins=bins, density=True, alpha=0.45, color=C_TARGET, label="target")
        ax.hist(terminal[:, j], bins=bins, density=True, histtype="step", linewidth=1.6, color=C_CONTROLLED,
                label="end")
        ax.set_xlabel(problem.states[j])
        ax.set_ylabel("density")
        if j == 0:
            ax.legend(fontsize=7)
    fig.suptitle(f"{problem.name}: marginals of each state at the end", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def figure_kl(series: dict, path: Path) -> Path | None:
    """KL(p^c_t || p^f_{T-t}) over controlled time t."""
    t, kl = series.get("t"), series.get("kl")
    if not t or not kl or all(v is None for v in kl):
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    tt = np.array([a for a, v in zip(t, kl) if v is not None])
    kk = np.array([v for v in kl if v is not None])
    ax.plot(tt, kk, marker="o", color=C_CONTROLLED, label=r"KDE $\mathrm{KL}(p^c_t \,\|\, p^f_{T-t})$")
    ax.axhline(0.0, color="0.6", linewidth=0.8)
    if kk.max() > 10:  # linear below 1 nat, logarithmic above: a late blow-up keeps the rest visible
        ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel("controlled time t")
    ax.set_ylabel("KL estimate (nats)")
    ax.set_title("How closely the controlled density tracks the reversed forward one", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def figure_moments(problem, series: dict, path: Path) -> Path | None:
    """Mean +- one standard deviation of each state over t: controlled vs forward at T - t."""
    if not series.get("t") or not series.get("mean"):
        return None
    plt = _plt()
    t = np.array(series["t"])
    mu, cov = np.array(series["mean"]), np.array(series["cov"])
    fmu = np.array(series["forward_mean"]) if series.get("forward_mean") else None
    fcov = np.array(series["forward_cov"]) if series.get("forward_cov") else None
    d = mu.shape[1]
    fig, panels = _state_panels(plt, d)
    for j, ax in enumerate(panels):
        sd = np.sqrt(np.maximum(cov[:, j, j], 0))
        ax.plot(t, mu[:, j], color=C_CONTROLLED, label="controlled")
        ax.fill_between(t, mu[:, j] - sd, mu[:, j] + sd, color=C_CONTROLLED, alpha=0.2)
        if fmu is not None:
            fsd = np.sqrt(np.maximum(fcov[:, j, j], 0))
            ax.plot(t, fmu[:, j], color=C_FORWARD, linestyle="--", label="forward at T - t")
            ax.fill_between(t, fmu[:, j] - fsd, fmu[:, j] + fsd, color=C_FORWARD, alpha=0.15)
        ax.set_xlabel("controlled time t")
        ax.set_ylabel(f"{problem.states[j]}: mean ± sd")
        if j == 0:
            ax.legend(fontsize=7)
    fig.suptitle(f"{problem.name}: mean and spread over time", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def figure_loss(train_meta: dict | None, path: Path) -> Path | None:
    """The training (and validation) loss per epoch; None when there was no optimisation."""
    hist = (train_meta or {}).get("history") or {}
    if isinstance(hist, list):  # [{epoch, train, val}, ...] as well as {epoch: [...], train: [...], val: [...]}
        hist = {k: [row.get(k) for row in hist] for k in ("epoch", "train", "val")}
    ep, tr, va = hist.get("epoch") or [], hist.get("train") or [], hist.get("val") or []
    if not ep or not (any(v is not None for v in tr) or any(v is not None for v in va)):
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    positive = True
    for vals, label, color in ((tr, "train", C_CONTROLLED), (va, "validation", C_FORWARD)):
        pts = [(e, v) for e, v in zip(ep, vals) if v is not None and math.isfinite(v)]
        if pts:
            e, v = zip(*pts)
            positive &= min(v) > 0
            ax.plot(e, v, label=label, color=color, marker="." if len(pts) < 60 else None)
    if positive:
        ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.set_title(f"training loss ({algorithm_label(train_meta or {})})", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def figure_trajectories(problem, dims, trajectories, path: Path, *, n: int = 16) -> Path | None:
    """A few particle paths from start (circle) to end (square) over the scene."""
    trajectories = np.asarray(trajectories)
    if trajectories.ndim != 3 or trajectories.shape[1] == 0:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 4.8))
    tr = trajectories[:, :n]
    lims = plot_limits(problem, dims, [tr.reshape(-1, tr.shape[-1])])
    _axes_setup(ax, problem, dims, lims, f"{problem.name}: {tr.shape[1]} trajectories")
    a, b = dims
    per = {j: float(problem.domain.upper[j] - problem.domain.lower[j]) for j in problem.domain.periodic} \
        if problem.domain.bounded else {}
    for k in range(tr.shape[1]):
        xa, xb = tr[:, k, a].astype(float), tr[:, k, b].astype(float)
        # break the line where a periodic coordinate wraps, rather than drawing across the plot
        jump = np.zeros(len(xa) - 1, dtype=bool)
        for j, arr in ((a, xa), (b, xb)):
            if j in per:
                jump |= np.abs(np.diff(arr)) > per[j] / 2
        xa, xb = xa.copy(), xb.copy()
        xa_p, xb_p = np.insert(xa, np.nonzero(jump)[0] + 1, np.nan), np.insert(xb, np.nonzero(jump)[0] + 1, np.nan)
        ax.plot(xa_p, xb_p, color=C_CONTROLLED, linewidth=0.9, alpha=0.8, zorder=2,
                label="trajectory" if k == 0 else None)
    ax.scatter(tr[0, :, a], tr[0, :, b], marker="o", s=18, color=C_START, zorder=3, label="start")
    ax.scatter(tr[-1, :, a], tr[-1, :, b], marker="s", s=18, color="k", zorder=3, label="end")
    draw_scene(ax, problem, dims, legend=True)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


# ------------------------------------------------------------------ the stage
def make_figures(problem, inputs: ReportInputs, out: Path) -> list[dict[str, str]]:
    """All figures as [{file, title, caption}] (files relative to out)."""
    r = inputs.rollout
    dims = problem.plot_dims()
    figs: list[dict[str, str]] = []

    def add(path, title, caption):
        if path is not None:
            figs.append({"file": Path(path).name, "title": title, "caption": caption})

    if len(dims) >= 2:
        fwd = None
        if inputs.forward is not None:
            fwd = (np.asarray(inputs.forward.times), inputs.forward.particles)
        add(figure_snapshots(problem, dims, np.asarray(r.snapshot_times), r.snapshots, out / "snapshots.png",
                             forward=fwd, panels=problem.report.snapshots),
            "Snapshots", "Particles under the learned feedback at increasing controlled time t (top) and, "
            "below, the forward diffusion at the matching time T - t that they should reproduce.")
        add(figure_terminal(problem, dims, r.terminal, r.target, r.start, out / "terminal.png"),
            "End vs target", "Particles at the end of the rollout against fresh samples of p_target.")
        add(figure_trajectories(problem, dims, r.trajectories, out / "trajectories.png"),
            "Trajectories", "A few particle paths from start (circle) to end (square).")
    add(figure_marginals(problem, r.terminal, r.target, r.start, out / "marginals.png"),
        "Marginals", "Histogram of every state at the end, against the target and the start.")
    add(figure_kl(r.series, out / "kl.png"), "Time-resolved KL",
        "KDE estimate of KL(p^c_t || p^f_{T-t}) at the snapshot times (missing points: a degenerate "
        "reference such as a Dirac target).")
    add(figure_moments(problem, r.series, out / "moments.png"), "Moments over time",
        "Mean ± one standard deviation of each state, controlled vs forward at T - t.")
    add(figure_loss(inputs.train, out / "loss.png"), "Training loss", "Loss per epoch (train and held-out).")
    return figs


def _context(problem, inputs: ReportInputs, figs) -> dict[str, Any]:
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
    return {
        "version": __version__, "problem": problem_facts(problem), "equations": dynamics_equations(problem),
        "check": check, "figures": figs, "distance_rows": dist, "other_rows": other,
        "wall_times": [{"stage": k, "seconds": _fmt(v)} for k, v in inputs.wall_times.items()],
        "cache_keys": [{"stage": k, "key": v} for k, v in inputs.cache_keys.items()],
        "settings": json.dumps(inputs.settings, indent=2, sort_keys=True, default=str),
        "rollout": {k: _fmt(rmeta.get(k)) for k in ("start", "integrator", "grid", "steps", "t_end",
                                                       "dt_min", "dt_max", "particles") if k in rmeta},
        "algorithm": algorithm_label(train),
    }


def algorithm_label(train: dict) -> str:
    """The train stage's algorithm, with the network it started from (train.init)."""
    algo = train.get("algorithm", "—")
    init = train.get("init")
    return f"{algo}, started from the {init['algorithm']} network" if isinstance(init, dict) else algo


def build_report(problem: Problem, inputs: ReportInputs, out: Path, *, fmt: str = "html") -> dict[str, Any]:
    """Stage `report`: write the figures, metrics.json and report.html (or report.md) into `out`.

    Args:
        problem: the problem (options from `problem.report`).
        inputs: the upstream artifacts' content (`ReportInputs`).
        out: the empty folder the report is written into.
        fmt: "html" or "md".

    Returns:
        The JSON-able meta; `meta["path"]` is the report file.
    """
    from jinja2 import Environment, StrictUndefined, select_autoescape

    if fmt not in ("html", "md"):
        raise ValueError(f"report format must be 'html' or 'md', got {fmt!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figs = make_figures(problem, inputs, out)
    env = Environment(loader=template_loader(), undefined=StrictUndefined,
                      autoescape=select_autoescape(enabled_extensions=("html.j2",), default_for_string=False),
                      trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True)
    env.filters["mdcell"] = lambda v: str(v).replace("|", "\\|").replace("\n", " ")
    name = "report.html" if fmt == "html" else "report.md"
    text = env.get_template(name + ".j2").render(**_context(problem, inputs, figs))
    write_text(out / name, text)
    write_json(out / "metrics.json", inputs.rollout.metrics, indent=2)
    return {"path": name, "format": fmt, "figures": [f["file"] for f in figs]}


# ------------------------------------------------------------------ terminal
def summary_table(metrics: dict[str, Any]):
    """A short rich table: each distance with its baseline and ratio, then the target and obstacle lines."""
    from rich.table import Table

    table = Table(title="rollout vs target", title_justify="left", show_edge=False, pad_edge=False)
    table.add_column("metric")
    table.add_column("controlled", justify="right")
    table.add_column("start", justify="right")
    table.add_column("ratio", justify="right")
    for name, rname in DISTANCES.items():
        if name in metrics:
            table.add_row(name, _fmt(metrics.get(name)), _fmt(metrics.get(f"{name}_start")),
                          _fmt(metrics.get(rname)))
    if "energy_distance_plot" in metrics:
        table.add_row("energy_distance_plot", _fmt(metrics.get("energy_distance_plot")),
                      _fmt(metrics.get("energy_distance_start_plot")), _fmt(metrics.get("energy_ratio_plot")))
    if "in_target" in metrics:
        table.add_row("in_target", _fmt(metrics.get("in_target")), _fmt(metrics.get("in_target_start")), "")
    if metrics.get("dirac_fraction") is not None:
        table.add_row("dirac_fraction", _fmt(metrics.get("dirac_fraction")),
                      _fmt(metrics.get("dirac_fraction_start")), "")
        table.add_row("dirac_distance_median", _fmt(metrics.get("dirac_distance_median")),
                      _fmt(metrics.get("dirac_distance_median_start")), "")
    for name in ("obstacle_crossed_fraction", "in_obstacle_final", "effort_mean", "handover_share"):
        if name in metrics:
            table.add_row(name, _fmt(metrics.get(name)), "", "")
    return table
