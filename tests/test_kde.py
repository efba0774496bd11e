"""Laws of the chunked Gaussian KDE (diffplan.numerics.kde)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import PROBLEMS

from diffplan.numerics.kde import GaussianKDE, bandwidth_factor, kde_kl, nonholonomic_score, obstacle_log_mass

F64 = torch.float64
STD = torch.tensor([1.0, 2.0], dtype=F64)


pytestmark = pytest.mark.usefixtures("one_thread")  # deterministic floats, fast small tensors


def _gauss(n: int, seed: int) -> torch.Tensor:
    return torch.randn(n, 2, dtype=F64, generator=torch.Generator().manual_seed(seed)) * STD


def test_a_cloud_of_two_points_in_float32_is_whitened():
    # a snapshot of a two-Dirac target: its covariance has rank 1, and in float32 the ridge of
    # 1e-10 of its scale is below the dtype's resolution (Cholesky failed: an internal error in train)
    x = torch.tensor([[-1.0, 0.0]] * 300 + [[1.0, 0.5]] * 700, dtype=torch.float32)
    kde = GaussianKDE(x)
    assert torch.isfinite(kde.W).all()
    # the whitened cloud's spread is 1 along the line through the two points
    z = (x - x.mean(0)) @ kde.W.T
    assert abs(float(z.std(0).norm()) - 1.0) < 1e-3
    assert torch.isfinite(kde.log_prob(torch.tensor([[0.0, 0.25]]))).all()


def _score_error(n: int) -> float:
    """Mean relative error of the KDE score of N(0, diag(1, 4)) particles at fixed queries."""
    q = _gauss(400, 99)
    true = -q / STD ** 2
    s = GaussianKDE(_gauss(n, 1)).score(q)
    return float((s - true).norm(dim=1).mean() / true.norm(dim=1).mean())


def test_score_approaches_the_analytic_score():
    e3, e4 = _score_error(1_000), _score_error(10_000)
    # Scott's bandwidth shrinks like N^(-1/6): the smoothing bias by a factor of ~2 over a decade
    assert e4 < 0.7 * e3, (e3, e4)
    assert e4 < 0.25


def test_log_prob_approaches_the_analytic_density():
    q = _gauss(400, 99)
    true = -0.5 * (q ** 2 / STD ** 2).sum(1) - math.log(2 * math.pi * 2.0)
    err = [float((GaussianKDE(_gauss(n, 1)).log_prob(q) - true).abs().mean()) for n in (1_000, 10_000)]
    assert err[1] < 0.7 * err[0], err


def test_chunking_gives_the_unchunked_answer():
    x = _gauss(700, 3)
    q = _gauss(333, 4)
    for per in ((), ((1, 7.0),)):
        whole = GaussianKDE(x, periodic=per)
        tiny = GaussianKDE(x, periodic=per, memory_mb=0.005)  # blocks of a few hundred entries
        for loo, pts in ((False, q), (True, x)):
            assert torch.allclose(tiny.log_prob(pts, loo), whole.log_prob(pts, loo), rtol=0, atol=1e-12)
            assert torch.allclose(tiny.score(pts, loo), whole.score(pts, loo), rtol=0, atol=1e-12)
        # kde_kl's per-snapshot fast path and the blocked path agree, values and gradients
        a = q.clone().requires_grad_(True)
        fast, slow = kde_kl(a, x, periodic=per), kde_kl(a, x, periodic=per, memory_mb=0.005)
        (g_fast,), (g_slow,) = torch.autograd.grad(fast, a), torch.autograd.grad(slow, a)
        assert float(abs(fast - slow).detach()) < 1e-12 and torch.allclose(g_fast, g_slow, atol=1e-12)


def test_the_points_side_is_built_once_and_kept_only_for_points_without_a_gradient():
    x, q = _gauss(400, 8), _gauss(50, 9)
    for per in ((), ((1, 7.0),)):
        kde = GaussianKDE(x, periodic=per)
        first = (kde.log_prob(q), kde.score(q), *kde.log_prob_and_score(q), kde.score(x, True))
        kept = kde._points_cache
        again = (kde.log_prob(q), kde.score(q), *kde.log_prob_and_score(q), kde.score(x, True))
        assert kept is not None and kde._points_cache is kept  # built at the first call, then reused
        fresh = [GaussianKDE(x, periodic=per) for _ in first]  # a new KDE at every call: built afresh
        ref = (fresh[0].log_prob(q), fresh[1].score(q), *fresh[2].log_prob_and_score(q), fresh[4].score(x, True))
        for a, b, c in zip(first, again, ref):
            assert torch.equal(a, b) and torch.equal(a, c)
        # points with a gradient (a loss through the KDE) keep nothing: the gradient of two
        # evaluations is twice one's
        pts = x.clone().requires_grad_(True)
        kde = GaussianKDE(pts, periodic=per)
        (g2,) = torch.autograd.grad(kde.log_prob(q).sum() + kde.log_prob(q).sum(), pts)
        assert getattr(kde, "_points_cache", None) is None
        pts1 = x.clone().requires_grad_(True)
        (g1,) = torch.autograd.grad(GaussianKDE(pts1, periodic=per).log_prob(q).sum(), pts1)
        assert torch.allclose(g2, 2 * g1, rtol=1e-12, atol=0) and g1.abs().sum() > 0


def test_matches_the_explicit_formula_and_leave_one_out():
    x = _gauss(50, 5)
    kde = GaussianKDE(x, bandwidth=0.3)
    d2 = ((x[:, None] - x[None]) ** 2).sum(-1)
    K = torch.exp(-d2 / (2 * 0.3 ** 2)) / (2 * math.pi * 0.3 ** 2)
    assert torch.allclose(kde.log_prob(x), torch.log(K.mean(1)), atol=1e-12)
    K_loo = K.clone().fill_diagonal_(0)
    assert torch.allclose(kde.log_prob(x, leave_one_out=True), torch.log(K_loo.sum(1) / 49), atol=1e-12)
    # leave-one-out score: sum_j w_j (X_j - x_i) / h^2 over j != i
    w = K_loo / K_loo.sum(1, keepdim=True)
    score = (w @ x - x) / 0.3 ** 2
    assert torch.allclose(kde.score(x, leave_one_out=True), score, atol=1e-10)
    # the first B points: the same rows as with all of them (each still leaves itself out)
    assert torch.allclose(kde.score(x[:10], leave_one_out=True), score[:10], atol=1e-10)
    assert torch.allclose(kde.log_prob(x[:10], leave_one_out=True), torch.log(K_loo.sum(1) / 49)[:10], atol=1e-12)
    with pytest.raises(ValueError, match="leave_one_out"):
        kde.score(torch.cat([x, x[:1]]), leave_one_out=True)


def test_score_is_the_gradient_of_log_prob_with_whitening():
    x = _gauss(300, 6) @ torch.tensor([[1.0, 0.6], [0.0, 1.0]], dtype=F64)  # correlated
    kde = GaussianKDE(x, bandwidth="silverman")
    q = _gauss(20, 7).requires_grad_(True)
    (g,) = torch.autograd.grad(kde.log_prob(q).sum(), q)
    assert torch.allclose(kde.score(q.detach()), g, atol=1e-10)


def test_periodic_coordinate_wraps():
    P = 2 * math.pi
    g = torch.Generator().manual_seed(8)
    x = torch.stack([torch.randn(400, generator=g, dtype=F64),
                     torch.remainder(3.0 + math.pi + 0.4 * torch.randn(400, generator=g, dtype=F64), P) - math.pi], 1)
    q = torch.stack([torch.zeros(50, dtype=F64), torch.linspace(-math.pi, math.pi, 50, dtype=F64)], 1)
    kde = GaussianKDE(x, bandwidth=0.3, periodic=((1, P),))
    # a rotation of the angle (points and queries alike) changes nothing
    rot = lambda y, a: torch.stack([y[:, 0], torch.remainder(y[:, 1] + a + math.pi, P) - math.pi], 1)  # noqa: E731
    kde_rot = GaussianKDE(rot(x, 1.7), bandwidth=0.3, periodic=((1, P),))
    assert torch.allclose(kde_rot.log_prob(rot(q, 1.7)), kde.log_prob(q), atol=1e-10)
    assert torch.allclose(kde_rot.score(rot(q, 1.7)), kde.score(q), atol=1e-10)
    # the cloud straddles +-pi: the angle's factor is the von Mises kernel, whose exponent is the
    # squared chord (P/pi)^2 sin^2(pi u / P) of the wrapped difference u, normalised by P e^-k I0(k)
    u = q[:, None] - x[None]
    chord2 = u[..., 0] ** 2 + (P / math.pi) ** 2 * torch.sin(math.pi * u[..., 1] / P) ** 2
    kap = (P / math.pi) ** 2 / (4 * 0.3 ** 2)  # the exponent is -kap (1 - cos(2 pi u / P))
    norm = math.sqrt(2 * math.pi) * 0.3 * P * float(torch.special.i0e(torch.tensor(kap, dtype=F64)))
    K = torch.exp(-chord2 / (2 * 0.3 ** 2)) / norm
    assert torch.allclose(kde.log_prob(q), torch.log(K.mean(1)), atol=1e-10)
    # its score is the derivative of that log density (also across the cut)
    qq = q.clone().requires_grad_(True)
    uu = qq[:, None] - x[None]
    lp = torch.log((torch.exp(-(uu[..., 0] ** 2 + (P / math.pi) ** 2 * torch.sin(math.pi * uu[..., 1] / P) ** 2)
                              / (2 * 0.3 ** 2)) / norm).mean(1))
    (g,) = torch.autograd.grad(lp.sum(), qq)
    assert torch.allclose(kde.score(q), g, atol=1e-9)
    # a narrow kernel is the wrapped Gaussian: normalised like one
    narrow = GaussianKDE(x, bandwidth=0.05, periodic=((1, P),))
    grid = torch.stack(torch.meshgrid(torch.linspace(-6, 6, 241, dtype=F64),
                                      torch.linspace(-math.pi, math.pi, 241, dtype=F64)[:-1], indexing="ij"), -1)
    mass = float(narrow.log_prob(grid.reshape(-1, 2)).exp().sum()) * (12 / 240) * (P / 240)
    assert mass == pytest.approx(1.0, abs=2e-3)
    edge = torch.tensor([[0.0, -math.pi + 0.05]], dtype=F64)
    assert float(kde.log_prob(edge)) > float(GaussianKDE(x, bandwidth=0.3).log_prob(edge)) + 0.5
    # rule bandwidths whiten the angle by its circular spread: still rotation invariant
    a, b = GaussianKDE(x, periodic=((1, P),)), GaussianKDE(rot(x, 1.7), periodic=((1, P),))
    assert torch.allclose(b.log_prob(rot(q, 1.7)), a.log_prob(q), atol=1e-8)


@pytest.mark.parametrize("d", [1, 2])
@pytest.mark.parametrize("bandwidth", ["scott", 0.3])
def test_a_kde_on_a_torus_integrates_to_one(d, bandwidth):
    # every coordinate wraps: no linear coordinate carries the kernel's constant columns (they were
    # empty once, and the density came out e^kappa per coordinate too large: 66910 for d = 1, h = 0.3)
    P = 2 * math.pi
    g = torch.Generator().manual_seed(11)
    x = torch.remainder(0.5 * torch.randn(300, d, generator=g, dtype=F64) + 3.0 + math.pi, P) - math.pi
    per = tuple((k, P) for k in range(d))
    kde = GaussianKDE(x, bandwidth=bandwidth, periodic=per)
    n = 240
    a = torch.linspace(-math.pi, math.pi, n + 1, dtype=F64)[:-1] + P / (2 * n)
    grid = torch.stack(torch.meshgrid(*([a] * d), indexing="ij"), -1).reshape(-1, d)
    assert float(kde.log_prob(grid).exp().sum()) * (P / n) ** d == pytest.approx(1.0, abs=1e-3)
    # so the KL of the uniform law on the torus to this cloud is large and positive, and of two
    # draws of one law near zero
    u = (torch.rand(1000, d, generator=g, dtype=F64) - 0.5) * P
    assert float(kde_kl(u, x, periodic=per)) > 0.5
    y = torch.remainder(0.5 * torch.randn(300, d, generator=g, dtype=F64) + 3.0 + math.pi, P) - math.pi
    assert abs(float(kde_kl(y, x, periodic=per))) < 0.1


def test_nonholonomic_score_projects_on_the_input_fields():
    class Unicycle:
        m = 2

        def inputs(self, x):
            G = torch.zeros(x.shape[0], 3, 2, dtype=x.dtype)
            G[:, 0, 0], G[:, 1, 0], G[:, 2, 1] = torch.cos(x[:, 2]), torch.sin(x[:, 2]), 1.0
            return G

    x = torch.randn(200, 3, dtype=F64, generator=torch.Generator().manual_seed(9))
    kde = GaussianKDE(x)
    s = kde.score(x)
    ns = nonholonomic_score(kde, Unicycle(), x)
    assert torch.allclose(ns[:, 0], torch.cos(x[:, 2]) * s[:, 0] + torch.sin(x[:, 2]) * s[:, 1])
    assert torch.allclose(ns[:, 1], s[:, 2])


def test_kde_kl_separates_clouds_and_is_differentiable():
    g = torch.Generator().manual_seed(10)
    a = torch.randn(400, 2, dtype=F64, generator=g)
    b = torch.randn(400, 2, dtype=F64, generator=g)
    far = b + 3.0
    same, apart = float(kde_kl(a, b)), float(kde_kl(a, far))
    assert abs(same) < 0.1 and apart > 3.0  # KL(N(0,I) || N(3,I)) = 9 / 2 ... smoothed
    q = a.clone().requires_grad_(True)
    kde_kl(q, far).backward()
    # the gradient of KL(Q || R) moves Q towards R: descending it increases the mean
    assert float(-q.grad.sum(0).mean()) > 0
    # stacks of snapshots give one value each
    stack = kde_kl(torch.stack([a, a]), torch.stack([b, far]))
    assert stack.shape == (2,) and torch.allclose(stack, torch.tensor([same, apart], dtype=F64))


def test_the_nonnegative_kl_estimate_never_goes_below_zero_and_tracks_the_kl():
    """The time-resolved series' estimate, mean of w - 1 - log w: for two draws of one law the
    paper's estimate goes negative on some seeds; this one is >= 0 on every seed, by construction."""
    plain, nonneg = [], []
    for seed in range(12):
        g = torch.Generator().manual_seed(100 + seed)
        a, b = (torch.randn(300, 2, dtype=F64, generator=g) for _ in range(2))
        plain.append(float(kde_kl(a, b)))
        nonneg.append(float(kde_kl(a, b, nonnegative=True)))
    # measured: plain -0.017 to 0.012, this one 0.027 to 0.175 (biased up by mean(w) - 1 at 300 points)
    assert min(plain) < 0 < min(nonneg) and max(nonneg) < 0.35
    # N(0, I) against N(1.5 e1, I): KL = 1.125; measured 1.13 plain, 1.47 this one
    g = torch.Generator().manual_seed(7)
    a = torch.randn(2000, 2, dtype=F64, generator=g)
    b = torch.randn(2000, 2, dtype=F64, generator=g) + torch.tensor([1.5, 0.0], dtype=F64)
    assert 0.9 < float(kde_kl(a, b, nonnegative=True)) < 2.0 and 0.8 < float(kde_kl(a, b)) < 1.5


def test_bandwidth_rules():
    assert bandwidth_factor("scott", 10_000, 2) == pytest.approx(10_000 ** (-1 / 6))
    assert bandwidth_factor("silverman", 100, 1) == pytest.approx((4 / 300) ** 0.2)
    with pytest.raises(ValueError, match="bandwidth"):
        GaussianKDE(_gauss(10, 0), bandwidth=-1.0)


def test_a_kernel_whitened_within_groups_has_the_modes_own_spread_and_a_closer_score():
    """Two modes 6 apart, each N(., 0.05 I) (x wrapping on a circle too): whitened by the whole
    cloud, the kernel in x is as wide as the distance between them; by the pooled covariance
    within the modes, their own width. The grouped estimate's score is then closer to the exact one."""
    g = torch.Generator().manual_seed(0)
    n = 4000
    lab = (torch.rand(n, generator=g) < 2 / 3).long()
    centre = torch.stack([torch.where(lab == 1, -3.0, 3.0), torch.zeros(n)], 1).double()
    x = centre + math.sqrt(0.05) * torch.randn(n, 2, generator=g, dtype=torch.float64)
    plain = GaussianKDE(x, bandwidth="scott")
    grouped = GaussianKDE(x, bandwidth="scott", groups=lab)
    cov_of = lambda k: torch.linalg.inv(k.W.T @ k.W)  # noqa: E731  W Sigma W^T = I
    assert float(cov_of(plain)[0, 0]) == pytest.approx(0.05 + 9 * 8 / 9, rel=0.05)  # 0.05 + the modes' spread
    assert np.diag(cov_of(grouped).numpy()) == pytest.approx([0.05, 0.05], rel=0.06)
    q = x[:500]
    exact = -(q - centre[:500]) / 0.05  # the modes do not overlap
    err = lambda k: float((k.score(q, leave_one_out=True) - exact).norm(dim=1).mean())  # noqa: E731
    assert err(grouped) < 0.7 * err(plain)  # 0.54 times measured
    # a periodic coordinate is centred on each group's circular mean: one mode at 0, one across the seam at pi
    y = x.clone()
    y[:, 1] = torch.remainder(y[:, 1] + torch.where(lab == 1, math.pi, 0.0) + math.pi, 2 * math.pi) - math.pi
    per = GaussianKDE(y, bandwidth="scott", periodic=((1, 2 * math.pi),), groups=lab)
    assert 1 / float(per.W[1, 1]) ** 2 == pytest.approx(0.05, rel=0.06)


def test_bandwidth_scale_narrows_the_kernel_and_its_bias():
    """The KDE of N(0, 1) with kernel N(0, h^2) is N(0, 1 + h^2) in expectation: its score at x
    is -x / (1 + h^2), so scale 0.5 (h = 0.25 from 0.5) moves it from -0.8 x to -0.94 x."""
    pts = torch.randn(50_000, 1, dtype=F64, generator=torch.Generator().manual_seed(3))
    x = torch.linspace(-1.0, 1.0, 41, dtype=F64).unsqueeze(1)
    for scale, slope in ((1.0, 1 / 1.25), (0.5, 1 / 1.0625)):
        kde = GaussianKDE(pts, bandwidth=0.5, scale=scale)
        assert kde.h == pytest.approx(0.5 * scale)
        fitted = float(-(kde.score(x) * x).sum() / (x * x).sum())  # least-squares slope
        assert fitted == pytest.approx(slope, abs=0.03)
    rule = GaussianKDE(pts, bandwidth="scott", scale=0.6)
    assert rule.h == pytest.approx(0.6 * bandwidth_factor("scott", 50_000, 1))
    with pytest.raises(ValueError, match="scale"):
        GaussianKDE(pts, scale=0.0)


# ------------------------------------------------------------------ near the walls
def _box_mass(kde, x, lower, upper):
    """log C(x) from scipy's normal CDF, independently of `wall_correction`."""
    from scipy.stats import norm

    Winv = np.linalg.inv(kde.W.double().numpy())
    sd = np.sqrt(np.diag(Winv @ Winv.T)) * kde.h
    out = np.zeros(len(x))
    for i in range(x.shape[1]):
        if i in kde.periodic:
            continue
        out += np.log(norm.cdf((upper[i] - x[:, i]) / sd[i]) - norm.cdf((lower[i] - x[:, i]) / sd[i]))
    return out


def test_the_wall_correction_is_the_log_kernel_mass_in_the_box_and_its_gradient():
    gen = torch.Generator().manual_seed(3)
    pts = torch.rand(500, 3, generator=gen, dtype=torch.float64) * 2 - 1
    kde = GaussianKDE(pts, periodic=((2, 2.0),))  # the third coordinate wraps: no walls there
    lo, hi = [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]
    x = torch.tensor([[-1.0, 0.0, 0.9], [0.93, 0.99, -1.0], [0.0, 0.1, 0.0], [-0.7, 1.0, 0.5]], dtype=torch.float64)
    logc, grad = kde.wall_correction(x, lo, hi)
    assert logc.numpy() == pytest.approx(_box_mass(kde, x.numpy(), lo, hi), rel=1e-10, abs=1e-12)
    eps = 1e-6  # the gradient by central differences
    fd = torch.stack([(kde.wall_correction(x + eps * e, lo, hi)[0] - kde.wall_correction(x - eps * e, lo, hi)[0])
                      / (2 * eps) for e in torch.eye(3, dtype=torch.float64)], 1)
    assert torch.allclose(grad, fd, rtol=1e-6, atol=1e-8)
    assert torch.all(grad[:, 2] == 0)  # the wrapping coordinate has no walls


def test_renormalised_at_the_walls_the_score_of_a_uniform_cloud_is_near_zero():
    # uniform on the square: the true score is 0 everywhere; the plain KDE's points inwards at a wall
    gen = torch.Generator().manual_seed(0)
    pts = torch.rand(4000, 2, generator=gen, dtype=torch.float64) * 2 - 1
    kde = GaussianKDE(pts)
    edge = torch.tensor([[-1.0, 0.0], [1.0, 0.3], [0.2, -1.0], [-0.5, 0.98]], dtype=torch.float64)
    inward = torch.tensor([[1.0, 0], [-1, 0], [0, 1], [0, -1]], dtype=torch.float64)
    plain = kde.score(edge)
    fixed = plain - kde.wall_correction(edge, [-1, -1], [1, 1])[1]
    assert torch.all((plain * inward).sum(1) > 4.0)  # about 0.8 / (h sigma): 5 to 5.6 measured
    assert float(fixed.norm(dim=1).max()) < 1.5  # sampling noise of 4000 points: 0.2 to 1.1 measured
    # far from every wall it changes nothing: a tight cloud in the middle
    mid = GaussianKDE(0.05 * torch.randn(500, 2, generator=gen, dtype=torch.float64))
    logc, grad = mid.wall_correction(torch.zeros(3, 2, dtype=torch.float64), [-1, -1], [1, 1])
    assert float(logc.abs().max()) < 1e-12 and float(grad.abs().max()) < 1e-10


def test_the_obstacle_correction_is_the_kernel_mass_beyond_a_flat_face_and_its_gradient():
    """A box obstacle's face is flat: the mass outside it is a normal CDF of the distance, exactly;
    the gradient is the central differences'; a kernel far from every obstacle is untouched."""
    from scipy.stats import norm

    from diffplan.geometry.shapes import Ball, Box

    gen = torch.Generator().manual_seed(5)
    kde = GaussianKDE(torch.rand(400, 3, generator=gen, dtype=torch.float64) * 2 - 1)
    sd = kde.kernel_sd
    wall = Box(dims=(0, 1), lower=(0.5, -10.0), upper=(10.0, 10.0))  # x > 0.5: a flat face facing -x
    x = torch.tensor([[0.45, 0.0, 0.2], [0.3, 0.5, -0.4], [-0.9, 0.1, 0.0]], dtype=torch.float64)
    logc, grad = kde.wall_correction(x, [-np.inf] * 3, [np.inf] * 3, (wall,))
    want = norm.logcdf((0.5 - x[:, 0].numpy()) / float(sd[0]))
    assert logc.numpy() == pytest.approx(want, rel=1e-10, abs=1e-12)
    disc = Ball(dims=(0, 1), center=(0.0, 0.0), radius=0.4)
    obs = (wall, disc)
    y = torch.tensor([[0.41, 0.1, 0.0], [-0.3, -0.35, 0.5], [0.0, 0.47, 0.3]], dtype=torch.float64)
    eps = 1e-6
    lo, hi = [-np.inf] * 3, [np.inf] * 3

    def f(z):
        return kde.wall_correction(z, lo, hi, obs)[0]

    fd = torch.stack([(f(y + eps * e) - f(y - eps * e)) / (2 * eps) for e in torch.eye(3, dtype=torch.float64)], 1)
    # the normal and its width held fixed: exact for the flat face; at the disc the dropped terms are
    # those of the normal's turning, small next to phi / Phi where the mass is cut
    assert torch.allclose(kde.wall_correction(y, lo, hi, obs)[1], fd, rtol=0.05, atol=1e-3)
    far = kde.wall_correction(torch.tensor([[-3.0, -3.0, 0.0]], dtype=torch.float64), lo, hi, obs)
    assert float(far[0].abs().max()) < 1e-12 and float(far[1].abs().max()) < 1e-10


def test_a_box_obstacles_kernel_mass_is_exact_at_its_corners_and_through_a_thin_wall():
    """A box's mass outside is 1 - prod of the kernel's marginal masses in its intervals: at a corner
    (where a flat face at the nearest face would cut off half the kernel) and beside a wall thinner
    than the kernel (whose far side gives mass back) it is the Monte Carlo mass of independent
    coordinates, and its gradient is the autograd one of its own formula."""
    from diffplan.geometry.shapes import Box

    wall = Box(dims=(0, 1), lower=(0.0, 0.0), upper=(0.2, 1.0))  # thinner than the kernel in x
    sd = torch.tensor([0.25, 0.3], dtype=torch.float64)
    x = torch.tensor([[-0.1, 1.1], [-0.05, 0.5], [0.1, 0.5], [0.3, -0.2]], dtype=torch.float64, requires_grad=True)
    logc, grad = obstacle_log_mass(x, (wall,), {}, sd)
    z = torch.randn(400_000, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * sd
    for i, xi in enumerate(x.detach()):
        pts = xi + z
        outside = 1.0 - ((pts > 0.0) & (pts < torch.tensor([0.2, 1.0], dtype=torch.float64))).all(1).double().mean()
        assert float(logc[i].detach().exp()) == pytest.approx(float(outside), abs=3e-3)
    # beside the thin wall and at its corner more than half of the kernel stays outside
    assert float(logc[0].detach().exp()) > 0.8 and float(logc[1].detach().exp()) > 0.6
    assert torch.allclose(torch.autograd.grad(logc.sum(), x)[0], grad, atol=1e-12)


def test_renormalised_at_a_disc_the_score_of_a_uniform_cloud_around_it_is_near_zero():
    # uniform on the square minus a disc: the true score is 0 outside the disc; the plain KDE's
    # points away from the disc at its surface, since its kernels lose their mass inside
    from diffplan.geometry.shapes import Ball

    gen = torch.Generator().manual_seed(1)
    pts = torch.rand(12000, 2, generator=gen, dtype=torch.float64) * 6 - 3
    pts = pts[pts.norm(dim=1) > 1.0]
    kde = GaussianKDE(pts)
    ang = torch.linspace(0, 2 * np.pi, 9, dtype=torch.float64)[:-1]
    out = torch.stack([ang.cos(), ang.sin()], 1)  # the outward normals
    edge = 1.02 * out
    plain = kde.score(edge)
    fixed = plain - kde.wall_correction(edge, [-3, -3], [3, 3], (Ball(dims=(0, 1), center=(0.0, 0.0),
                                                                       radius=1.0),))[1]
    away = (plain * out).sum(1)
    assert torch.all(away > 1.0), away  # 1.5 to 1.64 measured
    # -0.05 to -0.20 measured (a flat face's correction, without the disc's curvature term: -0.35 to -0.50)
    assert float((fixed * out).sum(1).abs().max()) < 0.25 * float(away.min()), (fixed * out).sum(1)


@pytest.mark.parametrize("name, seed, extent, x, t", [
    # two discs: 0.07 off the first, beside the second, far from both; moved 0.23, 0.60 and 2.7e-4 measured
    ("unicycle_obstacles", 2, (3.0, 3.0, math.pi), [[0.0, 1.13, 0.3], [0.1, -1.15, -1.0], [-2.0, 0.0, 0.5]], 4.0),
    # a box (`Box.kernel_log_mass`): beside a face, at a corner, far; moved 1.10, 0.57 and 1.4e-4 measured
    ("plane_box", 3, (3.0, 3.0), [[-0.45, 0.0], [0.45, 1.55], [-2.5, 0.0]], 10.0),
])
def test_the_kde_law_renormalised_at_the_obstacles_is_the_exported_modules_law(name, seed, extent, x, t):
    """The `kde` law with `train.walls: renormalize` carries the obstacles' term, in process and in
    the exported module (its erf in float32) alike, and near an obstacle that term is what moves it."""
    from diffplan.numerics.system import compile_system
    from diffplan.problem.loader import load_problem
    from diffplan.stages.export.law import KDELaw
    from diffplan.stages.train.common import _kde_walls
    from diffplan.stages.train.kde_control import KDEController

    problem = load_problem(PROBLEMS / f"{name}.yaml", ["train.algorithm=kde", "train.walls=renormalize"])
    system = compile_system(problem)
    gen = torch.Generator().manual_seed(seed)
    box = torch.tensor(extent, dtype=torch.float64)
    pts = (torch.rand(6000, len(extent), generator=gen, dtype=torch.float64) * 2 - 1) * box
    free = torch.ones(len(pts), dtype=torch.bool)
    for ob in problem.obstacles:
        free &= ~ob.contains(pts[:, list(ob.dims)])
    snaps = pts[free][:4000].reshape(2, 2000, len(extent)).numpy()  # two snapshots, uniform on the free set
    walls = _kde_walls(problem)
    assert len(walls[2]) == len(problem.obstacles)

    def law(w):
        return KDEController(system, [0.0, problem.horizon], snaps, problem.horizon, bandwidth="scott",
                             periodic=problem.periods, memory_mb=64, walls=w)

    ctrl, box_only = law(walls), law((*walls[:2], ()))
    x = torch.tensor(x, dtype=torch.float64)
    u = ctrl.evaluate(t, x)
    module = KDELaw(ctrl, torch.float64)
    # float32 kernel sums in process, float64 in the module: 1.0e-6 (discs), 3.4e-6 (box) apart measured
    assert float((module(torch.full((3,), t, dtype=torch.float64), x) - u).abs().max()) < 1e-5
    moved = (u - box_only.evaluate(t, x)).norm(dim=1)
    assert float(moved[:2].min()) > 0.1 and float(moved[2]) < 1e-3, moved


def test_the_score_targets_group_a_mixtures_particles_by_the_component_they_start_at():
    from types import SimpleNamespace

    from diffplan.pipeline.registry import _algorithm
    from diffplan.problem.loader import load_problem_text
    from diffplan.stages.train.score import kde_groups

    text = """
states: [x, y]
controls: [u, v]
dynamics: {inputs: {u: [1, 0], v: [0, 1]}}
domain: {box: {x: [-2, 2], y: [-2, 2]}}
target: {mixture: [{weight: 2, mean: [-1, 0], cov: 0.05}, {mean: [1, 0.5], cov: 0.05}]}
horizon: 1.0
dt: 0.05
"""
    p = load_problem_text(text)
    start = np.array([[-1.1, 0.1], [0.9, 0.4], [-0.2, 0.0], [0.3, 0.3]])
    later = np.zeros_like(start)  # the labels come from the first snapshot alone
    forward = SimpleNamespace(times=np.array([0.0, 0.5]), particles=np.stack([start, later]))
    assert kde_groups(p, forward).tolist() == [0, 1, 0, 1]
    assert _algorithm(p)["kde_groups"] == "mixture components"
    mixture = "target: {mixture: [{weight: 2, mean: [-1, 0], cov: 0.05}, {mean: [1, 0.5], cov: 0.05}]}"
    one = load_problem_text(text.replace(mixture, "target: {gaussian: {mean: [0, 0], cov: 0.05}}"))
    assert kde_groups(one, forward) is None and "kde_groups" not in _algorithm(one)
    # the `kde` law and the handover's field (one builder) whiten their snapshots the same way
    from diffplan.numerics.system import compile_system
    from diffplan.stages.train.stage import _kde_controller

    law = _kde_controller(p, compile_system(p), forward, "cpu", None, 1.0)
    assert law.groups.tolist() == [0, 1, 0, 1]
    assert torch.equal(law._kde(0).W, GaussianKDE(torch.as_tensor(start, dtype=torch.float32),
                                                  groups=law.groups).W)
    assert _kde_controller(one, compile_system(one), forward, "cpu", None, 1.0).groups is None
