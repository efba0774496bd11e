"""Targets and noise: restricted to the free set, seeded, exact scores."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from diffplan.geometry.free_set import Geometry
from diffplan.numerics.distributions.laws import GaussianMixture, noise_distribution, target_distribution
from diffplan.problem.loader import load_problem_text

pytestmark = pytest.mark.usefixtures("one_thread")  # the bit-for-bit comparisons repeat

BASE = """
states: [x, y]
controls: [u, v]
dynamics: {{inputs: {{u: [1, 0], v: [0, 1]}}}}
domain: {domain}
{obstacles}
target: {target}
noise: {noise}
horizon: 1.0
dt: 0.1
"""


def problem(target, noise="{uniform: {}}", domain="{box: {x: [-1, 1], y: [-1, 1]}}", obstacles=""):
    return load_problem_text(BASE.format(target=target, noise=noise, domain=domain, obstacles=obstacles))


def test_gaussian_target_restricted_to_box_minus_disc():
    p = problem("{gaussian: {mean: [0.5, 0], cov: 1.0}}",
                obstacles="obstacles: [{ball: {center: {x: 0, y: 0}, radius: 0.5}}]")
    geo = Geometry.from_problem(p)
    t = target_distribution(p, geo)
    x = t.sample(5000, torch.Generator().manual_seed(0))
    assert x.shape == (5000, 2) and bool(geo.contains(x).all())
    # normalised on the free set: volume * E_uniform[p] = 1
    u = noise_distribution(p, geo).sample(200_000, torch.Generator().manual_seed(1))
    area = 4 - math.pi * 0.25
    assert area * t.log_prob(u).exp().mean().item() == pytest.approx(1.0, abs=0.02)
    assert t.log_prob(torch.tensor([[0.0, 0.0], [2.0, 0.0]], dtype=torch.float64)).isinf().all()


def test_uniform_noise_on_box_minus_disc():
    p = problem("{gaussian: {mean: [0.8, 0.8], cov: 0.1}}",
                obstacles="obstacles: [{ball: {center: {x: 0, y: 0}, radius: 0.5}}]")
    n = noise_distribution(p)
    x = n.sample(40_000, torch.Generator().manual_seed(0))
    assert (x.norm(dim=1) >= 0.5).all()
    frac = (x[:, 0] > 0.5).double().mean().item()  # the strip x > 0.5 has area 1 of 4 - pi/4
    assert frac == pytest.approx(1 / (4 - math.pi / 4), abs=0.01)
    assert n.log_prob(x[:3]).allclose(torch.full((3,), -math.log(4 - math.pi / 4), dtype=torch.float64), atol=0.01)
    assert torch.equal(n.score(x[:3]), torch.zeros(3, 2, dtype=torch.float64))


def test_mixture_score_is_the_gradient_of_log_prob():
    m = GaussianMixture([0.3, 0.7], [[0, 0], [1, 2]], [[[1, 0.3], [0.3, 0.5]], [[0.2, 0], [0, 2]]])
    x = torch.randn(50, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64).requires_grad_()
    (g,) = torch.autograd.grad(m.log_prob(x).sum(), x)
    assert torch.allclose(m.score(x.detach()), g, atol=1e-10)


def test_dirac_mixture_sampling_and_no_density():
    p = problem("{mixture: [{weight: 0.25, mean: [-0.5, 0], cov: 0}, {weight: 0.75, mean: [0.5, 0], cov: 0}]}")
    t = target_distribution(p)
    x = t.sample(8000, torch.Generator().manual_seed(0))
    right = (x[:, 0] == 0.5) & (x[:, 1] == 0)
    left = (x[:, 0] == -0.5) & (x[:, 1] == 0)
    assert bool((left | right).all())
    assert right.double().mean().item() == pytest.approx(0.75, abs=0.02)
    with pytest.raises(ValueError, match="Dirac"):
        t.log_prob(x)


def test_samples_target_resampling(tmp_path):
    data = np.random.default_rng(0).uniform(-0.9, 0.9, (50, 2))
    np.save(tmp_path / "t.npy", data)
    text = BASE.format(target="{samples: t.npy}", noise="{uniform: {}}",
                       domain="{box: {x: [-1, 1], y: [-1, 1]}}", obstacles="")
    (tmp_path / "p.yaml").write_text(text)
    from diffplan.problem.loader import load_problem

    t = target_distribution(load_problem(tmp_path / "p.yaml"))
    x = t.sample(500, torch.Generator().manual_seed(3))
    rows = {tuple(r) for r in data.tolist()}
    assert all(tuple(r) in rows for r in x.tolist())
    assert torch.equal(x, t.sample(500, torch.Generator().manual_seed(3)))


def test_noise_kinds():
    assert noise_distribution(problem("{gaussian: {mean: [0, 0], cov: 0.1}}", noise="forward")) is None
    g = noise_distribution(problem("{gaussian: {mean: [0, 0], cov: 0.1}}", noise="{gaussian: {mean: [0, 0], cov: 1.0}}"))
    x = torch.tensor([[0.5, -0.5]], dtype=torch.float64)
    assert torch.allclose(g.score(x), -x)
