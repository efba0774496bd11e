"""The controller interface pi(t, x), the range it was designed for, the actuators' saturation and
the obstacle guard wrapped around learned laws."""
from __future__ import annotations

import torch

__all__ = ["Controller", "DesignRange", "Saturation", "InputEnvelope", "ObstacleGuard", "TwoLegs", "ENVELOPE_PARTICLES",
           "ENVELOPE_QUANTILE", "ENVELOPE_FACTOR", "ENVELOPE_SUBSTEPS", "GUARD_MARGIN",
           "BOX_GUARD_MARGIN"]


class Saturation:
    """u -> u clamped into the controls' intervals, then scaled onto the norm ball if outside it
    (`ControlBounds`; docs/theory.md#bounded-controls). Differentiable where no bound is active,
    so a law trained through it (`kl`) learns only from the inputs the actuators deliver."""

    def __init__(self, bounds):
        self.bounds = bounds
        self.lower = torch.tensor(bounds.lower, dtype=torch.float64)
        self.upper = torch.tensor(bounds.upper, dtype=torch.float64)
        self.norm = bounds.norm

    def __call__(self, u: torch.Tensor) -> torch.Tensor:
        lo, hi = (b.to(device=u.device, dtype=u.dtype) for b in (self.lower, self.upper))
        u = torch.minimum(torch.maximum(u, lo), hi)
        if self.norm is not None:
            r = torch.linalg.vector_norm(u, dim=-1, keepdim=True)
            u = u * (self.norm / r.clamp_min(self.norm))
        return u

    def forbidden(self, u: torch.Tensor) -> torch.Tensor:
        """(B, m) True where u_i asks for a sign its interval does not have (a side bounded at 0)."""
        lo, hi = (b.to(device=u.device, dtype=u.dtype) for b in (self.lower, self.upper))
        return ((u < 0) & (lo == 0)) | ((u > 0) & (hi == 0))

    def load(self, u: torch.Tensor) -> torch.Tensor:
        """(B,) how far u asks beyond what the actuators give: max_i |u_i| / bound_i over the bounded
        sides, and |u| / norm (<= 1: within the bounds); inf where u_i has a sign that its interval
        rules out (`forbidden`). A driftless system follows the same paths at 1/load of the speed,
        with inputs divided by load."""
        lo, hi = (b.to(device=u.device, dtype=u.dtype) for b in (self.lower, self.upper))
        ratio = torch.where(u > 0, u / hi, u / lo)  # a free side: u / inf = 0; u = 0: 0 / lo = 0
        # a sign the bounds rule out (u < 0 with lower bound 0, u > 0 with upper 0): u / 0 is -inf
        # there, and no slow-down brings it within the bounds: an infinite load
        load = torch.where(self.forbidden(u), torch.full_like(ratio, float("inf")), ratio).amax(-1)
        if self.norm is not None:
            load = torch.maximum(load, torch.linalg.vector_norm(u, dim=-1) / self.norm)
        return load


class DesignRange:
    """Where a law was made for, and what it does outside (docs/theory.md#outside-the-design).

    - t in [0, t_end], t_end = T - rollout.eps the rollout's last time: the law itself. Before 0
      it is the law at 0.
    - t > t_end: u = 0. A driftless system then holds every state, hence the reached
      distribution; on a system with drift the drift moves them, and nothing here holds them.
      The law at t_end is no holding law: near a Dirac target its gain grows without bound as
      eps -> 0, and an rk4 rollout of lti_bistable past T with it diverged within 16 steps of
      0.025 (benchmarks/hold_past_horizon.py).
    - x outside the domain box: the law at its projection (coordinates clamped into the box,
      periodic ones wrapped); the forward process never went there, so the law is not known.
      The obstacle guard acts at the projected state too. On R^d nothing is projected.

    With `rollout.stretch` s (driftless systems) the law runs s times slower: at t it is the law at
    t / s divided by s, t_end = s (T - eps) (docs/theory.md#bounded-controls).
    """

    def __init__(self, problem, system):
        self.horizon = float(problem.horizon)
        self.stretch = float(problem.rollout.stretch)
        self.law_end = self.horizon - float(problem.rollout.eps)  # the law's own last time
        self.t_end = self.stretch * self.law_end
        # u = 0 only past this: an integrator's last stage time t0 + (t1 - t0) can round past t_end
        self.t_stop = self.t_end + 1e-9 * self.stretch * self.horizon
        self.holds_states = bool(system.is_driftless)  # u = 0 past T holds every state
        dom = problem.domain
        self.box = None
        if dom.bounded:
            self.box = (torch.tensor(dom.lower, dtype=torch.float64), torch.tensor(dom.upper, dtype=torch.float64))
        self.periodic = torch.zeros(problem.d, dtype=torch.bool)
        self.periodic[list(dom.periodic) if dom.bounded else []] = True
        self.any_periodic = bool(self.periodic.any())  # a Python bool: a traced law cannot branch on a tensor
        self.m = system.m

    def time(self, t: float) -> float:
        """The time at which the law is evaluated for t <= t_end."""
        t = min(max(float(t), 0.0), self.t_end)
        return t if self.stretch == 1.0 else min(t / self.stretch, self.law_end)

    def past(self, t: float) -> bool:
        """t is past the law's last time (beyond rounding): u = 0."""
        return float(t) > self.t_stop

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, d) onto the domain box: clamped, periodic coordinates wrapped into [lower, upper)."""
        if self.box is None:
            return x
        lo, hi = (b.to(device=x.device, dtype=x.dtype) for b in self.box)
        y = torch.minimum(torch.maximum(x, lo), hi)
        if self.any_periodic:  # wrapped only where outside: inside, x itself (a wrap rounds)
            out = self.periodic.to(x.device) & ((x < lo) | (x >= hi))
            y = torch.where(out, lo + torch.remainder(x - lo, hi - lo), y)
        return y


class Controller:
    """pi(t, x): t the controlled time in [0, T], x (B, d) -> (B, m). Inference only (no grad)."""

    algorithm: str = ""
    guard: "ObstacleGuard | None" = None  # set by load_controller when the problem has obstacles
    design: DesignRange | None = None  # set by load_controller: what the law does outside its range
    saturation: Saturation | None = None  # set by load_controller when the problem bounds the controls
    envelope: "InputEnvelope | None" = None  # set by load_controller for a start's first leg

    def __call__(self, t: float, x: torch.Tensor) -> torch.Tensor:
        """The inputs the actuators deliver: the law, guarded, then saturated."""
        u = self.unsaturated(t, x)
        return self.saturation(u) if self.saturation is not None else u

    def unsaturated(self, t: float, x: torch.Tensor, reverse: bool = False) -> torch.Tensor:
        """The inputs the law asks for (guarded, outside its range what `design` says), unsaturated.
        With `reverse`, -pi(t, x) before the guard: the law run backwards (a `start`'s first leg)."""
        with torch.no_grad():
            d = self.design
            if d is not None:
                if d.past(t):
                    return torch.zeros(x.shape[0], d.m, dtype=x.dtype, device=x.device)
                t, x = d.time(t), d.project(x)
            u = self.evaluate(float(t), x)
            if self.envelope is not None:
                u = self.envelope(float(t), u)
            if d is not None and d.stretch != 1.0:
                u = u / d.stretch
            if reverse:
                u = -u
            return self.guard(x, u) if self.guard is not None else u

    def evaluate(self, t: float, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


# the first leg's input envelope: ENVELOPE_FACTOR times the ENVELOPE_QUANTILE of |u| on (every k-th
# of) ENVELOPE_PARTICLES forward particles of the snapshots next to each of its times
ENVELOPE_PARTICLES = 2000
ENVELOPE_QUANTILE = 0.99
ENVELOPE_FACTOR = 2.0
ENVELOPE_SUBSTEPS = 3  # table times per interval between snapshots


class InputEnvelope:
    """|u| at most twice what the law asks on the forward clouds it was fitted at: a `start`'s
    first leg (docs/theory.md#start-distributions).

    The first leg runs the start law outwards, into the tails of its forward cloud, where the
    fitted score is poorest and an error grows along the path (a particle sent too fast lands
    further out, where the fit is worse still). The envelope holds each particle to the inputs
    the law asks on the clouds: at ENVELOPE_SUBSTEPS times per interval between forward
    snapshots (the snapshot times included), the cap is ENVELOPE_FACTOR times the largest
    ENVELOPE_QUANTILE of |pi(T - tau, x)| over the particles of each snapshot next to tau (up to
    ENVELOPE_PARTICLES of each, evenly strided; a quantile, since the largest is the fit's own
    tail error). Between two snapshots the law moves fast where the clouds do (a KDE law blends
    two snapshots' fields; the swarm lies between their clouds), so the law is taken at the
    interval's own times on both clouds. Between two table times the larger cap holds; a row above
    it is scaled down to it, direction kept.
    """

    def __init__(self, taus, caps, horizon: float):
        import numpy as np

        taus, caps = np.asarray(taus, dtype=np.float64), np.asarray(caps, dtype=np.float64)
        order = np.argsort(taus)
        self.taus, self.caps, self.horizon = taus[order], caps[order], float(horizon)
        # the cap of each interval between two table times (the larger of its ends'); outside the
        # table the first or the last interval's
        self.interval_caps = np.maximum(self.caps[:-1], self.caps[1:]) if len(self.caps) > 1 else self.caps

    @classmethod
    def fit(cls, ctrl: "Controller", horizon: float, times, particles, device: str = "cpu") -> "InputEnvelope":
        """The caps of ctrl's raw law (`evaluate`, at times within its design) on the forward
        snapshots (times tau, particles)."""
        import numpy as np

        times = np.asarray(times, dtype=np.float64)
        clouds = []
        for pts in particles:
            pts = np.asarray(pts)
            stride = max(1, -(-len(pts) // ENVELOPE_PARTICLES))
            clouds.append(torch.as_tensor(np.array(pts[::stride], dtype=np.float64), device=device))
        table = []  # (tau, the snapshots next to it)
        for k in range(len(times)):
            table.append((times[k], [j for j in (k - 1, k, k + 1) if 0 <= j < len(times)]))
            if k + 1 < len(times):
                table += [(times[k] + f * (times[k + 1] - times[k]), [k, k + 1])
                          for f in np.arange(1, ENVELOPE_SUBSTEPS) / ENVELOPE_SUBSTEPS]
        caps = []
        with torch.no_grad():
            for tau, near in table:
                t = min(max(float(horizon) - float(tau), 0.0), ctrl.design.law_end)
                q = [float(torch.quantile(torch.linalg.vector_norm(ctrl.evaluate(t, clouds[j]).to(torch.float64),
                                                                   dim=1), ENVELOPE_QUANTILE)) for j in near]
                caps.append(ENVELOPE_FACTOR * max(q))
        return cls([tau for tau, _ in table], caps, horizon)

    def cap(self, t: float) -> float:
        """The largest |u| allowed at the law's time t (tau = horizon - t)."""
        import numpy as np

        k = int(np.searchsorted(self.taus, self.horizon - float(t))) - 1
        return float(self.interval_caps[min(max(k, 0), len(self.interval_caps) - 1)])

    def __call__(self, t: float, u: torch.Tensor) -> torch.Tensor:
        norm = torch.linalg.vector_norm(u, dim=1, keepdim=True)
        return u * (self.cap(t) / norm.clamp_min(1e-300)).clamp(max=1.0).to(u.dtype)


# the guard's shell, a share of the obstacle's size: a ball's (a smooth surface's), and a box's, whose
# corners a particle sliding along a face at 1% cut within a step (1% for boxes too before 2026-12-24;
# docs/theory.md#handover-and-obstacle-guard)
GUARD_MARGIN = 0.01
BOX_GUARD_MARGIN = 0.05
# inside the shell, the push out of it is exact where |G^T n|^2 >= GUARD_DAMPING times the mean
# squared input field |G|_F^2 / m, and is damped below (|G^T n|^2 replaced by that floor), so that
# an input nearly tangent to the surface (a unicycle heading along a face) is not asked for
# push / |G^T n|: 155 for one particle of a box unicycle before 2026-12-24
# (docs/theory.md#handover-and-obstacle-guard)
GUARD_DAMPING = 0.01


class ObstacleGuard:
    """u -> u' with the closed-loop velocity's component into each obstacle limited to rate times
    the distance to it: n . (g0 + G u') >= -rate * dist (n the outward normal of the obstacle).

    The exact reverse feedback is tangent to a reflecting surface (zero normal flux), so it never
    enters an obstacle; a fitted one leaks through it. The guard adds the least-norm correction
    G^T n (n^T G G^T n)^-1 (-rate dist - n . v) where the bound is violated: the distance then
    decays at most like exp(-rate t) and stays positive (rate dt <= 1/2 keeps rk4 and Euler steps
    outside too), inside it pushes out; elsewhere u is untouched. Inside the guard's shell the part
    of the correction that stops the approach is exact, and the push out is damped where the
    inputs barely move along n (|G^T n|^2 below GUARD_DAMPING |G|_F^2 / m), so that its size stays
    below push / (GUARD_DAMPING |G|_F^2 / m)^(1/2) instead of push / |G^T n|.
    """

    def __init__(self, problem, system, rate: float, margin: float | None = None):
        self.system, self.rate = system, float(rate)
        self.obstacles = list(problem.obstacles)
        # the bound holds off a thin shell (GUARD_MARGIN of a ball's size, BOX_GUARD_MARGIN of a box's;
        # `margin`: one share for every shape), not the surface itself, so particles the field presses
        # against an obstacle hover outside it instead of grazing it, and a step that slides along a
        # box's face past its corner clears the corner
        def share(ob) -> float:
            if margin is not None:
                return float(margin)
            return GUARD_MARGIN if ob.smooth else BOX_GUARD_MARGIN  # a box has edges and corners

        self.margin = {id(ob): share(ob) * ob.size for ob in self.obstacles}
        dom = problem.domain
        self.periods = ({i: float(dom.upper[i] - dom.lower[i]) for i in dom.periodic}
                        if dom.bounded else {})

    def _distance_normal(self, ob, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(signed distance (B,), outward unit normal (B, d)) of obstacle ob at x."""
        dims = list(ob.dims)
        dist, n_ob = ob.distance_normal(x[:, dims], self.periods)
        n = torch.zeros_like(x)
        n[:, dims] = n_ob
        return dist, n

    def _corrected(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(u' in float64, (B,) True where some obstacle's bound was violated and corrected)."""
        xd = x.to(torch.float64)
        ud = u.to(torch.float64)
        G = self.system.inputs(xd)  # (B, d, m)
        floor = GUARD_DAMPING * G.square().sum((1, 2)) / G.shape[2]  # of |G^T n|^2, for the push out
        active = torch.zeros(x.shape[0], dtype=torch.bool, device=x.device)
        for ob in self.obstacles:
            dist, n = self._distance_normal(ob, xd)
            v = self.system.velocity(xd, ud)
            gn = torch.einsum("bdm,bd->bm", G, n)  # G^T n
            bound = -self.rate * (dist - self.margin[id(ob)])  # n . v >= bound (> 0 inside the shell)
            nv = (n * v).sum(1)
            need = bound - nv  # > 0: approaching too fast
            # up to the bound outside the shell, up to no approach inside it: exact; the rest (the
            # push out of the shell) damped where G^T n is small
            core = (bound.clamp(max=0.0) - nv).clamp(min=0.0)
            q = gn.square().sum(1)
            fix = (need > 0) & (q > 1e-12)
            coef = core / q.clamp_min(1e-12) + (need - core) / torch.maximum(q, floor).clamp_min(1e-12)
            ud = ud + torch.where(fix, coef, 0.0).unsqueeze(1) * gn
            active = active | fix
        return ud, active

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self._corrected(x, u)[0].to(u.dtype)

    def active(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """(B,) bool: where the guard changes u (some obstacle's bound is violated)."""
        return self._corrected(x, u)[1]


class TwoLegs(Controller):
    """The law of a `start` over [0, L1 + L2] (docs/theory.md#start-distributions).

    First leg, t < L1 (L1 = the start law's last time t_end): the start law run backwards,
    u = -pi_start(L1 - t, x), guarded after the sign change. Its flow is the inverse of the start
    law's own: it carries p_start to p_n. Second leg: the target's law at t - L1. Both saturated
    by the target law's bounds. `prepare(times)` hands each leg its own times.
    """

    def __init__(self, first: Controller, second: Controller):
        if first.design is None or second.design is None:
            raise ValueError("TwoLegs needs loaded laws (with their design ranges)")
        self.first, self.second = first, second
        self.split = float(first.design.t_end)
        self.algorithm = second.algorithm
        self.saturation = second.saturation
        self.guard = None  # each leg guards its own inputs

    def unsaturated(self, t: float, x: torch.Tensor, reverse: bool = False) -> torch.Tensor:
        if float(t) < self.split:
            return self.first.unsaturated(self.split - float(t), x, reverse=not reverse)
        return self.second.unsaturated(float(t) - self.split, x, reverse=reverse)

    def prepare(self, times) -> None:
        import numpy as np

        times = np.asarray(times, dtype=float)
        for law, own in ((self.first, self.split - times[times < self.split]),
                         (self.second, times[times >= self.split] - self.split)):
            prepare = getattr(law, "prepare", None)
            if callable(prepare) and len(own):
                prepare(np.sort(own))

    @property
    def share(self):
        """The handover's mean KDE weight, of the second leg (None without a handover)."""
        return getattr(self.second, "share", None)

    @property
    def kernel_terms(self):
        """The kernel terms the handover's screen summed, of the second leg (None without a handover)."""
        return getattr(self.second, "kernel_terms", None)
