"""The check result as text: the one-sentence verdict and the rich tables of `diffplan check`."""
from __future__ import annotations

from .boundary import HOLDS, MEASURE_ZERO, POSITIVE
from .lti import format_complex
from .stage import format_point

__all__ = ["check_summary", "render_check"]


def check_summary(result: dict) -> str:
    """The verdict in one sentence (the CLI's stderr line, the report's check section)."""
    return result["verdict"]["sentence"]


def render_check(result: dict, console) -> None:
    """A table per check, failing sets spelled out, the verdict last."""
    from rich.markup import escape as esc
    from rich.panel import Panel
    from rich.table import Table

    sysr = result["system"]
    ok = "[green]yes[/green]"
    no = "[red]no[/red]"
    t = Table(title=f"check: {result['problem']}", show_header=False, title_justify="left")
    t.add_column(style="bold")
    t.add_column()
    t.add_row("states / controls", f"{', '.join(result['states'])}  /  {', '.join(result['controls'])}")
    t.add_row("control-affine", ok + "  (xdot = g0(x) + G(x) u)")
    t.add_row("class", sysr["class"] + ("  (also LTI with A = 0)" if sysr["also_lti"] else ""))
    if sysr["class"] != "driftless":
        t.add_row("drift g0", esc("(" + ", ".join(sysr["drift"]) + ")"))
    for name, g in sysr["inputs"].items():
        t.add_row(name, esc("(" + ", ".join(g) + ")"))
    console.print(t)

    lie = result["controllability"]["lie"]
    t = Table(title=f"Lie brackets: {lie['criterion']}", title_justify="left")
    for col in ("depth", "brackets", "rank at samples (min-max)", "full-rank fraction", "singular-set points"):
        t.add_column(col, justify="right")
    d = sysr["d"]
    for lv in lie["levels"]:
        sing = (f"{lv['singular_points_full_rank']}/{lv['singular_points']} full" if lv["singular_points"]
                else "-")
        t.add_row(str(lv["depth"]), str(lv["brackets"]), f"{lv['rank_min']}-{lv['rank_max']} of {d}",
                  f"{lv['full_rank_fraction']:.3f}", sing)
    console.print(t)
    if lie["full_rank_everywhere_depth"]:
        console.print(f"full rank {d} first reached at depth [bold]{lie['full_rank_at_samples_depth']}[/bold]"
                      + (f" at the samples, everywhere at depth {lie['full_rank_everywhere_depth']}"
                         if lie["full_rank_everywhere_depth"] != lie["full_rank_at_samples_depth"] else "")
                      + f" ({lie['samples']} points, near-boundary ones included); spanned by:")
    elif lie["generic_rank"] == d:
        console.print(f"full rank {d} at generic points from depth {lie['full_rank_at_samples_depth']}, but "
                      f"[red]not everywhere[/red] up to depth {lie['max_depth']} (rank {lie['rank']} on the set "
                      "below); spanned at generic points by:")
    else:
        console.print(f"[red]rank {lie['rank']} < {d}[/red] up to depth {lie['max_depth']} "
                      f"(try `--set check.depth=...` if more depth could help); the brackets found:")
    t = Table(show_header=True)
    t.add_column("bracket")
    t.add_column("depth", justify="right")
    t.add_column("field")
    for b in lie["spanning_brackets"]:
        field = "(" + ", ".join(b["field"]) + ")" if b["field"] is not None else "(numerical: no expression)"
        t.add_row(esc(b["name"]), str(b["depth"]), esc(field))
    console.print(t)
    if lie.get("method") == "numerical":
        console.print("[yellow]route: numerical[/yellow] (the rank at the samples, brackets by automatic "
                      "differentiation where sympy could not build them, singular set by Newton only), because:")
        for why in lie.get("method_reasons", []):
            console.print(f"  - {esc(why)}")
    elif "method" in lie:
        console.print("[dim]route: symbolic (sympy brackets and determinant, rank at the samples)[/dim]")
    drop = lie["rank_drop"]
    if drop["found"]:
        where = esc("; ".join(drop["equations"])) or "at the points " + ", ".join(map(format_point, drop["points"]))
        example = ", ".join(map(format_point, drop["points"][:3]))
        console.print(f"[yellow]rank drops[/yellow] on: {where}  (e.g. {example})")

    lti = result["lti"]
    if lti is not None:
        t = Table(title="LTI: xdot = A x + B u, forward drift -A", show_header=False, title_justify="left")
        t.add_column(style="bold")
        t.add_column()
        t.add_row("Kalman rank [B, AB, ..., A^(d-1)B]", f"{lti['kalman_rank']} of {d}  "
                  + (ok if lti["controllable"] else no))
        t.add_row("eigenvalues of -A", ", ".join(format_complex(*e) for e in lti["eigenvalues_forward_drift"]))
        t.add_row("-A Hurwitz", ok if lti["hurwitz"] else
                  no + "  (no stationary noise law: the reverse starts from the exact p^f_T)")
        cond = lti["gramian_condition"]
        t.add_row(f"Gramian Sigma_T (T = {lti['horizon']:g})",
                  (ok if lti["gramian_invertible"] else no) + " invertible, condition number "
                  + (f"{cond:.3g}" if cond is not None else "inf"))
        console.print(t)

    b = result["boundary"]
    title = "Non-characteristic boundary: max_i |n . g_i| > 0"
    if b["periodic"]:
        title += f"  (periodic, no faces: {', '.join(b['periodic'])})"
    if not b["bounded"] and not b["surfaces"]:
        console.print(f"{title}: no boundary (Omega = R^d)")
    else:
        t = Table(title=title, title_justify="left")
        for col in ("surface", "status", "failing set / reason", "within tol", "method"):
            t.add_column(col)
        colour = {HOLDS: "green", MEASURE_ZERO: "yellow", POSITIVE: "red"}
        for s in b["surfaces"]:
            detail = s.get("failing_set") or s.get("reason") or f"crossed by {s.get('crossing', '')}"
            if s["status"] != HOLDS and s.get("points"):
                detail += "\n  e.g. " + ", ".join(map(format_point, s["points"][:2]))
            t.add_row(esc(s["surface"]), f"[{colour[s['status']]}]{s['status']}[/]", esc(detail),
                      f"{s.get('fraction_within_tol', 0.0):.4f}", s["method"])
        console.print(t)
        reasons = sorted({s["method_reason"] for s in b["surfaces"] if s.get("method_reason")})
        if b.get("method_reason"):
            reasons.insert(0, b["method_reason"])
        if reasons:
            console.print("[yellow]boundary route: numerical[/yellow] on the surfaces marked so, because:")
            for why in reasons:
                console.print(f"  - {esc(why)}")
        if b.get("box_edges", b["bounded"]):
            console.print("note: a box is not a C^2 boundary (edges and corners), which the theorems assume.")
    v = result["verdict"]
    style = {"applies": "green", "up_to_measure_zero": "yellow", "none": "red"}[v["status"]]
    console.print(Panel(esc(v["sentence"]), title="verdict", border_style=style))
    console.print(f"[dim]check took {result['timing_s']['total']:.2f} s[/dim]")
