"""The laws of p_target and p_n: seeded sampling, log-density and score.

    target = target_distribution(problem)            # restricted to the free set when the domain is bounded
    noise = noise_distribution(problem, geometry)    # None for `noise: forward`
    x = target.sample(n, generator)                  # (n, d), float64 unless dtype given
    target.log_prob(x), target.score(x)              # (B,), (B, d)

On a bounded domain every law is restricted to the free set (domain minus
obstacles) and sampled by rejection, so forward particles start inside and the
reflected forward SDE has the law it is meant to have. The normaliser of a
restricted law (its mass in the free set) is a seeded Monte Carlo estimate,
computed on first use of `log_prob`; `score` does not need it.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Sequence

import numpy as np
import torch

from ...errors import StageError
from ...geometry.free_set import Geometry
from ...problem.model import Problem
from ..lti import psd_sqrt

__all__ = [
    "MIN_ACCEPTANCE", "Distribution", "GaussianMixture", "UniformBox", "Empirical", "target_distribution",
    "noise_distribution",
]

MIN_ACCEPTANCE = 1e-4
_NORMALISER_DRAWS = 1 << 17


class Distribution(ABC):
    d: int
    support: Geometry | None = None  # sampled by rejection inside support.contains
    name: str = "distribution"

    @abstractmethod
    def _draw(self, n: int, generator: torch.Generator, dtype, device) -> torch.Tensor:
        """n draws of the unrestricted law."""

    @abstractmethod
    def _log_prob_unrestricted(self, x: torch.Tensor) -> torch.Tensor: ...

    @abstractmethod
    def score(self, x: torch.Tensor) -> torch.Tensor:
        """grad log p (B, d); the restriction to the free set does not change it inside."""

    def sample(self, n: int, generator: torch.Generator, *, device="cpu", dtype=torch.float64) -> torch.Tensor:
        if self.support is None or not self.support.has_boundary:
            return self._draw(n, generator, dtype, device)
        parts, have, drawn, accepted = [], 0, 0, 0
        while have < n:
            rate = max(accepted / drawn, MIN_ACCEPTANCE) if drawn else 1.0
            m = min(int(1.1 * (n - have) / rate) + 64, 1 << 22)
            x = self._draw(m, generator, dtype, device)
            keep = x[self.support.contains(x)]
            drawn += m
            accepted += keep.shape[0]
            if drawn >= 1 << 16 and accepted / drawn < MIN_ACCEPTANCE:
                raise StageError(f"{self.name}: only {accepted} of {drawn} draws fall in the domain minus "
                                 "the obstacles; move the law inside the domain or enlarge the domain")
            parts.append(keep[: n - have])
            have += parts[-1].shape[0]
        return self.support.wrap(torch.cat(parts))

    def _log_mass(self) -> float:
        """log of the law's mass in the free set (0 when unrestricted); seeded Monte Carlo."""
        if self.support is None or not self.support.has_boundary:
            return 0.0
        if not hasattr(self, "_log_mass_cache"):
            g = torch.Generator().manual_seed(12345)
            x = self._draw(_NORMALISER_DRAWS, g, torch.float64, "cpu")
            frac = self.support.contains(x).double().mean().item()
            self._log_mass_cache = math.log(max(frac, 1.0 / _NORMALISER_DRAWS))
        return self._log_mass_cache

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """log p (B,); -inf outside the support."""
        lp = self._log_prob_unrestricted(x)
        if self.support is not None and self.support.has_boundary:
            lp = torch.where(self.support.contains(x), lp - self._log_mass(), torch.full_like(lp, -math.inf))
        return lp


class GaussianMixture(Distribution):
    """sum_k w_k N(m_k, S_k); S_k = 0 is a Dirac (then there is no density)."""

    def __init__(self, weights: Sequence[float], means, covs, support: Geometry | None = None,
                 name: str = "gaussian mixture"):
        self.weights = np.asarray(weights, dtype=float) / np.sum(weights)
        self.means = np.atleast_2d(np.asarray(means, dtype=float))
        self.covs = np.asarray(covs, dtype=float).reshape(len(self.weights), self.means.shape[1], -1)
        self.d = self.means.shape[1]
        self.support, self.name = support, name
        self._roots = np.stack([psd_sqrt(c) for c in self.covs])
        self.singular = bool(any(np.linalg.eigvalsh(c).min() <= 1e-12 * max(1.0, np.abs(c).max())
                                 for c in self.covs))

    @classmethod
    def gaussian(cls, mean, cov, support=None, name="gaussian"):
        return cls([1.0], [mean], [cov], support, name)

    def _draw(self, n, generator, dtype, device):
        w = torch.as_tensor(self.weights, dtype=torch.float64)
        k = torch.multinomial(w, n, replacement=True, generator=generator) if len(w) > 1 \
            else torch.zeros(n, dtype=torch.long)
        z = torch.randn(n, self.d, generator=generator, dtype=torch.float64)
        means = torch.as_tensor(self.means)[k]
        roots = torch.as_tensor(self._roots)[k]
        return (means + (roots @ z.unsqueeze(-1)).squeeze(-1)).to(dtype=dtype, device=device)

    def _parts(self, x):
        if self.singular:
            raise ValueError(f"{self.name}: a component has a singular covariance (a Dirac?): no density")
        prec = torch.as_tensor(np.linalg.inv(self.covs), dtype=x.dtype, device=x.device)
        mu = torch.as_tensor(self.means, dtype=x.dtype, device=x.device)
        logdet = torch.as_tensor([np.linalg.slogdet(c)[1] for c in self.covs], dtype=x.dtype, device=x.device)
        logw = torch.as_tensor(np.log(self.weights), dtype=x.dtype, device=x.device)
        r = x.unsqueeze(1) - mu  # (B, K, d)
        pr = torch.einsum("kij,bkj->bki", prec, r)
        logc = logw - 0.5 * (r * pr).sum(-1) - 0.5 * logdet - 0.5 * self.d * math.log(2 * math.pi)
        return logc, pr

    def _log_prob_unrestricted(self, x):
        logc, _ = self._parts(x)
        return torch.logsumexp(logc, 1)

    def score(self, x):
        logc, pr = self._parts(x)
        resp = torch.softmax(logc, 1)
        return -(resp.unsqueeze(-1) * pr).sum(1)


class UniformBox(Distribution):
    """Uniform on lower < x < upper (restricted to the free set when a support is given)."""

    def __init__(self, lower, upper, support: Geometry | None = None, name: str = "uniform"):
        self.lower, self.upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
        if not np.all(np.isfinite(self.upper - self.lower)):
            raise StageError(f"{name}: a uniform law needs a bounded box")
        self.d, self.support, self.name = len(self.lower), support, name

    def _draw(self, n, generator, dtype, device):
        u = torch.rand(n, self.d, generator=generator, dtype=torch.float64)
        lo, hi = torch.as_tensor(self.lower), torch.as_tensor(self.upper)
        return (lo + (hi - lo) * u).to(dtype=dtype, device=device)

    def _log_prob_unrestricted(self, x):
        lo = torch.as_tensor(self.lower, dtype=x.dtype, device=x.device)
        hi = torch.as_tensor(self.upper, dtype=x.dtype, device=x.device)
        inside = ((x >= lo) & (x <= hi)).all(1)
        val = -float(np.sum(np.log(self.upper - self.lower)))
        return torch.where(inside, torch.full_like(x[:, 0], val), torch.full_like(x[:, 0], -math.inf))

    def score(self, x):
        return torch.zeros_like(x)


class Empirical(Distribution):
    """Resampling (with replacement) of given rows; no density."""

    def __init__(self, samples: np.ndarray, support: Geometry | None = None, name: str = "samples",
                 jitter: float = 0.0):
        self.samples = np.array(samples, dtype=float)  # a writable copy
        self.jitter = float(jitter)  # each draw a row plus N(0, jitter^2 I)
        self.d, self.support, self.name = self.samples.shape[1], support, name
        if support is not None and support.has_boundary:
            inside = support.contains(torch.as_tensor(self.samples)).numpy()
            if not inside.any():
                raise StageError(f"{name}: no sample lies in the domain minus the obstacles")
            self.samples = self.samples[inside]

    def _draw(self, n, generator, dtype, device):
        i = torch.randint(self.samples.shape[0], (n,), generator=generator)
        x = torch.as_tensor(self.samples)[i]
        if self.jitter:
            x = x + self.jitter * torch.randn(x.shape, generator=generator, dtype=x.dtype)
        return x.to(dtype=dtype, device=device)

    def _log_prob_unrestricted(self, x):
        raise ValueError(f"{self.name}: an empirical target has no density (use a KDE of its samples)")

    def score(self, x):
        raise ValueError(f"{self.name}: an empirical target has no score (use a KDE of its samples)")


def _support(problem: Problem, geometry: Geometry | None) -> Geometry | None:
    if not problem.domain.bounded and not problem.obstacles:
        return None
    return geometry if geometry is not None else Geometry.from_problem(problem)


def target_distribution(problem: Problem, geometry: Geometry | None = None) -> Distribution:
    """p_target, restricted to the free set when the domain is bounded or has obstacles."""
    return problem.target.law(_support(problem, geometry))


def noise_distribution(problem: Problem, geometry: Geometry | None = None) -> Distribution | None:
    """p_n: uniform on the free set, a Gaussian (restricted when bounded), or None for `noise: forward`."""
    return problem.noise.law(problem.domain, _support(problem, geometry))
