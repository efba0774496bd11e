"""The report's figures (matplotlib, Agg): each readable on its own (title, labelled axes, legend).

Numbers come from `content.py` (`plot_limits`, `algorithm_label`); files are written by `fileio.save_figure`.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ...pipeline.fileio import save_figure, write_bytes
from .content import algorithm_label, plot_limits

if TYPE_CHECKING:  # annotations only
    from ...problem.model import Problem
    from .stage import ReportInputs

__all__ = [
    "MAX_POINTS", "draw_scene", "figure_snapshots", "figure_terminal", "figure_marginals", "figure_kl",
    "figure_moments", "figure_effort", "figure_controls", "figure_robustness", "figure_loss", "figure_trajectories",
    "animate_swarm", "make_figures",
]

# Scatter plots draw at most this many points per cloud (seeded subsample).
MAX_POINTS = 1500
C_CONTROLLED, C_FORWARD, C_TARGET, C_START = "tab:blue", "tab:orange", "0.55", "tab:red"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _mark_split(ax, split: float | None) -> None:
    """A `start`'s two legs: a line where the first (p_start -> p_n) hands over to the second."""
    if split is not None:
        ax.axvline(split, color="0.35", linestyle="-.", linewidth=0.9, label="p_n reached: second leg")


def _finish(plt, fig, path: Path) -> Path:
    """Lay the figure out, write it to `path` (PNG, 110 dpi) and free it."""
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def _sub(x: np.ndarray, n: int = MAX_POINTS, seed: int = 0) -> np.ndarray:
    if len(x) <= n:
        return x
    return x[np.random.default_rng(seed).choice(len(x), n, replace=False)]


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
    return _finish(plt, fig, path)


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
    return _finish(plt, fig, path)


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
    return _finish(plt, fig, path)


def figure_kl(series: dict, path: Path) -> Path | None:
    """KL(p^c_t || p^f_{T-t}) over controlled time t."""
    t, kl = series.get("t"), series.get("kl")
    if not t or not kl or all(v is None for v in kl):
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    tt = np.array([a for a, v in zip(t, kl) if v is not None])
    kk = np.array([v for v in kl if v is not None])
    ax.plot(tt, kk, marker="o", color=C_CONTROLLED,
            label=r"KDE $\mathrm{KL}(p^c_t \,\|\, p^f_{T-t})$, mean of $w - 1 - \log w \geq 0$")
    ax.axhline(0.0, color="0.6", linewidth=0.8)
    _mark_split(ax, series.get("split"))
    if kk.max() > 10:  # linear below 1 nat, logarithmic above: a late blow-up keeps the rest visible
        ax.set_yscale("symlog", linthresh=1.0)
    ax.set_xlabel("controlled time t")
    ax.set_ylabel("KL estimate (nats)")
    ax.set_title("How closely the controlled density tracks the reversed forward one", fontsize=9)
    ax.legend(fontsize=8)
    return _finish(plt, fig, path)


def figure_effort(effort: dict | None, path: Path, split: float | None = None) -> Path | None:
    """The per-step mean and max |u| over particles (the rollout meta's `effort_steps`), log scale."""
    if not effort or not effort.get("t"):
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    t = np.asarray(effort["t"])
    ax.plot(t, effort["max_u"], color=C_CONTROLLED, label="max over particles")
    ax.plot(t, effort["mean_u"], color="0.4", label="mean over particles")
    jump = effort.get("jump")
    if jump:
        ax.axvline(jump["t"], color="tab:red", linestyle="--", linewidth=1.0, label="effort jump")
    _mark_split(ax, split)
    if max(effort["max_u"]) > 0:
        ax.set_yscale("log")
    ax.set_xlabel("controlled time t")
    ax.set_ylabel("|u| per step")
    ax.set_title("Control magnitude along the rollout", fontsize=9)
    ax.legend(fontsize=8)
    return _finish(plt, fig, path)


def figure_controls(problem, controls: dict | None, bounds: dict | None, path: Path,
                    split: float | None = None) -> Path | None:
    """Each control over time as the law asks for it: the 5-95 % band over particles, the median and
    the largest |u_i|, against the bounds (the rollout meta's `controls` and `bounds`)."""
    if not controls or not controls.get("t"):
        return None
    plt = _plt()
    t = np.asarray(controls["t"])
    q = np.asarray(controls["quantiles"])  # (T, 3, m)
    peak = np.asarray(controls["max_abs"])  # (T, m)
    m = q.shape[2]
    fig, axes = plt.subplots(1, m, figsize=(min(4.2 * m, 12.6), 3.4), squeeze=False)
    sides = (bounds or {}).get("controls") or {}
    for j, ax in enumerate(axes[0]):
        name = problem.controls[j]
        ax.fill_between(t, q[:, 0, j], q[:, 2, j], color=C_CONTROLLED, alpha=0.25, label="5-95 % of particles")
        ax.plot(t, q[:, 1, j], color=C_CONTROLLED, label="median")
        ax.plot(t, peak[:, j], color="0.4", linewidth=0.8, label="max |u|")
        ax.plot(t, -peak[:, j], color="0.4", linewidth=0.8)
        limits = [v for v in sides.get(name) or [] if v is not None]
        for side in limits:
            ax.axhline(side, color="tab:red", linestyle="--", linewidth=1.0)
        # the bounds, or the law's typical size (the median over time of its 5 and 95 % quantiles)
        typical = float(np.median(np.maximum(np.abs(q[:, 0, j]), np.abs(q[:, 2, j])))) or 1e-12
        scale = max(abs(v) for v in limits) if limits else typical
        if peak[:, j].max() > 20 * scale:  # a law that peaks far beyond its usual size: log beyond the bounds
            ax.set_yscale("symlog", linthresh=scale)
        _mark_split(ax, split)
        ax.set_xlabel("controlled time t")
        ax.set_ylabel(f"{name} (asked, before saturation)")
        if j == 0:
            ax.legend(fontsize=7)
    norm = (bounds or {}).get("norm")
    fig.suptitle(f"{problem.name}: the inputs the law asks for" + (f" (|u| <= {norm:g} too)" if norm else ""),
                 fontsize=10)
    return _finish(plt, fig, path)


def figure_robustness(robustness: dict | None, path: Path) -> Path | None:
    """The energy ratio and the put-back fraction against each perturbation's size, one panel per
    series (the robustness stage's rows), with the tolerance and the break level."""
    rows = (robustness or {}).get("rows") or []
    keys = list(dict.fromkeys((r["kind"], r["name"]) for r in rows if r["kind"] not in ("none", "combined")))
    if not keys:
        return None
    from ..robustness.stage import series_label

    plt = _plt()
    base = next(r for r in rows if r["kind"] == "none")
    cols = min(3, len(keys))
    nrows = math.ceil(len(keys) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.0 * cols, 3.0 * nrows), squeeze=False)
    for ax in axes.flat[len(keys):]:
        ax.set_visible(False)
    for ax, (kind, name) in zip(axes.flat, keys):
        pts = [r for r in rows if (r["kind"], r["name"]) == (kind, name)]
        rate = kind == "control_rate"
        # a rate as its hold period; both directions of a gain or parameter error in one panel, none between
        pts = sorted([{**base, "size": 0.0}] + pts, key=lambda r: 0.0 if r["kind"] == "none" else
                     (1.0 / r["size"] if rate else r["size"]))
        x = [0.0 if r["kind"] == "none" else (1.0 / r["size"] if rate else r["size"]) for r in pts]
        e = [r["energy_ratio"] for r in pts]
        pb = [r["put_back"] for r in pts]
        ax.plot(x, e, marker="o", color=C_CONTROLLED, label="energy ratio")
        ax.axhline(robustness["tolerance"] * base["energy_ratio"], color="0.5", linestyle=":", linewidth=1.0,
                   label=f"{robustness['tolerance']:g} x unperturbed")
        ax.axhline(robustness["breaks"], color="tab:red", linestyle="--", linewidth=1.0, label="breaks")
        if min(e) > 0:
            ax.set_yscale("log")
        ax.set_xlabel("hold period 1 / rate" if rate else "size")
        ax.set_title(series_label(kind, name), fontsize=9)
        if max(pb) > 0:
            ax2 = ax.twinx()
            ax2.plot(x, pb, marker="s", color=C_FORWARD, linewidth=0.8, label="put back")
            ax2.set_ylabel("put-back fraction", fontsize=8)
        if ax is axes.flat[0]:
            ax.legend(fontsize=7)
    fig.suptitle("Robustness: the energy ratio against each perturbation", fontsize=10)
    return _finish(plt, fig, path)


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
        _mark_split(ax, series.get("split"))
        ax.set_xlabel("controlled time t")
        ax.set_ylabel(f"{problem.states[j]}: mean ± sd")
        if j == 0:
            ax.legend(fontsize=7)
    fig.suptitle(f"{problem.name}: mean and spread over time", fontsize=10)
    return _finish(plt, fig, path)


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
    return _finish(plt, fig, path)


def _broken_path(xa, xb, period_a: float | None, period_b: float | None):
    """A path in the plot plane with NaN inserted where a periodic coordinate wraps (no line across
    the plot); also where each original point went (an index into the returned arrays)."""
    xa, xb = np.asarray(xa, dtype=float), np.asarray(xb, dtype=float)
    jump = np.zeros(max(len(xa) - 1, 0), dtype=bool)
    for period, arr in ((period_a, xa), (period_b, xb)):
        if period is not None:
            jump |= np.abs(np.diff(arr)) > period / 2
    cut = np.nonzero(jump)[0] + 1
    where = np.arange(len(xa)) + np.searchsorted(cut, np.arange(len(xa)), side="right")
    return np.insert(xa, cut, np.nan), np.insert(xb, cut, np.nan), where


ANIMATION_FPS = 10
TRAILS = 6  # particles whose paths the animation draws behind them


def animate_swarm(problem, dims, frames, frame_times, trajectories, traj_times, path: Path, *,
                  split: float | None = None) -> list[Path]:
    """The swarm over the whole horizon (the rollout's frames), over obstacles and the target's 2-sigma
    set, with the trails of a few particles: a GIF (`_write_gif`, blitted), and an MP4 beside
    it when ffmpeg is on the machine. Returns the files written (none without frames)."""
    if frames is None or len(frames) < 2 or len(dims) < 2:
        return []
    plt = _plt()
    from matplotlib import animation

    frames, frame_times = np.asarray(frames), np.asarray(frame_times, dtype=float)
    tr, tt = np.asarray(trajectories)[:, :TRAILS], np.asarray(traj_times, dtype=float)
    a, b = dims
    per = ({j: float(problem.domain.upper[j] - problem.domain.lower[j]) for j in problem.domain.periodic}
           if problem.domain.bounded else {})
    fig, ax = plt.subplots(figsize=(4.8, 4.6), dpi=80)
    lims = plot_limits(problem, dims, [frames[0], frames[-1]])
    _axes_setup(ax, problem, dims, lims, problem.name)
    draw_scene(ax, problem, dims)
    trails = []
    for k in range(tr.shape[1]):
        xa, xb, where = _broken_path(tr[:, k, a], tr[:, k, b], per.get(a), per.get(b))
        (line,) = ax.plot([], [], color=C_START, linewidth=0.9, alpha=0.8, zorder=4)
        trails.append((line, xa, xb, where))
    dots = ax.scatter(frames[0][:, a], frames[0][:, b], s=3, alpha=0.6, color=C_CONTROLLED, zorder=3,
                      rasterized=True)
    title = ax.set_title("", fontsize=9)

    def draw(i: int):
        t = frame_times[i]
        dots.set_offsets(frames[i][:, [a, b]])
        n = int(np.searchsorted(tt, t, side="right"))
        for line, xa, xb, where in trails:
            end = where[n - 1] + 1 if n else 0
            line.set_data(xa[:end], xb[:end])
        leg = "" if split is None else (" (first leg: to p_n)" if t < split else " (second leg: to the target)")
        title.set_text(f"{problem.name}: t = {t:.2f}{leg}")
        return [dots, title, *(line for line, *_ in trails)]

    fig.tight_layout()
    path = Path(path)
    files = [path]
    _write_gif(fig, ax, draw, len(frames), path)
    if animation.writers.is_available("ffmpeg"):
        writer = animation.FFMpegWriter(fps=ANIMATION_FPS)
        with writer.saving(fig, str(path.with_suffix(".mp4")), dpi=fig.dpi):
            for i in range(len(frames)):  # one draw per frame (FuncAnimation.save draws each three times)
                draw(i)
                writer.grab_frame()
        files.append(path.with_suffix(".mp4"))
    plt.close(fig)
    return files


def _write_gif(fig, ax, draw, n: int, path: Path) -> None:
    """The GIF by blitting: what stays (axes, scene, target) drawn once, then per frame only the
    artists `draw` returns, over a copy of it (about 20 times faster than a full draw of each frame
    as matplotlib's writers do). Those artists are drawn over the scene. Written whole (`write_bytes`)."""
    import io

    from PIL import Image

    animated = draw(0)
    for artist in animated:
        artist.set_animated(True)
    canvas = fig.canvas
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    size = canvas.get_width_height()
    images = []
    for i in range(n):
        animated = draw(i)
        canvas.restore_region(background)
        for artist in animated:
            ax.draw_artist(artist)
        images.append(Image.frombuffer("RGBA", size, bytes(canvas.buffer_rgba()), "raw", "RGBA", 0, 1))
    for artist in animated:  # a later full draw (the MP4's) draws them again
        artist.set_animated(False)
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:],
                   duration=int(1000 / ANIMATION_FPS), loop=0)
    write_bytes(path, buf.getvalue())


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
        xa_p, xb_p, _ = _broken_path(tr[:, k, a], tr[:, k, b], per.get(a), per.get(b))
        ax.plot(xa_p, xb_p, color=C_CONTROLLED, linewidth=0.9, alpha=0.8, zorder=2,
                label="trajectory" if k == 0 else None)
    ax.scatter(tr[0, :, a], tr[0, :, b], marker="o", s=18, color=C_START, zorder=3, label="start")
    ax.scatter(tr[-1, :, a], tr[-1, :, b], marker="s", s=18, color="k", zorder=3, label="end")
    draw_scene(ax, problem, dims, legend=True)
    return _finish(plt, fig, path)


def make_figures(problem: Problem, inputs: ReportInputs, out: Path) -> list[dict[str, str]]:
    """Draw every figure that applies to this problem and these inputs into `out`.

    Args:
        problem: the problem (`problem.plot_dims()`, `problem.report.snapshots`).
        inputs: the upstream artifacts' content.
        out: the folder the PNG files are written into.

    Returns:
        [{file, title, caption}] in page order, files relative to `out`.
    """
    r = inputs.rollout
    dims = problem.plot_dims()
    figs: list[dict[str, str]] = []

    def add(path, title, caption):
        if path is not None:
            figs.append({"file": Path(path).name, "title": title, "caption": caption})

    split = (r.meta or {}).get("split")  # a `start`: the first leg ends here
    if len(dims) >= 2:
        fwd = None
        if inputs.forward is not None and split is None:
            fwd = (np.asarray(inputs.forward.times), inputs.forward.particles)
        add(figure_snapshots(problem, dims, np.asarray(r.snapshot_times), r.snapshots, out / "snapshots.png",
                             forward=fwd, panels=problem.report.snapshots),
            "Snapshots", "Particles under the learned feedback at increasing controlled time t (top) and, "
            "below, the forward diffusion at the matching time T - t that they should reproduce."
            if split is None else f"Particles under the learned feedback at increasing time t: from p_start to "
            f"p_n until t = {split:.3g} (the first leg), then to the target.")
        add(figure_terminal(problem, dims, r.terminal, r.target, r.start, out / "terminal.png"),
            "End vs target", "Particles at the end of the rollout against fresh samples of p_target.")
        add(figure_trajectories(problem, dims, r.trajectories, out / "trajectories.png"),
            "Trajectories", "A few particle paths from start (circle) to end (square).")
    add(figure_marginals(problem, r.terminal, r.target, r.start, out / "marginals.png"),
        "Marginals", "Histogram of every state at the end, against the target and the start.")
    add(figure_kl(r.series, out / "kl.png"), "Time-resolved KL",
        "KDE estimate of KL(p^c_t || p^f_{T-t}) at the snapshot times: the mean over the particles of "
        "w - 1 - log w, w the ratio of the forward KDE density to the particles' own (leave-one-out), each term "
        "at least 0 (docs/theory.md#metrics). Missing points: a degenerate reference such as a Dirac target.")
    add(figure_moments(problem, r.series, out / "moments.png"), "Moments over time",
        "Mean ± one standard deviation of each state, controlled vs forward at T - t.")
    add(figure_effort((r.meta or {}).get("effort_steps"), out / "effort.png", split), "Control effort",
        "Mean and max |u| over the particles per step (blocks of steps when there are many), and the first "
        "effort jump if there is one (docs/theory.md#rollout-diagnostics).")
    rmeta = r.meta or {}
    add(figure_controls(problem, rmeta.get("controls"), rmeta.get("bounds"), out / "controls.png", split),
        "Controls over time",
        "Each control as the law asks for it, over the particles (band 5-95 %, median, the largest |u_i|)"
        + (", against the bounds (red): the rollout delivers the saturated inputs "
           "(docs/theory.md#bounded-controls)." if rmeta.get("bounds") else "."))
    add(figure_robustness(inputs.robustness, out / "robustness.png"), "Robustness",
        "The energy ratio (and, with obstacles, the fraction of particles put back from one) of perturbed "
        "rollouts against each perturbation's size, from none (the first point) to where the law breaks "
        "(docs/theory.md#robustness).")
    add(figure_loss(inputs.train, out / "loss.png"), "Training loss", "Loss per epoch (train and held-out).")
    return figs
