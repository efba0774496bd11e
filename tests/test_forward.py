"""The forward stage: laws of the forward SDE (stationarity of p_n, the Stratonovich correction,
exact LTI marginals), the artifact, determinism."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import PROBLEMS
from scipy import stats

from diffplan.errors import StageError
from diffplan.geometry.free_set import Geometry
from diffplan.numerics.distributions.laws import noise_distribution
from diffplan.numerics.system import compile_system
from diffplan.problem.loader import load_problem, load_problem_text
from diffplan.solvers.sde import euler_maruyama, euler_maruyama_step
from diffplan.stages.forward.stage import forward_sde, load_forward, resolve_process, run_forward, snapshot_steps

pytestmark = pytest.mark.usefixtures("one_thread")  # the bit-for-bit comparisons repeat

P_MIN = 1e-4  # a correct scheme passes every test at this level; the broken variants give p ~ 0

SQUARE = """
states: [x, y]
controls: [u, v]
dynamics: {inputs: {u: [1, 0], v: [0, 1]}}
domain: {box: {x: [-1, 1], y: [-1, 1]}}
%s
target: {gaussian: {mean: [0.8, 0.8], cov: 0.1}}
noise: {uniform: {}}
horizon: 1.0
dt: 0.01
train: {algorithm: kl}
"""
DISC = "obstacles: [{ball: {center: {x: 0, y: 0}, radius: 0.5}}]"


def run_sde(problem, steps, dt, n, seed=0, process=None, boundary=None, **kw):
    """Start from p_n (n draws) and simulate; float64."""
    system = compile_system(problem)
    geo = Geometry.from_problem(problem)
    gen = torch.Generator().manual_seed(seed)
    x0 = noise_distribution(problem, geo).sample(n, gen)
    sde = forward_sde(problem, system, process, **kw)
    x, _ = euler_maruyama(sde, x0, steps, dt, gen, geometry=geo, boundary=boundary)
    return x.numpy(), geo


def same_law_pvalue(x: np.ndarray, ref: np.ndarray, lower, upper, bins=6) -> float:
    """Smallest p-value of 2-sample KS per coordinate and cell chi-square per pair (Bonferroni)."""
    d = x.shape[1]
    ps = [stats.ks_2samp(x[:, j], ref[:, j]).pvalue for j in range(d)]
    for i in range(d):
        for j in range(i + 1, d):
            rng = [[lower[i], upper[i]], [lower[j], upper[j]]]
            h1 = np.histogram2d(x[:, i], x[:, j], bins=bins, range=rng)[0].ravel()
            h2 = np.histogram2d(ref[:, i], ref[:, j], bins=bins, range=rng)[0].ravel()
            keep = (h1 + h2) > 0
            ps.append(stats.chi2_contingency(np.stack([h1[keep], h2[keep]]))[1])
    return min(ps) * len(ps)


def reference(problem, n, seed=12345):
    return noise_distribution(problem).sample(n, torch.Generator().manual_seed(seed)).numpy()


def clamp(geo):
    lo, hi = torch.as_tensor(geo.lower), torch.as_tensor(geo.upper)
    return lambda a, b: (torch.minimum(torch.maximum(b, lo), hi), torch.zeros(len(b), dtype=torch.bool))


# ------------------------------------------------------------------ stationarity
def test_uniform_on_a_box_is_stationary_and_clamping_is_not():
    p = load_problem_text(SQUARE % "")
    x, geo = run_sde(p, 100, 0.01, 20_000)
    assert bool(geo.contains(torch.as_tensor(x)).all())
    ref = reference(p, 20_000)
    assert same_law_pvalue(x, ref, geo.lower, geo.upper) > P_MIN
    xc, _ = run_sde(p, 100, 0.01, 20_000, boundary=clamp(geo))
    assert same_law_pvalue(xc, ref, geo.lower, geo.upper) < P_MIN


def test_uniform_on_a_box_minus_a_disc_is_stationary():
    p = load_problem_text(SQUARE % DISC)
    x, geo = run_sde(p, 100, 0.01, 20_000)
    assert bool(geo.contains(torch.as_tensor(x)).all())
    ref = reference(p, 20_000)
    assert same_law_pvalue(x, ref, geo.lower, geo.upper, bins=8) > P_MIN

    def project(a, b):  # a wrong reflection: put particles that entered the disc onto its surface
        b, _ = clamp(geo)(a, b)
        r = b.norm(dim=1, keepdim=True)
        return torch.where(r < 0.5, b / r * 0.5, b), r[:, 0] < 0.5

    xw, _ = run_sde(p, 100, 0.01, 20_000, boundary=project)
    assert same_law_pvalue(xw, ref, geo.lower, geo.upper, bins=8) < P_MIN


def test_five_d_system_keeps_uniform_noise_and_needs_the_correction():
    """Algorithm 2's forward SDE has p_n stationary: only with the Ito correction (0, 0, 0, x2, x3),
    and only with the reflection along the noise's conormal G G^T n (a plain mirror is biased)."""
    p = load_problem(PROBLEMS / "five_d_bilinear.yaml", ["train.algorithm=score"])
    assert resolve_process(p) == "system"
    n, steps = 6_000, 50
    ref = reference(p, n)
    lo, hi = p.domain.lower, p.domain.upper
    x, geo = run_sde(p, steps, 0.01, n)
    assert bool(geo.contains(torch.as_tensor(x)).all())
    assert same_law_pvalue(x, ref, lo, hi) > P_MIN
    x_nocorr, _ = run_sde(p, steps, 0.01, n, correction=False)
    assert same_law_pvalue(x_nocorr, ref, lo, hi) < P_MIN
    x_mirror, _ = run_sde(p, steps, 0.01, n, conormal=False)
    assert same_law_pvalue(x_mirror, ref, lo, hi) < P_MIN


# ------------------------------------------------------- the Stratonovich correction
ONE_D = """
states: [x]
controls: [u]
dynamics: {inputs: {u: [x]}}
domain: {unbounded: true}
target: {gaussian: {mean: [1], cov: 0}}
noise: forward
horizon: 1.0
dt: 0.01
train: {algorithm: score}
"""


def test_geometric_brownian_motion_in_stratonovich_form():
    """dX = sqrt(2) X o dW: X_t = X_0 exp(sqrt(2) W_t), E[X_1] = e (without the correction: 1)."""
    p = load_problem_text(ONE_D)
    system = compile_system(p)
    n = 40_000
    for correction, expected in ((True, math.e), (False, 1.0)):
        sde = forward_sde(p, system, "system", correction=correction, shaping=False)
        x0 = torch.ones(n, 1, dtype=torch.float64)
        x, _ = euler_maruyama(sde, x0, 100, 0.01, torch.Generator().manual_seed(0))
        se = math.sqrt(math.exp(4) - math.exp(2)) / math.sqrt(n)
        if correction:
            assert abs(x.mean().item() - math.e) < 4 * se + 0.015  # Euler bias (1.01)^100 = 2.705
            assert x.log().mean().item() == pytest.approx(0.0, abs=0.03)  # E[sqrt(2) W_1] = 0
        else:
            assert abs(x.mean().item() - math.e) > 20 * se


def heun_stratonovich(problem, x, steps, dt, gen):
    """Reference: Heun's scheme for the Stratonovich SDE dX = b_s dt + sqrt(2) G o dW."""
    system = compile_system(problem)
    strat = forward_sde(problem, system, "system", correction=False)  # drift without the correction
    for _ in range(steps):
        w = torch.randn(x.shape[0], system.m, generator=gen, dtype=x.dtype)
        inc0 = euler_maruyama_step(strat, x.T, w.T, dt, torch.empty_like(x.T)).T - x
        xt = x + inc0
        x = x + 0.5 * (inc0 + euler_maruyama_step(strat, xt.T, w.T, dt, torch.empty_like(x.T)).T - xt)
    return x


def test_five_d_ito_form_matches_a_fine_heun_stratonovich_scheme():
    text = (PROBLEMS / "five_d_bilinear.yaml").read_text()
    p = load_problem_text(text.replace("box: {x1: [-4, 4], x2: [-4, 4], x3: [-4, 4], x4: [-4, 4], x5: [-4, 4]}",
                                       "unbounded: true").replace("noise: {uniform: {}}", "noise: forward"),
                          overrides=["train.algorithm=score"])
    system = compile_system(p)
    n, T = 10_000, 1.0
    gen = torch.Generator().manual_seed(0)
    x0 = torch.tensor([0.0, 1.0, 1.0, 0.0, 0.0], dtype=torch.float64) + 0.3 * torch.randn(n, 5, generator=gen, dtype=torch.float64)
    ref = heun_stratonovich(p, x0.clone(), 200, T / 200, torch.Generator().manual_seed(1))
    ref = ref.numpy()
    tol_mean = 5 * ref.std(0) / math.sqrt(n)
    sd = ref.std(0)
    tol_cov = 0.12 * np.outer(sd, sd)  # Monte Carlo and Euler error; the missing correction is ~0.5
    for correction in (True, False):
        sde = forward_sde(p, system, "system", correction=correction)
        x, _ = euler_maruyama(sde, x0.clone(), 50, T / 50, torch.Generator().manual_seed(2))
        x = x.numpy()
        ok = np.all(np.abs(x.mean(0) - ref.mean(0)) < tol_mean) and np.all(np.abs(np.cov(x.T) - np.cov(ref.T)) < tol_cov)
        assert ok == correction


# ------------------------------------------------------------------------- LTI
def test_lti_snapshots_match_the_closed_form(tmp_path):
    p = load_problem(PROBLEMS / "lti_bistable.yaml", ["forward.particles=20000", "forward.snapshots=6"])
    assert resolve_process(p) == "lti"
    meta = run_forward(p, compile_system(p), tmp_path, dtype=torch.float64)
    fd = load_forward(tmp_path, meta)
    law = fd.lti_law()
    for k, t in enumerate(fd.times):
        x = np.asarray(fd.particles[k], dtype=np.float64)
        cov = law.cov(t)
        scale = np.sqrt(np.diag(cov)).max()
        assert np.all(np.abs(x.mean(0) - law.mean(t)) < 0.03 * scale + 1e-6)
        assert np.allclose(np.cov(x.T), cov, atol=0.04 * scale ** 2 + 1e-6, rtol=0.04)
        assert np.allclose(meta["stats"]["cov"][k], np.cov(x.T))


# ------------------------------------------------------- the stage and its artifact
def test_resolve_process():
    base = PROBLEMS / "unicycle.yaml"
    assert resolve_process(load_problem(base)) == "system"
    assert resolve_process(load_problem(base, ["train.algorithm=kl"])) == "isotropic"
    assert resolve_process(load_problem(base, ["train.algorithm=kde"])) == "system"
    assert resolve_process(load_problem(base, ["train.algorithm=kl", "forward.process=system"])) == "system"
    assert resolve_process(load_problem(PROBLEMS / "lti_bistable.yaml", ["train.algorithm=auto"])) == "lti"
    with pytest.raises(StageError, match="gramian"):
        resolve_process(load_problem(base, ["train.algorithm=gramian"]))


def test_snapshot_grid():
    p = load_problem(PROBLEMS / "unicycle.yaml", ["forward.snapshots=7", "horizon=1.0", "dt=0.1", "forward.substeps=1",
                                                  "forward.spacing=uniform"])
    steps, dt, idx = snapshot_steps(p)
    assert steps == 10 and dt == pytest.approx(0.1) and idx[0] == 0 and idx[-1] == 10 and len(set(idx)) == 7
    with pytest.raises(StageError, match="snapshots"):
        snapshot_steps(load_problem(PROBLEMS / "unicycle.yaml", ["forward.snapshots=50", "horizon=1.0", "dt=0.1",
                                                         "forward.substeps=1", "forward.spacing=uniform"]))
    # substeps refine the SDE's step; the snapshots stay spread over [0, T]; 41 then fit
    fine = load_problem(PROBLEMS / "unicycle.yaml", ["forward.snapshots=7", "horizon=1.0", "dt=0.1",
                                                     "forward.substeps=4", "forward.spacing=uniform"])
    steps4, dt4, idx4 = snapshot_steps(fine)
    # snapshots stay on the dt grid (Algorithm 1's rollout compares its steps with them)
    assert steps4 == 40 and dt4 == pytest.approx(0.025) and np.array_equal(idx4, 4 * idx)
    assert len(snapshot_steps(load_problem(PROBLEMS / "unicycle.yaml", [
        "forward.snapshots=41", "horizon=1.0", "dt=0.1", "forward.substeps=4", "forward.spacing=uniform"]))[2]) == 41


@pytest.mark.parametrize("K, sub", [(50, 1), (50, 4), (300, 4), (201, 1)])
def test_dense_start_snapshots_refine_towards_t0(K, sub):
    """forward.spacing=dense_start: distinct grid steps from 0 to T, on the dt grid whenever K fits
    there, spaced by the grid's own step at t = 0 and growing towards T."""
    p = load_problem(PROBLEMS / "unicycle.yaml", [f"forward.snapshots={K}", "horizon=10.0", "dt=0.05",
                                                  f"forward.substeps={sub}", "forward.spacing=dense_start"])
    steps, dt, idx = snapshot_steps(p)
    uniform = snapshot_steps(load_problem(PROBLEMS / "unicycle.yaml", [
        f"forward.snapshots={K}", "horizon=10.0", "dt=0.05", f"forward.substeps={sub}", "forward.spacing=uniform"]))[2]
    assert steps == 200 * sub and len(idx) == K and idx[0] == 0 and idx[-1] == steps
    gaps = np.diff(idx)
    assert (gaps > 0).all()
    unit = sub if K <= 201 else 1
    assert (idx % unit == 0).all() and gaps[0] == unit
    assert (np.diff(gaps) >= -unit).all()  # growing, up to the rounding onto the grid
    if K < 201:  # (201 on 200 steps is every step: nothing to spread)
        assert gaps[-1] >= 1.5 * np.median(np.diff(uniform))
        assert np.sum(idx * dt < 1.0) > 2 * np.sum(uniform * dt < 1.0)


def test_artifact_is_deterministic_and_stays_in_the_free_set(tmp_path):
    ov = ["forward.particles=3000", "forward.snapshots=5", "horizon=2.0", "forward.batch=1000"]
    p = load_problem(PROBLEMS / "unicycle_obstacles.yaml", ov)
    system = compile_system(p)
    meta = run_forward(p, system, tmp_path / "a")
    run_forward(p, system, tmp_path / "b")
    a = (tmp_path / "a" / "particles.npy").read_bytes()
    assert a == (tmp_path / "b" / "particles.npy").read_bytes()
    other = load_problem(PROBLEMS / "unicycle_obstacles.yaml", ov + ["forward.seed=1"])
    run_forward(other, system, tmp_path / "c")
    assert a != (tmp_path / "c" / "particles.npy").read_bytes()

    fd = load_forward(tmp_path / "a", meta)
    assert fd.particles.shape == (5, 3000, 3) and fd.particles.dtype == np.float32
    assert fd.times[0] == 0 and fd.times[-1] == pytest.approx(2.0) and fd.process == "system"
    geo = Geometry.from_problem(p)
    for k in range(5):
        assert bool(geo.contains(torch.as_tensor(np.array(fd.particles[k]))).all())
    st = meta["stats"]
    assert len(st["mean"]) == 5 and np.shape(st["cov"]) == (5, 3, 3)
    assert 0 < st["explored"][0] < st["explored"][-1] <= 1
    assert "Stratonovich" in meta["sde"] and meta["obstacle_hits"] > 0
    with pytest.raises(StageError):
        fd.lti_law()
    (tmp_path / "a" / "times.npy").write_bytes(b"garbage")
    with pytest.raises(StageError, match="run `forward` again"):
        load_forward(tmp_path / "a", meta)


def test_lti_with_a_bounded_domain_is_refused(tmp_path):
    text = (PROBLEMS / "lti_bistable.yaml").read_text().replace(
        "domain: {unbounded: true}", "domain: {box: {x1: [-9, 9], x2: [-9, 9], x3: [-9, 9], x4: [-9, 9]}}")
    p = load_problem_text(text)
    with pytest.raises(StageError, match="forward.process: system"):
        run_forward(p, compile_system(p), tmp_path)


@pytest.mark.parametrize("problem_file, alg", [("five_d_bilinear.yaml", "score"), ("unicycle_obstacles.yaml", "score"),
                                               ("five_d_bilinear.yaml", "kl")])
def test_column_major_simulation_matches_the_row_major_path(problem_file, alg):
    """euler_maruyama's column-major reflection (Geometry.reflect_t) gives the same draws and,
    up to rounding, the same particles as a row-major boundary (Geometry.reflect)."""
    p = load_problem(PROBLEMS / problem_file, [f"train.algorithm={alg}"])
    system, geo = compile_system(p), Geometry.from_problem(p)
    sde = forward_sde(p, system)
    x0 = noise_distribution(p, geo).sample(4000, torch.Generator().manual_seed(3))
    fast, h1 = euler_maruyama(sde, x0.clone(), 5, p.dt, torch.Generator().manual_seed(4), geometry=geo, batch=1500)
    rows, h2 = euler_maruyama(sde, x0.clone(), 5, p.dt, torch.Generator().manual_seed(4), geometry=geo,
                        batch=1500, boundary=lambda a, b: geo.reflect(a, b, conormal=sde.conormal))
    same = (fast - rows).abs().max(1).values < 1e-9
    assert float(same.double().mean()) > 0.995  # a rounding difference can flip a branch for a rare particle
    assert abs(h1 - h2) <= 0.005 * 4000 * 5 + 2
    assert bool(geo.contains(fast).all())


def test_fine_start_snapshots_refine_down_to_one_substep():
    """forward.spacing=fine_start: dense_start's levels on the SDE's own steps, so the first snapshot
    after the target is one substep after it, not one dt."""
    opts = ["forward.snapshots=50", "horizon=10.0", "dt=0.05", "forward.substeps=4"]
    steps, _, fine = snapshot_steps(load_problem(PROBLEMS / "unicycle.yaml", [*opts, "forward.spacing=fine_start"]))
    dense = snapshot_steps(load_problem(PROBLEMS / "unicycle.yaml", [*opts, "forward.spacing=dense_start"]))[2]
    assert steps == 800 and len(fine) == 50 and fine[0] == 0 and fine[-1] == 800
    assert fine[1] == 1 and dense[1] == 4 and (np.diff(fine) > 0).all()
    assert (fine % 4 != 0).any()  # not on the dt grid


LINE = """
states: [x]
controls: [u]
dynamics: {drift: [%s], inputs: {u: [1]}}
domain: {unbounded: true}
target: {gaussian: {mean: [0], cov: 1.0}}
horizon: 5.0
dt: %s
forward: {particles: 2000, substeps: 1}
train: {algorithm: score}
"""


def test_a_drift_whose_reverse_escapes_in_finite_time_is_named_with_a_horizon(tmp_path):
    """xdot = -x^3 + u: the forward process follows +x^3, which leaves every start x0 for infinity at
    1 / (2 x0^2). Smaller steps cannot help, so the message says so and names a horizon."""
    from diffplan.errors import NumericalError

    p = load_problem_text(LINE % ("-x**3", "0.05"))
    with pytest.raises(NumericalError) as err:
        run_forward(p, compile_system(p), tmp_path / "a")
    msg = str(err.value)
    assert "finite escape time" in msg and "smaller steps will not help" in msg
    t_prev = float(msg.split("where they were at t = ")[1].split(" ")[0])
    suggest = float(msg.split("horizon of about ")[1].split(" ")[0])
    assert 0 < t_prev < 0.5 and suggest == pytest.approx(0.5 * t_prev, rel=0.05)
    # the forward stage gets through that horizon
    ok = load_problem_text(LINE % ("-x**3", "0.05"), overrides=[f"horizon={suggest}"])
    run_forward(ok, compile_system(ok), tmp_path / "b")


def test_a_stiff_drift_that_pulls_inwards_is_blamed_on_the_steps(tmp_path):
    """xdot = x^3 + u: the forward drift -x^3 is stable, but an explicit step of 0.5 overshoots it:
    the message asks for smaller steps, not a shorter horizon."""
    from diffplan.errors import NumericalError

    p = load_problem_text(LINE % ("x**3", "0.5"))
    with pytest.raises(NumericalError) as err:
        run_forward(p, compile_system(p), tmp_path)
    msg = str(err.value)
    assert "try a smaller dt or more forward.substeps" in msg and "escape" not in msg
