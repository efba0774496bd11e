"""The exact step of an LTI forward SDE dX = -A X dt + sqrt(2) B dW
(docs/theory.md#lti-systems-in-closed-form): X_{t+h} = e^{-Ah} X_t + N(0, Sigma_h), the
transition law itself, so no discretisation error at any step size (order `EXACT`)."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .integrator import EXACT, Integrator

if TYPE_CHECKING:
    import torch

__all__ = ["lti_exact_step", "LTI_EXACT"]


def lti_exact_step(A: Any, B: Any, x: "torch.Tensor", h: float, generator: "torch.Generator", *,
                   batch: int) -> "torch.Tensor":
    """x (N, d) <- x e^{-Ah}^T + z psd_sqrt(Sigma_h)^T, z standard normal, in place, batch rows at a time."""
    import torch

    from ..numerics.lti import psd_sqrt, transition  # scipy and torch: not at the registry's import

    Phi, S = transition(A, B, h)
    Phi_t = torch.as_tensor(Phi.T, dtype=x.dtype, device=x.device)
    L_t = torch.as_tensor(psd_sqrt(S).T, dtype=x.dtype, device=x.device)
    for s in range(0, x.shape[0], batch):
        xs = x[s:s + batch]
        z = torch.randn(xs.shape, generator=generator, dtype=x.dtype, device=x.device)
        xs.copy_(xs @ Phi_t + z @ L_t)
    return x


LTI_EXACT = Integrator("lti_exact", lti_exact_step, order=EXACT, kind="sde")
