"""What the law asks of the actuators over a rollout, and what the control bounds cost
(docs/theory.md#bounded-controls).

    rec = ControlRecord(controller)              # closed_loop(system, controller, record=rec)
    rec.series()                                 # quantiles of each u_i over time, the saturated share
    bounds_warning(problem, bounded, unbounded)  # None, or what the bounds cost and the horizon that restores it

The record keeps, at every evaluation of the law, the 5/50/95 % quantiles and the largest |u_i| of
each control as the law asks for it (before saturation), the share of particles whose request the
bounds cut, and a few particles' load (max_i |u_i| / bound_i, and |u| / norm).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["QUANTILES", "SERIES_POINTS", "LOAD_QUANTILE", "COST_RATIO", "ControlRecord", "bounds_warning"]

QUANTILES = (0.05, 0.5, 0.95)  # the bands of the report's |u| figure
SERIES_POINTS = 201  # the stored series: at most this many evaluation times
LOAD_QUANTILE = 0.99  # the slow-down that restores the unbounded law: this quantile of its load
COST_RATIO = 2.0  # bounded energy ratio above this times the unbounded one: the bounds cost the target
_LOAD_SAMPLE = 512  # particles per evaluation pooled into the load quantile


class ControlRecord:
    """Called with (t, u requested, u delivered) at each evaluation of the law; `series()` after."""

    def __init__(self, saturation=None):
        self.saturation = saturation
        self.rows: list[tuple[float, np.ndarray, np.ndarray, float]] = []
        self.loads: list[np.ndarray] = []
        self.forbidden = None  # (m,) requests with a sign the bounds rule out, and their total count
        self.requests = 0

    def __call__(self, t: float, u) -> None:
        import torch

        u = u.detach().to(torch.float64)
        q = torch.quantile(u, torch.tensor(QUANTILES, dtype=torch.float64, device=u.device), dim=0)  # (3, m)
        peak = u.abs().amax(0)
        cut = 0.0
        if self.saturation is not None:
            load = self.saturation.load(u)
            cut = float((load > 1.0 + 1e-12).double().mean())
            self.loads.append(load[:_LOAD_SAMPLE].cpu().numpy())
            count = self.saturation.forbidden(u).sum(0).cpu().numpy()
            self.forbidden = count if self.forbidden is None else self.forbidden + count
            self.requests += int(u.shape[0])
        self.rows.append((float(t), q.cpu().numpy(), peak.cpu().numpy(), cut))

    def load_quantile(self, q: float = LOAD_QUANTILE) -> float | None:
        """The q quantile of the pooled load (how many times beyond the bounds the law asks), or None."""
        if not self.loads:
            return None
        loads = np.concatenate(self.loads)
        # inf where a sign is ruled out: "higher" does not interpolate between two infs (nan)
        return float(np.quantile(loads, q, method="higher" if np.isinf(loads).any() else "linear"))

    def forbidden_share(self) -> list[float] | None:
        """Per control, the share of requests with a sign its bounds rule out, or None."""
        if self.forbidden is None or not self.requests:
            return None
        return (self.forbidden / self.requests).tolist()

    def series(self) -> dict[str, Any]:
        """{t, quantiles (T, 3, m), max_abs (T, m), saturated (T,)}: evaluation times sorted, thinned to
        `SERIES_POINTS`; `saturated_share` the mean over all evaluations."""
        if not self.rows:
            return {}
        rows = sorted(self.rows, key=lambda r: r[0])
        keep = np.unique(np.linspace(0, len(rows) - 1, min(SERIES_POINTS, len(rows))).round().astype(int))
        out = {
            "t": [rows[i][0] for i in keep],
            "quantile_levels": list(QUANTILES),
            "quantiles": [rows[i][1].tolist() for i in keep],
            "max_abs": [rows[i][2].tolist() for i in keep],
        }
        if self.saturation is not None:
            out["saturated"] = [rows[i][3] for i in keep]
            out["saturated_share"] = float(np.mean([r[3] for r in rows]))
            out["load_q99"] = self.load_quantile()
            out["forbidden_share"] = self.forbidden_share()
        return out


def bounds_warning(problem, bounded: dict[str, Any], unbounded: dict[str, Any] | None,
                   load_q99: float | None) -> str | None:
    """The warning when the bounds cost the target: the bounded energy ratio above `COST_RATIO` times
    the unbounded law's, with the horizon that would give the unbounded law's paths within the
    bounds (exact for a driftless system: the same paths at 1/s the speed; an estimate with drift)."""
    if unbounded is None:
        return None
    eb, eu = bounded.get("energy_ratio"), unbounded.get("energy_ratio")
    if eb is None or eu is None or not eb > COST_RATIO * max(eu, 1e-12):
        return None
    T = float(problem.horizon) * float(problem.rollout.stretch)
    text = (f"warning: rollout: the control bounds ({problem.bounds.describe(problem.controls)}) cost the target: "
            f"energy ratio {eb:.3g} with them, {eu:.3g} without (more than {COST_RATIO:g}x).")
    forbidden = unbounded.get("forbidden_share") or ()
    signs = [(u, share, lo) for u, share, lo in zip(problem.controls, forbidden, problem.bounds.lower) if share > 0]
    if load_q99 is not None and math.isinf(load_q99) and signs:
        from .diagnose import KL_FROM_SCORE  # the flags `auto` sets where it picks Algorithm 1

        asks = ", ".join(f"{u} {'< 0' if lo == 0 else '> 0'} at {share:.0%}" for u, share, lo in signs)
        text += (f"\n  The unbounded law asks for a sign the bounds rule out ({asks} of its requests): no slow-down "
                 f"follows its paths within them. Train through the bounds with Algorithm 1, whose loss is taken "
                 f"on the saturated rollout ({KL_FROM_SCORE}), or let those controls take both signs.")
        return text
    if load_q99 is not None and load_q99 > 1.0:
        s = load_q99
        total = float(problem.rollout.stretch) * s
        text += f"\n  The unbounded law asks up to {s:.3g} times the bounds ({LOAD_QUANTILE:.0%} of its inputs): "
        if problem.dynamics.is_driftless:
            text += (f"slowed down {s:.3g} times it follows the same paths within them, over horizon {s * T:.3g} "
                     f"(now {T:g}): --set rollout.stretch={total:.3g}.")
        else:
            text += (f"a horizon of about {s * T:.3g} (now {T:g}) and training again may do (an estimate: the drift "
                     "does not slow down with the inputs).")
    return text
