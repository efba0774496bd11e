"""Metrics on synthetic clouds whose answers are known."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.stats import norm

from diffplan.geometry.shapes import Ball, Box
from diffplan.numerics import metrics as M
from diffplan.numerics.distributions.kinds import GaussianTarget, MixtureTarget, UniformTarget


def _rng(seed=0):
    return np.random.default_rng(seed)


def test_identical_clouds_have_zero_distance():
    x = _rng().standard_normal((500, 3))
    assert M.energy_distance(x, x) == pytest.approx(0.0, abs=1e-12)
    assert M.sliced_w2(x, x) == pytest.approx(0.0, abs=1e-12)
    assert M.mean_error(x, x) == 0.0
    assert M.cov_error(x, x) == 0.0
    # KDE KL of two independent clouds of one law: near 0 (of itself it would see
    # the self term in rhat and not in qhat_loo: a negative bias)
    y = _rng(11).standard_normal((500, 3))
    assert abs(M.kde_kl_estimate(x, y)) < 0.05
    assert M.kde_kl_estimate(x, y + 2.0) > 1.0


def test_shift_gives_mean_error_and_sliced_w2():
    x = _rng(1).standard_normal((2000, 2))
    shift = np.array([0.3, -0.4])
    assert M.mean_error(x + shift, x) == pytest.approx(0.5, abs=1e-12)
    # a pure shift mu: sliced W2 = sqrt(E (theta . mu)^2) = |mu| / sqrt(d) for many directions
    assert M.sliced_w2(x + shift, x, projections=2000) == pytest.approx(0.5 / math.sqrt(2), rel=0.05)
    assert M.cov_error(x + shift, x) == pytest.approx(0.0, abs=1e-12)
    # covariance scaled by 4: ||4C - C|| / ||C|| = 3
    assert M.cov_error(2 * x, x) == pytest.approx(3.0, rel=1e-12)


def _energy_1d_gaussians(mu: float, s: float) -> float:
    """2 E|X-Y| - E|X-X'| - E|Y-Y'| for N(0, s^2), N(mu, s^2): X - Y ~ N(mu, 2 s^2)."""
    sig = math.sqrt(2) * s
    e_xy = sig * math.sqrt(2 / math.pi) * math.exp(-mu * mu / (2 * sig * sig)) + mu * (1 - 2 * norm.cdf(-mu / sig))
    e_xx = 2 * s / math.sqrt(math.pi)
    return 2 * e_xy - 2 * e_xx


@pytest.mark.parametrize("mu", [0.5, 2.0])
def test_energy_distance_matches_closed_form_in_1d(mu):
    # quantile samples: an empirical measure with (nearly) no sampling noise, so the
    # V-statistic (the energy distance of the empirical measures) is tight
    x = norm.ppf((np.arange(3000) + 0.5) / 3000)
    y = mu + x
    exact = _energy_1d_gaussians(mu, 1.0)
    assert M.energy_distance(x, y) == pytest.approx(exact, rel=1e-4)
    # random samples: the unbiased (U-statistic) estimate, within its sampling error
    xr, yr = _rng(2).standard_normal(3000), mu + _rng(3).standard_normal(3000)
    assert M.energy_distance(xr, yr, unbiased=True) == pytest.approx(exact, abs=0.12)
    # the V-statistic differs by the (E|X-X'| + E|Y-Y'|)/n bias only
    v = M.energy_distance(x, y)
    assert v - M.energy_distance(x, y, unbiased=True) == pytest.approx(2 * (2 / math.sqrt(math.pi)) / 3000, rel=0.1)


def test_energy_distance_is_chunked_consistently():
    x, y = _rng(4).standard_normal((300, 2)), _rng(5).standard_normal((200, 2)) + 1
    assert M.energy_distance(x, y, chunk_elems=7) == pytest.approx(M.energy_distance(x, y), rel=1e-12)


def test_periodic_coordinates_are_wrapped():
    # two clouds either side of the cut at +-pi are close on the circle
    a = _rng(6).uniform(3.0, 3.1, size=(400, 1))
    b = a - 2 * math.pi + 0.05
    per = ((0, 2 * math.pi),)
    assert M.energy_distance(a, b, periodic=per) < 0.1
    assert M.energy_distance(a, b) > 5.0
    assert M.mean_error(a, b, periodic=per) == pytest.approx(0.05, abs=1e-9)
    assert M.sliced_w2(a, b, periodic=per) == pytest.approx(0.05, abs=1e-9)


def test_moments_of_a_cloud_across_the_references_antipode_are_not_split():
    # a blob at (3, 3) on the 2-torus, across both seams, against one at the origin: its mean is
    # (3, 3) away (wrapped differences) and its covariance its own; unrolled in the reference's
    # window it was split at +-pi (mean error 1.9 in a start-distribution run, covariance huge)
    per = ((0, 2 * math.pi), (1, 2 * math.pi))
    wrap = lambda z: (z + math.pi) % (2 * math.pi) - math.pi  # noqa: E731
    blob = wrap(3.0 + 0.2 * _rng(8).standard_normal((4000, 2)))
    ref = 0.3 * _rng(9).standard_normal((4000, 2))
    assert M.mean_error(blob, ref, periodic=per) == pytest.approx(3.0 * math.sqrt(2), abs=0.02)
    assert M.cov_error(blob, 0.2 / 0.3 * ref, periodic=per) < 0.1  # the same spread
    assert M.mean_error(ref, blob, periodic=per) == pytest.approx(M.mean_error(blob, ref, periodic=per))


def test_a_near_uniform_periodic_marginal_is_compared_in_one_window():
    # the heading on a ring is uniform and tied to the position: two windows cut it in two places,
    # and a ring run's covariance error went 0.08 -> 0.67 and its mean error 0.08 -> 1.4 with them
    per = ((2, 2 * math.pi),)
    wrap = lambda z: (z + math.pi) % (2 * math.pi) - math.pi  # noqa: E731

    def ring(seed, n=4000):
        rng = _rng(seed)
        ang = rng.uniform(-math.pi, math.pi, n)
        return np.c_[1.5 * np.cos(ang), 1.5 * np.sin(ang), wrap(ang + math.pi / 2 + 0.2 * rng.standard_normal(n))]

    a, b = ring(10), ring(11)
    assert M.mean_error(a, b, periodic=per) < 0.1
    assert M.cov_error(a, b, periodic=per) < 0.1


def _problem(target, d=2, obstacles=(), bounded=False):
    dom = SimpleNamespace(bounded=bounded, lower=(-3.0,) * d, upper=(3.0,) * d, periodic=())
    return SimpleNamespace(target=target, domain=dom, obstacles=obstacles, states=tuple("xyzw"[:d]))


def test_target_samples_fill_95_percent_ellipsoid():
    cov = np.array([[1.0, 0.6], [0.6, 0.5]])
    t = GaussianTarget(mean=(1.0, -1.0), cov=tuple(map(tuple, cov)))
    x = _rng(7).multivariate_normal(t.mean, cov, size=20000)
    out = M.target_set_metrics(_problem(t), x, dirac_radius=0.05)
    assert out["in_target"] == pytest.approx(0.95, abs=0.01)


def test_dirac_fractions():
    zero = ((0.0, 0.0), (0.0, 0.0))
    t = MixtureTarget(weights=(0.5, 0.5), means=((-1.0, 0.0), (1.0, 0.0)), covs=(zero, zero))
    x = np.array([[-1.0, 0.01], [1.02, 0.0], [1.0, 0.0], [0.0, 0.0]])
    out = M.target_set_metrics(_problem(t), x, dirac_radius=0.05)
    assert out["in_target"] == 0.75
    assert out["dirac_fraction"] == [0.25, 0.5]
    assert out["dirac_weight"] == [0.5, 0.5]
    assert M.is_degenerate(np.repeat(np.array(t.means), 50, axis=0))
    assert M.kde_kl_estimate(x, np.repeat(np.array(t.means), 50, axis=0)) is None


def test_uniform_target_and_obstacles():
    t = UniformTarget(lower=(-0.5, -0.5), upper=(0.5, 0.5))
    ball = Ball(dims=(0, 1), center=(2.0, 2.0), radius=0.5)
    box = Box(dims=(1,), lower=(-3.0,), upper=(-2.0,))
    p = _problem(t, obstacles=(ball, box), bounded=True)
    x = np.array([[0.0, 0.0], [2.1, 2.1], [0.0, -2.5], [4.0, 0.0]])
    assert M.target_set_metrics(p, x, dirac_radius=0.1)["in_target"] == 0.25
    assert M.inside_obstacle(p, x).tolist() == [False, True, True, False]
    assert M.outside_domain(p, x).tolist() == [False, False, False, True]


def test_compare_to_target_names_and_ratios():
    t = GaussianTarget(mean=(0.0, 0.0, 0.0), cov=tuple(map(tuple, np.eye(3))))
    p = _problem(t, d=3)
    target = _rng(8).standard_normal((400, 3))
    terminal = _rng(9).standard_normal((400, 3)) + 0.1
    start = _rng(10).standard_normal((400, 3)) * 2 + 1
    out = M.compare_to_target(p, terminal, start, target, plot_dims=[0, 1], dirac_radius=0.05)
    for name, r in M.DISTANCES.items():
        assert name in out and f"{name}_start" in out and r in out
    assert out["energy_ratio"] == pytest.approx(out["energy_distance"] / out["energy_distance_start"])
    assert out["energy_ratio"] < 0.2 and out["energy_ratio_plot"] < 0.2
    assert {"energy_distance_plot", "energy_distance_start_plot", "sliced_w2_ratio_plot", "kl_ratio_plot"} <= set(out)
    assert out["in_target"] > out["in_target_start"]
    assert out["in_obstacle_final"] == 0.0
