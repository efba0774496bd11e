"""Stage `report`: figures (matplotlib, Agg) and an HTML or Markdown page (Jinja2, `templates/`).

    meta = build_report(problem, ReportInputs(...), out, fmt="html")   # meta["path"] = "report.html"

The page is self-contained and works offline: inline CSS, the dynamics as
MathML (rendered natively by browsers; no MathJax) with a plain-text twin, and
the figures as PNG files beside it. What the page says is computed in
`content.py` (plain data), drawn in `figures.py` and written in `render.py`
(`summary_table(metrics)` there is the short terminal version of the metrics table).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ...pipeline.fileio import write_json, write_text
from .content import report_context
from .figures import make_figures
from .render import render_page

if TYPE_CHECKING:  # annotations only
    from ...problem.model import Problem

__all__ = ["ReportInputs", "build_report", "animation"]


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
    robustness: dict | None = None  # the robustness stage's meta (report.robustness), or None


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
    if fmt not in ("html", "md"):
        raise ValueError(f"report format must be 'html' or 'md', got {fmt!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figs = make_figures(problem, inputs, out)
    movie = animation(problem, inputs.rollout, out) if problem.report.animate else []
    name = "report.html" if fmt == "html" else "report.md"
    context = report_context(problem, inputs, figs)
    context["animation"] = [p.name for p in movie]
    write_text(out / name, render_page(name, context))
    write_json(out / "metrics.json", inputs.rollout.metrics, indent=2)
    return {"path": name, "format": fmt, "figures": [f["file"] for f in figs], "animation": [p.name for p in movie]}


def animation(problem: Problem, rollout, out: Path) -> list[Path]:
    """The swarm's animation (`figures.animate_swarm`) into `out`: swarm.gif (and swarm.mp4 with
    ffmpeg); none for a rollout without frames (rollout.frames = 0, or an earlier version's artifact)."""
    from .figures import animate_swarm

    meta = rollout.meta or {}
    times = rollout.times
    return animate_swarm(problem, problem.plot_dims(), rollout.frames, rollout.frame_times, rollout.trajectories,
                         times, out / "swarm.gif", split=meta.get("split"))
