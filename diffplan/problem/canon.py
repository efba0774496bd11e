"""The canonical content of each problem section: what `Problem.fingerprint` returns and cache keys hash.

    sections = section_contents(states, controls, dynamics, domain, obstacles, target, noise,
                                horizon, dt, stages, train_init, bounds)

The content is plain JSON-able data (lists, dicts, floats for problem numbers,
sympy `srepr` for expressions), defaults filled in, so writing a default
explicitly changes no key; `jsonutil.canonical_json` is the text a key hashes.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import sympy

from .model import ControlBounds, Domain, Dynamics
from .options import ALGORITHM_ONLY, KEYLESS_DEFAULTS, STAGE_OPTIONS

__all__ = ["SECTIONS", "section_contents", "stage_section"]

SECTIONS = ("states", "controls", "bounds", "dynamics", "domain", "obstacles", "target", "start", "noise",
            "horizon", "dt", *STAGE_OPTIONS)


def _canon(value: Any, floats: bool) -> Any:
    """Canonical JSON-able form: lists for tuples, floats for problem numbers."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _canon(getattr(value, f.name), floats) for f in dataclasses.fields(value)}
    if isinstance(value, (tuple, list)):
        return [_canon(v, floats) for v in value]
    if isinstance(value, dict):
        return {str(k): _canon(v, floats) for k, v in value.items()}
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float, np.integer, np.floating)):
        return float(value) if floats or isinstance(value, (float, np.floating)) else int(value)
    raise TypeError(f"not canonicalisable: {type(value).__name__}")


def section_contents(states: tuple[str, ...], controls: tuple[str, ...], dynamics: Dynamics,
                     domain: Domain, obstacles: Sequence, target: Any, noise: Any, horizon: float,
                     dt: float, stages: Mapping[str, Any], train_init: Any,
                     bounds: ControlBounds | None = None, start: Any = None) -> tuple[tuple[str, Any], ...]:
    """The (section, content) pairs of a problem, in `SECTIONS` order.

    Args:
        states: the state names.
        controls: the control names.
        dynamics: the validated dynamics (expressions kept as `sympy.srepr`).
        domain: the domain.
        obstacles: the obstacle shapes.
        target: the target spec (its `cache_content()` is hashed).
        noise: the noise spec.
        horizon: the horizon T.
        dt: the time step.
        stages: the stage options by section (`forward`, `train`, ...).
        train_init: the options of the warm start's score fit, or None.
        bounds: the controls' bounds, or None (unbounded). No stage's key lists this section: the
            ones that read bounds add them to their resolved material only when there are bounds,
            so an unbounded problem keeps its keys.
        start: the `model.Start`, or None. Like `bounds`, read only through resolved material (the
            rollout's, with a start), so a problem without one keeps its keys.

    Returns:
        One (name, JSON-able content) pair per section.
    """
    sections: dict[str, Any] = {
        "states": list(states),
        "controls": list(controls),
        "bounds": None if bounds is None else bounds.content(controls),
        "dynamics": {"drift": [sympy.srepr(e) for e in dynamics.drift],
                     "inputs": [[sympy.srepr(e) for e in g] for g in dynamics.inputs]},
        "domain": {"bounded": domain.bounded,
                   "lower": _canon(domain.lower, True), "upper": _canon(domain.upper, True),
                   "periodic": [states[i] for i in domain.periodic]},
        "obstacles": _canon(list(obstacles), True),
        "target": _canon(target.cache_content(), True),
        "start": None if start is None else start.content(),
        "noise": _canon(noise, True),
        "horizon": float(horizon),
        "dt": float(dt),
    }
    for sec, opts in stages.items():
        sections[sec] = stage_section(sec, opts)
    if train_init is not None:  # the warm start's options are part of what train reads
        sections["train"]["init_options"] = _drop_unread(_canon(train_init, False))
    return tuple((k, sections[k]) for k in SECTIONS)


def stage_section(section: str, opts: Any) -> dict[str, Any]:
    """The canonical content of one stage's options (`section_contents` keys it): defaults that
    are in no key dropped, and for `train` the options another algorithm alone reads."""
    content = _canon(opts, False)
    for (where, name), default in KEYLESS_DEFAULTS.items():
        if where == section and content.get(name) == default:
            del content[name]
    return _drop_unread(content) if section == "train" else content


def _drop_unread(train: dict[str, Any]) -> dict[str, Any]:
    """The train options without those another algorithm alone reads (`ALGORITHM_ONLY`)."""
    for algorithm, names in ALGORITHM_ONLY.items():
        if train.get("algorithm") != algorithm:
            for name in names:
                train.pop(name, None)
    return train
