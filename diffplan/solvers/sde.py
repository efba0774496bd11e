"""Euler-Maruyama for the forward Ito SDE dX = b(X) dt + sqrt(2) G(X) dW, weak order 1
(docs/theory.md#the-forward-processes): the one step of both the isotropic and the system process.

The SDE (`stages.forward.stage.ForwardSDE`) provides `plan`, per state j its drift and noise
coefficients (None: zero, ("const", value) or ("var", k): the k-th of `coefficients(rows)`).
States are column-major, (d, B), one contiguous row per coordinate. torch is imported inside
the functions, so that the registry (`diffplan.solvers`) loads without it.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Callable

from .integrator import Integrator

if TYPE_CHECKING:
    import torch

__all__ = ["euler_maruyama_step", "EULER_MARUYAMA", "euler_maruyama"]


def euler_maruyama_step(sde: Any, X: "torch.Tensor", W: "torch.Tensor", dt: float,
                        out: "torch.Tensor") -> "torch.Tensor":
    """X + b(X) dt + sqrt(2 dt) G(X) W for X (d, B), W (m, B) standard normal (rows may be
    strided), into out (d, B): one fused kernel per nonzero term (add / addcmul into the row)."""
    import torch

    rows, wr = X.unbind(0), W.unbind(0)
    vals = sde.coefficients(rows)
    c = math.sqrt(2 * dt)
    for j, (b, gs) in enumerate(sde.plan):
        o, src = out[j], rows[j]
        if b is not None:
            v = b[1] if b[0] == "const" else vals[b[1]]
            if isinstance(v, torch.Tensor):
                torch.add(src, v, alpha=dt, out=o)
            else:
                torch.add(src, float(v) * dt, out=o)
            src = o
        for i, s in gs:
            v = s[1] if s[0] == "const" else vals[s[1]]
            if isinstance(v, torch.Tensor):
                torch.addcmul(src, v, wr[i], value=c, out=o)
            else:
                torch.add(src, wr[i], alpha=c * float(v), out=o)
            src = o
        if src is not o:
            o.copy_(src)
    return out


EULER_MARUYAMA = Integrator("euler_maruyama", euler_maruyama_step, order=1, kind="sde")  # weak order


def euler_maruyama(sde: Any, x0: "torch.Tensor", steps: int, dt: float, generator: "torch.Generator", *,
                   geometry: Any = None, boundary: Callable | None = None, batch: int | None = None,
                   on_step: Callable[[int, "torch.Tensor"], None] | None = None) -> tuple["torch.Tensor", int]:
    """`steps` Euler-Maruyama steps from x0 (N, d) (modified in place), batch rows at a time.

    After each step the geometry reflects (`Geometry.reflect_t`, along the SDE's conormal), or
    boundary(x_prev, x_new) -> (x, hit) on row-major (B, d) views does instead; on_step(k, x)
    is called after each step k = 1..steps with the current state (N, d) (a view, valid during
    the call). Returns (x, obstacle hits).

    The state is kept column-major, (d, N), and copied back into x0 at the end. The noise of a
    batch of nb rows is one `normal_` of (nb, m), so that a seed gives the same draws whatever
    the layout.
    """
    import torch

    reflect = boundary is not None or (geometry is not None and (geometry.has_boundary or geometry.periodic))
    n, d, m = x0.shape[0], sde.d, sde.m
    batch = min(batch or n, n) if n else 1
    X = x0.T.contiguous()  # (d, N)
    # one batch: the new state goes into a second full buffer and the two swap roles;
    # several: into a (d, batch) buffer, copied back batch by batch (memory bound)
    swap = batch >= n
    Y = torch.empty_like(X) if swap else torch.empty(d, batch, dtype=X.dtype, device=X.device)
    wbuf = torch.empty(m * batch, dtype=X.dtype, device=X.device)
    hits = torch.zeros((), dtype=torch.long, device=X.device)
    for k in range(1, steps + 1):
        for s in range(0, n, batch):
            Xs = X[:, s:s + batch]
            nb = Xs.shape[1]
            Ys = Y[:, :nb]
            # drawn (nb, m) and read by columns, strided (cheaper than a transposing copy)
            w = wbuf[:m * nb].view(nb, m).normal_(generator=generator)
            euler_maruyama_step(sde, Xs, w.T, dt, Ys)
            if reflect:
                if boundary is not None:
                    R, hit = boundary(Xs.T, Ys.T)
                    R = R.T
                else:
                    R, hit = geometry.reflect_t(Xs, Ys, conormal=sde.conormal)
                if R is not Ys:
                    Ys.copy_(R)
                hits += hit.sum()
            if not swap:
                Xs.copy_(Ys)
        if swap:
            X, Y = Y, X
        if on_step is not None:
            on_step(k, X.T)
    x0.copy_(X.T)
    return x0, int(hits)
