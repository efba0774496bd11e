"""The report as text: the page through its Jinja2 template, and the short rich table for the terminal."""
from __future__ import annotations

from typing import Any

from ...numerics.metrics import DISTANCES
from ...resources import template_loader
from .content import format_value

__all__ = ["render_page", "summary_table"]


def render_page(name: str, context: dict[str, Any]) -> str:
    """The page `name` ("report.html" or "report.md") from its template `templates/<name>.j2`.

    Args:
        name: the page's file name; its template is `name + ".j2"` (HTML autoescaped, Markdown not).
        context: the template's variables (`content.report_context`).

    Returns:
        The page's text.
    """
    from jinja2 import Environment, StrictUndefined, select_autoescape

    env = Environment(loader=template_loader(), undefined=StrictUndefined,
                      autoescape=select_autoescape(enabled_extensions=("html.j2",), default_for_string=False),
                      trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True)
    env.filters["mdcell"] = lambda v: str(v).replace("|", "\\|").replace("\n", " ")
    return env.get_template(name + ".j2").render(**context)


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
            table.add_row(name, format_value(metrics.get(name)), format_value(metrics.get(f"{name}_start")),
                          format_value(metrics.get(rname)))
    if "energy_distance_plot" in metrics:
        table.add_row("energy_distance_plot", format_value(metrics.get("energy_distance_plot")),
                      format_value(metrics.get("energy_distance_start_plot")),
                      format_value(metrics.get("energy_ratio_plot")))
    if "in_target" in metrics:
        table.add_row("in_target", format_value(metrics.get("in_target")),
                      format_value(metrics.get("in_target_start")), "")
    if metrics.get("dirac_fraction") is not None:
        table.add_row("dirac_fraction", format_value(metrics.get("dirac_fraction")),
                      format_value(metrics.get("dirac_fraction_start")), "")
        table.add_row("dirac_distance_median", format_value(metrics.get("dirac_distance_median")),
                      format_value(metrics.get("dirac_distance_median_start")), "")
    if metrics.get("component_share") is not None:
        table.add_row("component_share", format_value(metrics.get("component_share")),
                      format_value(metrics.get("component_share_start")), "")
    if "first_leg_energy_distance" in metrics:  # a `start`: the first leg's end against p_n
        table.add_row("first leg vs p_n (energy)", format_value(metrics["first_leg_energy_distance"]),
                      format_value(metrics.get("first_leg_energy_distance_start")),
                      format_value(metrics.get("first_leg_energy_ratio")))
    for name in ("obstacle_crossed_fraction", "in_obstacle_final", "effort_mean", "handover_share",
                 "saturated_share", "energy_ratio_unbounded", "energy_ratio_noise"):
        if name in metrics:
            table.add_row(name, format_value(metrics.get(name)), "", "")
    return table
