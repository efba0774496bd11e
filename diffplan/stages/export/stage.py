"""`diffplan export`: the feedback law as a file (ONNX or a torch.export `.pt2`) and its sidecar.

    sidecar = export_law(pipe, "policy.onnx", fmt="onnx")   # trains first if needed

The law is traced once (`formats.trace`) into a program with a dynamic batch, written in the
chosen format, read back by that format's own runtime, and checked against the in-process
controller twice (`parity`): pointwise, and by a rollout of the file. The sidecar `FILE.json`
holds what a replay needs besides the law (states, controls, horizon, the integrator and its
grid, the domain, periodic coordinates, obstacles and how the integrator keeps particles in the
free set), the cache keys the law came from, the versions, and the parity figures (docs/export.md).
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ...errors import EXIT_CHECK_FAILED, DiffplanError, StageError
from ...jsonutil import jsonable
from ...pipeline.fileio import replace_text
from ...progress import log
from .formats import FORMATS, INPUTS, OUTPUT
from .parity import PARITY_LIMIT, ROLLOUT_TOLERANCE

if TYPE_CHECKING:  # annotations only
    from ...pipeline.cache import Cache
    from ...pipeline.runner import Pipeline
    from ...problem.model import Problem
    from ..train.controller import Controller

__all__ = ["ParityFailed", "sidecar_path", "export_law", "export", "controller"]


class ParityFailed(DiffplanError):
    """The exported file does not compute the in-process law closely enough (exit 1); the file and
    its sidecar, with the figures, are written anyway."""

    exit_code = EXIT_CHECK_FAILED


def sidecar_path(path: Path) -> Path:
    """FILE.json next to FILE."""
    path = Path(path)
    return path.with_name(path.name + ".json")


def _versions(fmt) -> dict[str, str]:
    from importlib import import_module

    import torch

    from ... import __version__

    out = {"diffplan": __version__, "torch": torch.__version__}
    for mod in fmt.needs:
        out[mod] = getattr(import_module(mod), "__version__", "unknown")
    return out


def _handover(ctrl) -> dict[str, Any] | None:
    """The handover blend's description for the sidecar (None without one)."""
    from ..train.handover import HandoverController

    if not isinstance(ctrl, HandoverController):
        return None
    kde = ctrl.kde
    return {"level": math.exp(ctrl.log_level), "bandwidth": kde.kw["bandwidth"], "bandwidth_scale": kde.kw["scale"],
            "snapshots": int(len(kde.times)), "kernels_per_snapshot": int(kde.particles.shape[1]),
            "law": "u = (1 - w) u_learned + w u_kde, w = clamp(log level + log p_n(x) - log phat_{T-t}(x), 0, 1): "
                   "phat the KDE of the forward snapshots (constants in the file), u_kde its field"}


def _outside(design) -> dict[str, Any] | None:
    """What the law does outside the times and states it was made for (`DesignRange`)."""
    if design is None:
        return None
    return {"t_end": design.t_end,
            "before_start": "t < 0: the law at t = 0",
            "after_end": ("t > t_end: u = 0 (a driftless system: every state is held)" if design.holds_states else
                          "t > t_end: u = 0 (the system has drift, which then moves the states: nothing holds "
                          "them)"),
            "states": ("outside the domain box: the law at the state projected onto it (clamped, periodic "
                       "coordinates wrapped)" if design.box is not None else "R^d: every state is in the domain")}


def _control_rate(pipe: "Pipeline") -> dict[str, Any]:
    """The recommended control rate of a zero-order-hold loop, from the robustness sweep if it is
    cached for this law (it is not run here: `diffplan robustness` does)."""
    art = pipe.cache.get("robustness", pipe.key("robustness"))
    if art is None:
        return {"recommended_hz": None, "source": "no robustness sweep cached for this law: `diffplan robustness` "
                                                  "measures it"}
    meta = art.meta
    return {"recommended_hz": meta.get("recommended_rate"), "tolerance": meta.get("tolerance"),
            "source": "the lowest zero-order-hold rate the robustness sweep tried whose energy ratio stays within "
                      "`tolerance` times the continuous law's (docs/theory.md#robustness)"}


def _grid(pipe: "Pipeline", ctrl):
    """The rollout's grid: `rollout_grid`, or a `start`'s grid over both legs."""
    from ..rollout.stage import rollout_grid, rollout_plan, two_leg_plan

    if pipe.problem.start is None:
        return rollout_grid(pipe.problem)
    return two_leg_plan(pipe.problem, rollout_plan(pipe.problem, pipe.load("forward")), ctrl.split).times


def _describe(pipe: "Pipeline", ctrl, train_meta: dict, times) -> dict[str, Any]:
    """What a replay needs besides the law: the problem's pieces, in the words of the problem file."""
    p = pipe.problem
    ro = p.rollout
    split = getattr(ctrl, "split", None)  # a `start`: the first leg's length L1
    if split is not None:
        ctrl = ctrl.second  # the guard, handover and design range below are the second leg's
    guard = ctrl.guard
    return {
        "problem": p.name,
        "states": list(p.states),
        "controls": list(p.controls),
        # the whole law's span: with a start, L1 + T (the first leg to p_n, then the target's law)
        "horizon": float(p.horizon) + (split or 0.0),
        **({"legs": {"first": {"to": "p_n", "from": p.fingerprint("start"), "span": split},
                     "second": {"from": "p_n", "horizon": float(p.horizon)}}} if split is not None else {}),
        "dt": float(p.dt),
        "eps": float(ro.eps),
        "stretch": float(ro.stretch),
        "integrator": ro.integrator,
        "grid": {"kind": ro.grid, "steps": len(times) - 1, "t_end": float(times[-1]),
                 "times": [float(t) for t in times]},
        "domain": p.fingerprint("domain"),
        "periodic": [{"state": p.states[i], "index": i, "period": per} for i, per in p.periods],
        "obstacles": p.fingerprint("obstacles"),
        "boundary": ("after each integrator step: a step that crosses a domain wall or enters an obstacle is "
                     "mirrored back across that surface; periodic coordinates are wrapped into [lower, upper); "
                     "the law does none of this") if p.domain.bounded or p.obstacles else "none (R^d)",
        "start": {"noise": p.fingerprint("noise"), "particles": int(ro.particles), "seed": int(ro.seed),
                  **({"law": p.fingerprint("start")} if split is not None else {})},
        "target": p.fingerprint("target"),
        "algorithm": train_meta.get("algorithm"),
        "law": train_meta.get("time_map", {}).get("controller"),
        "guard": None if guard is None else {"rate": guard.rate, "margin": [guard.margin[id(ob)] for ob in
                                                                             guard.obstacles]},
        "handover": _handover(ctrl),
        "outside": _outside(ctrl.design),
        "bounds": p.fingerprint("bounds"),
        "control_rate": _control_rate(pipe),
        "cache_keys": {stage: pipe.key(stage) for stage in ("forward", "train", "start_forward", "start_train",
                                                            "rollout") if stage in pipe.stages()},
    }


def export_law(pipe: "Pipeline", path: Path, *, fmt: str = "onnx") -> dict[str, Any]:
    """Export the problem's feedback law to `path` (and `path`.json), checking it on the way.

    Args:
        pipe: the problem's pipeline (its forward, train and rollout stages run if not cached).
        path: the file to write (its sidecar is `path` + ".json").
        fmt: a name in `formats.FORMATS` (onnx or torch).

    Returns:
        The sidecar, as written.

    Raises:
        StageError: an unknown format, a missing `export` extra, or a law with no exported form (exit 2).
        ParityFailed: the file and the in-process law differ by more than the limits (exit 1).
    """
    from .formats import trace
    from .law import exportable_law
    from .parity import exported_rollout, parity_error, parity_points

    if fmt not in FORMATS:
        raise StageError(f"export --format: expected one of {sorted(FORMATS)}, got {fmt!r}")
    form = FORMATS[fmt]
    form.require()
    path = Path(path)
    if not path.parent.is_dir():
        raise StageError(f"export -o: the folder {path.parent} does not exist; create it first")
    problem = pipe.problem
    ctrl = pipe.load("train")
    if problem.start is not None:  # both legs in one file: p_start -> p_n -> p_target
        from ..train.controller import TwoLegs

        ctrl = TwoLegs(pipe.load("start_train"), ctrl)
    law = exportable_law(ctrl, problem)
    reference = pipe.get("rollout").meta["metrics"]
    forward = pipe.load("forward")

    log(f"diffplan: export: tracing the {ctrl.algorithm} law")
    program = trace(law, problem.d)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")  # torch.export.save wants its suffix
    try:
        form.write(program, tmp)
        run = form.runner(tmp)
        log("diffplan: export: parity on 10^4 (t, x) pairs")
        pts = parity_points(problem, ctrl, forward)
        u_file = run(pts["t"], pts["x"])
        err = parity_error(u_file, pts["u"], pts["scale"])
        closed = exported_rollout(problem, pipe.system, run, forward, split=getattr(ctrl, "split", None))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    ref_ratio = reference.get("energy_ratio")
    ratio = closed["energy_ratio"]
    rel = abs(ratio - ref_ratio) / ref_ratio if ratio is not None and ref_ratio else None
    sidecar = {
        "file": path.name,
        "format": fmt,
        "contract": {"inputs": {INPUTS[0]: "float32 [B]: controlled time, 0 at the start, T at the end",
                                INPUTS[1]: f"float32 [B, {problem.d}]: the state, in the order of `states`"},
                     "output": {OUTPUT: f"float32 [B, {problem.m}]: the input, in the order of `controls`"},
                     "batch": "dynamic"},
        **_describe(pipe, ctrl, pipe.get("train").meta, _grid(pipe, ctrl)),
        "versions": _versions(form),
        "parity": {"error": err, "limit": PARITY_LIMIT, "in_process_spread": pts["spread"],
                   "points": int(len(pts["t"])),
                   "times": int(len(set(pts["t"].tolist()))), "max_abs_u": float(abs(pts["u"]).max()),
                   "guard_active_fraction": pts["guard_active"],
                   "handover_active_fraction": pts["handover_active"],
                   "envelope_active_fraction": pts["envelope_active"],
                   "guard_or_handover_fraction": pts["exercised"],
                   "rollout": {"energy_ratio_file": ratio, "energy_ratio_rollout": ref_ratio,
                               "relative_difference": rel, "tolerance": ROLLOUT_TOLERANCE,
                               "particles": closed["particles"], "steps": closed["steps"]}},
    }
    table = next((m.table_info for m in law.modules() if hasattr(m, "table_info")), None)  # the gramian's
    if table is not None:
        sidecar["parity"]["gramian_table"] = table
    sidecar = jsonable(sidecar)
    side = sidecar_path(path)
    replace_text(side, json.dumps(sidecar, indent=2) + "\n")
    log(f"diffplan: export: parity error {err:.3g} (limit {PARITY_LIMIT:g}; the in-process law's own spread "
        f"{pts['spread']:.2g}); energy ratio of the file's rollout "
        f"{ratio:.4g}, of `diffplan rollout` {ref_ratio:.4g}")
    if err > PARITY_LIMIT:
        raise ParityFailed(f"export: the exported law differs from the in-process one by {err:.3g} of max |u| "
                           f"(limit {PARITY_LIMIT:g}); {path} and {side.name} are written with the figures")
    if rel is None or rel > ROLLOUT_TOLERANCE:
        raise ParityFailed(f"export: the rollout of {path.name} ends at energy ratio {ratio}, `diffplan rollout` at "
                           f"{ref_ratio} (more than {ROLLOUT_TOLERANCE:.0%} apart); the files are written")
    return sidecar


def controller(problem: Problem, *, cache: Cache | None = None, device: str = "cpu") -> Controller:
    """The problem's feedback law as the rollout applies it (trained first if needed).

    Args:
        problem: a loaded problem (`load_problem`).
        cache: where artifacts live (default `Cache()`: ./.diffplan or $DIFFPLAN_CACHE_DIR).
        device: the torch device.

    Returns:
        A `Controller`: `pi(t, x)` with t a float (controlled time in [0, T]) and x a (B, d)
        tensor, returning (B, m).
    """
    from ...pipeline.runner import Pipeline

    return Pipeline(problem, cache=cache, device=device).load("train")


def export(problem: Problem, path: str | Path, *, fmt: str = "onnx", cache: Cache | None = None) -> dict[str, Any]:
    """`diffplan export` from Python: the law to `path` and its sidecar `path`.json, checked.

    Args:
        problem: a loaded problem (`load_problem`).
        path: the file to write.
        fmt: onnx (needs the `export` extra) or torch (a torch.export .pt2).
        cache: where artifacts live (default `Cache()`).

    Returns:
        The sidecar (parity figures under "parity").
    """
    from ...pipeline.runner import Pipeline

    return export_law(Pipeline(problem, cache=cache), Path(path), fmt=fmt)
