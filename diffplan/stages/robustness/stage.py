"""Stage `robustness`: the law on perturbed plants, each perturbation from none to where it breaks
(docs/theory.md#robustness).

    meta = run_robustness(problem, system, controller, forward, out)   # meta["rows"], meta["series"]

Each series varies one perturbation (`perturb.Perturbation`): the zero-order-hold rate, process
noise, sensor noise, the gain of each control, each parameter; every row is one seeded perturbed
rollout of `robustness.particles` of the rollout's start particles, measured against the
rollout's target samples. A series goes on past its listed sizes (sizes doubled, rates halved, at
most `robustness.extend` more) until the energy ratio reaches `robustness.breaks`. A size is
tolerated while the energy ratio stays within `robustness.tolerance` times the unperturbed row's
and no more than `PUT_BACK_SLACK` more of the particles are put back from an obstacle; the
recommended control rate is the lowest tolerated one.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...jsonutil import jsonable
from ...progress import log, progress
from .perturb import Perturbation, dynamics_parameters, parse_combined, perturbed_rollout

if TYPE_CHECKING:  # annotations only
    from ...numerics.system import CompiledSystem
    from ...problem.model import Problem
    from ..forward.stage import ForwardData
    from ..train.controller import Controller

__all__ = ["RELATIVE_NOISE", "sweep_plan", "run_robustness", "series_label", "series_line", "COLUMNS",
           "robustness_rows", "robustness_table"]

RELATIVE_NOISE = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5)  # default noise sizes, times the start cloud's rms spread
RATE_HALVINGS = 6  # default hold rates: 2 / dt halved this many times less one
PUT_BACK_SLACK = 0.01  # a tolerated size puts back from an obstacle at most this share more than none does


def _perturbation(kind: str, name: str, size: float) -> Perturbation:
    if kind == "gain":
        return Perturbation(gains=((name, size),))
    if kind == "parameter":
        return Perturbation(parameters=((name, size),))
    return Perturbation(**{kind: size})


def _next_size(kind: str, size: float) -> float:
    """The size past the last one: rates halved, the others doubled (a negative relative error
    halfway to -1)."""
    if kind == "control_rate":
        return size / 2
    if kind in ("gain", "parameter") and size < 0:
        return (size - 1) / 2
    return size * 2


def sweep_plan(problem, start) -> list[tuple[str, str, list[float]]]:
    """The series the sweep runs (before any extension), in table order: (kind, name, sizes).
    `start` the start particles (N, d): the default noise sizes scale with their rms spread."""
    x = np.asarray(start, dtype=np.float64)
    spread = (float(np.sqrt(x.var(0).mean())) if len(x) > 1 else 0.0) or 1.0
    opt = problem.robustness
    rates = list(opt.control_rates) or [2.0 / problem.dt / 2 ** k for k in range(RATE_HALVINGS)]
    noise = list(opt.process_noise) or [spread * s for s in RELATIVE_NOISE]
    sensor = list(opt.sensor_noise) or [spread * s for s in RELATIVE_NOISE]
    out = [("control_rate", "", sorted(rates, reverse=True)), ("process_noise", "", sorted(noise)),
           ("sensor_noise", "", sorted(sensor))]
    for kind, names in (("gain", problem.controls), ("parameter", dynamics_parameters(problem))):
        for name in names:  # a series per direction: the actuator or parameter too weak, too strong
            for sign in (-1, 1):
                sizes = sorted((e for e in opt.gain_error if sign * e > 0), key=abs)
                if sizes:
                    out.append((kind, name, sizes))
    return out


def run_robustness(problem: Problem, system: CompiledSystem, controller: Controller, forward: ForwardData, out: Path,
                   *, device: str = "cpu") -> dict[str, Any]:
    """Stage `robustness`: one perturbed rollout per size of each series; the table and its verdicts.

    Args:
        problem: the problem (options from `problem.robustness`; grid and start from `problem.rollout`).
        system: its compiled system.
        controller: the law `load_controller` gives (saturated if the problem bounds the controls).
        forward: the forward stage's data (the start draws of `noise: forward`).
        out: the artifact folder (the meta is the whole artifact).
        device: the torch device.

    Returns:
        The meta: `rows` (one per rollout: kind, name, size, energy_ratio, put_back, ...), `series`
        (per kind and name: tolerated, breaks_at), `recommended_rate`, `combined`.
    """
    from ...numerics import metrics as M
    from ..rollout.stage import has_obstacles, rollout_grid, rollout_plan

    t0 = time.perf_counter()
    opt, ro = problem.robustness, problem.rollout
    plan = rollout_plan(problem, forward, device=device)
    x0 = plan.start[: opt.particles]
    start, tgt = (a.detach().cpu().numpy().astype(np.float64) for a in (x0, plan.target))
    times = rollout_grid(problem)
    integrator = ro.integrator
    periodic = M.problem_periodic(problem)
    start_distance = M.energy_distance(start, tgt, periodic=periodic)  # the energy ratio's baseline

    def measure(pert: Perturbation, stream: int) -> dict[str, Any]:
        tic = time.perf_counter()
        res = perturbed_rollout(problem, system, controller, x0, times, pert, seed=_seed(opt.seed, stream),
                                geometry=plan.geometry, integrator=integrator)
        end = res.terminal.detach().cpu().numpy()
        row = {"energy_ratio": M.ratio(M.energy_distance(end, tgt, periodic=periodic), start_distance),
               "mean_error": M.mean_error(end, tgt, periodic=periodic),
               "cov_error": M.cov_error(end, tgt, periodic=periodic),
               "in_target": M.target_set_metrics(problem, end, dirac_radius=ro.dirac_radius).get("in_target")}
        row["put_back"] = float((res.crossings.cpu().numpy() > 0).mean())
        if has_obstacles(plan.geometry):  # as the rollout's metrics
            row["obstacle_steps_retaken"] = int(res.retaken)
            row["obstacle_retake_budget_left"] = float(res.retake_budget_left)
        row["wall_s"] = time.perf_counter() - tic
        return row

    series_plan = sweep_plan(problem, start)
    planned = 1 + sum(len(s) for _, _, s in series_plan) + bool(opt.combined)
    rows: list[dict[str, Any]] = []
    series: list[dict[str, Any]] = []
    with progress("robustness", total=planned) as bar:
        base = {"kind": "none", "name": "", "size": 0.0, **measure(Perturbation(), 0)}
        rows.append(base)
        bar.advance(1)
        tol = opt.tolerance * max(base["energy_ratio"], 1e-12)
        for kind, name, sizes in series_plan:
            these, extra = [], 0
            queue = list(sizes)
            while queue:
                size = queue.pop(0)
                row = {"kind": kind, "name": name, "size": float(size),
                       **measure(_perturbation(kind, name, size), len(rows))}
                rows.append(row)
                these.append(row)
                bar.advance(1)
                broken = row["energy_ratio"] >= opt.breaks
                if not queue and not broken and extra < opt.extend:
                    queue.append(_next_size(kind, size))
                    extra += 1
            series.append(_verdict(kind, name, these, tol, opt.breaks, base["put_back"]))
            log(f"robustness: {series_line(series[-1], base['energy_ratio'])}")
        combined = None
        if opt.combined:
            pert = parse_combined(opt.combined, problem.controls, tuple(p for p, _ in problem.parameters))
            combined = {"kind": "combined", "name": pert.describe(), "size": None,
                        **measure(pert, len(rows))}
            rows.append(combined)
            bar.advance(1)
    rate = next((s for s in series if s["kind"] == "control_rate"), None)
    return jsonable({
        "rows": rows, "series": series, "baseline": base, "combined": combined,
        "recommended_rate": rate["tolerated"] if rate else None,
        "tolerance": opt.tolerance, "breaks": opt.breaks, "particles": int(len(x0)),
        "integrator": integrator if integrator in ("euler", "heun", "rk4") else "rk4",
        "wall_s": time.perf_counter() - t0,
    })


def _seed(seed: int, stream: int) -> int:
    state = np.random.SeedSequence([int(seed), 0x726F62, int(stream)]).generate_state(2, dtype=np.uint32)
    return int(state[0]) << 32 | int(state[1])


def _verdict(kind: str, name: str, rows: list[dict], tol: float, breaks: float, put_back: float) -> dict[str, Any]:
    """The largest size tolerated (every size up to it within tol, and putting back from an obstacle at
    most `PUT_BACK_SLACK` more of the particles than the unperturbed `put_back`) and the first that breaks."""
    tolerated = None
    for r in rows:
        if not (r["energy_ratio"] <= tol and r["put_back"] <= put_back + PUT_BACK_SLACK):
            break
        tolerated = r["size"]
    broken = next((r["size"] for r in rows if r["energy_ratio"] >= breaks), None)
    return {"kind": kind, "name": name, "tolerated": tolerated, "breaks_at": broken,
            "largest_tried": rows[-1]["size"] if rows else None}


def series_label(kind: str, name: str, size: float | None = None) -> str:
    """A series as tables and figures name it (a gain or parameter series with its direction)."""
    sign = "" if size is None or kind not in ("gain", "parameter") else (" (+)" if size > 0 else " (-)")
    return {"control_rate": "control rate (Hz)", "process_noise": "process noise", "sensor_noise": "sensor noise",
            "gain": f"gain error {name}", "parameter": f"parameter error {name}"}.get(kind, kind) + sign


def series_line(s: dict[str, Any], base: float) -> str:
    """One series' verdict in words: how far it is tolerated, where it breaks."""
    rate = s["kind"] == "control_rate"  # a rate is the worse the lower
    unit, way = (" Hz", "down to") if rate else ("", "up to")
    tol = "none tolerated" if s["tolerated"] is None else f"tolerated {way} {s['tolerated']:.3g}{unit}"
    brk = (f"breaks at {s['breaks_at']:.3g}{unit}" if s["breaks_at"] is not None
           else f"not broken at {s['largest_tried']:.3g}{unit}")
    label = series_label(s["kind"], s["name"], s["largest_tried"])
    return f"{label}: {tol}, {brk} (unperturbed energy ratio {base:.3g})"


COLUMNS = ("perturbation", "size", "energy_ratio", "put_back", "in_target")


def robustness_rows(meta: dict[str, Any]) -> list[dict[str, str]]:
    """The rows as text, one dict per perturbed rollout with the `COLUMNS`."""
    out = []
    for r in meta.get("rows", []):
        label = ({"none": "none", "combined": f"combined: {r['name']}"}.get(r["kind"])
                 or series_label(r["kind"], r["name"], r["size"]))
        size = "" if r["size"] is None or r["kind"] == "none" else f"{r['size']:.3g}"
        out.append({"perturbation": label, "size": size,
                    "energy_ratio": f"{r['energy_ratio']:.4g}", "put_back": f"{r['put_back']:.3g}",
                    "in_target": "—" if r.get("in_target") is None else f"{r['in_target']:.3g}"})
    return out


def robustness_table(meta: dict[str, Any]):
    """A rich table of the rows: perturbation, size, energy ratio, put-back fraction, in target."""
    from rich.table import Table

    table = Table(title="robustness (energy ratio against each perturbation)", title_justify="left",
                  show_edge=False, pad_edge=False)
    for col in COLUMNS:
        table.add_column(col, justify="left" if col == "perturbation" else "right")
    for row in robustness_rows(meta):
        table.add_row(*(row[c] for c in COLUMNS))
    return table
