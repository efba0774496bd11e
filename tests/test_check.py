"""Stage `check`: known answers for controllability and the non-characteristic boundary."""
from __future__ import annotations

import io
import json
import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.integrate
import sympy
from rich.console import Console

from diffplan.geometry.shapes import Ball, Box
from diffplan.numerics.distributions.kinds import (
    ForwardNoise,
    GaussianNoise,
    GaussianTarget,
    MixtureTarget,
    UniformNoise,
)
from diffplan.numerics.lti import gramian
from diffplan.numerics.system import compile_system
from diffplan.problem.loader import load_problem
from diffplan.problem.model import Domain, Dynamics, Problem
from diffplan.problem.options import CheckOptions, ForwardOptions, ReportOptions, RolloutOptions, TrainOptions
from diffplan.stages.check import lie as check_lie
from diffplan.stages.check.boundary import HOLDS, MEASURE_ZERO, POSITIVE
from diffplan.stages.check.lie import lyndon_words, standard_factorization
from diffplan.stages.check.lti import is_hurwitz, kalman_matrix, lti_analysis, matrix_rank
from diffplan.stages.check.render import check_summary, render_check
from diffplan.stages.check.stage import (
    NO_GUARANTEE,
    THM_ALG1,
    THM_ALG2,
    THM_LTI,
    check_exit_code,
    check_failure,
    run_check,
)

ROOT = Path(__file__).resolve().parents[1]
PAPER_A = ((0, 1, 0, 0), (0, 1, 0, 0), (0, 0, 0, 1), (0, 0, 0, 1))
PAPER_B = ((0, 0), (1, 0), (0, 0), (0, 1))


def make(states, inputs, *, drift=None, lower=None, upper=None, periodic=(), obstacles=(), A=None, B=None,
         target=None, noise=None, horizon=1.0, **check):
    """A Problem built directly (no YAML): expressions as strings in the state names."""
    names = states.split()
    xs = sympy.symbols(names, real=True)
    ns = {str(s): s for s in xs}
    d = len(xs)
    inp = tuple(tuple(sympy.sympify(e, locals=ns) for e in g) for g in inputs)
    dr = tuple(sympy.sympify(e, locals=ns) for e in drift) if drift else (sympy.Integer(0),) * d
    bounded = lower is not None
    dom = Domain(True, tuple(map(float, lower)), tuple(map(float, upper)), tuple(periodic)) if bounded \
        else Domain(False)
    eye = tuple(tuple(0.5 * (i == j) for j in range(d)) for i in range(d))
    p = Problem(name="test", description="", source=None, states=tuple(names),
                controls=tuple(f"u{i + 1}" for i in range(len(inputs))), parameters=(),
                dynamics=Dynamics(dr, inp, A, B), domain=dom, obstacles=tuple(obstacles),
                target=target or GaussianTarget((0.0,) * d, eye),
                noise=noise or (UniformNoise() if bounded else ForwardNoise()), horizon=horizon, dt=0.05,
                forward=ForwardOptions(), train=TrainOptions(), rollout=RolloutOptions(), report=ReportOptions(),
                check=CheckOptions(**check))
    return run_check(p, compile_system(p))


def surface(result, name):
    return next(s for s in result["boundary"]["surfaces"] if s["surface"] == name)


def with_drift_lti(A, B, **kw):
    A, B = np.array(A, float), np.array(B, float)
    d, m = B.shape
    names = " ".join(f"x{i + 1}" for i in range(d))
    drift = [" + ".join(f"({A[i, j]})*x{j + 1}" for j in range(d)) for i in range(d)]
    inputs = [[str(B[i, k]) for i in range(d)] for k in range(m)]
    return make(names, inputs, drift=drift, A=tuple(map(tuple, A)), B=tuple(map(tuple, B)), **kw)


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def unicycle():
    return make("x y theta", [("cos(theta)", "sin(theta)", "0"), ("0", "0", "1")],
                lower=(-3, -3, -math.pi), upper=(3, 3, math.pi), periodic=(2,),
                obstacles=[Ball((0, 1), (1.0, 0.5), 0.5)])


@pytest.fixture(scope="module")
def five_d():
    return make("x1 x2 x3 x4 x5", [("1", "0", "x2", "x3", "x4"), ("0", "1", "0", "0", "0")],
                lower=(-4,) * 5, upper=(4,) * 5)


@pytest.fixture(scope="module")
def flat():  # g1 = e1, g2 = e2 in R^3: every bracket vanishes
    return make("x1 x2 x3", [("1", "0", "0"), ("0", "1", "0")], lower=(-1,) * 3, upper=(1,) * 3)


@pytest.fixture(scope="module")
def paper_lti():
    zero = ((0.0,) * 4,) * 4
    target = MixtureTarget((0.5, 0.5), ((-5.0, 0.0, 5.0, 0.0), (5.0, 0.0, -5.0, 0.0)), (zero, zero))
    return with_drift_lti(PAPER_A, PAPER_B, target=target, horizon=4.0)


# ---------------------------------------------------------------- Hall basis
def test_lyndon_words_count_is_witt_formula():
    counts = [sum(1 for w in lyndon_words(2, 6) if len(w) == n) for n in range(1, 7)]
    assert counts == [2, 1, 2, 3, 6, 9]
    assert standard_factorization((0, 0, 1)) == ((0,), (0, 1))


# ---------------------------------------------------------------- controllability
def test_unicycle_full_rank_at_depth_2_with_the_known_bracket(unicycle):
    lie = unicycle["controllability"]["lie"]
    assert unicycle["system"]["class"] == "driftless"
    assert unicycle["controllability"]["controllable"]
    assert lie["full_rank_at_samples_depth"] == lie["full_rank_everywhere_depth"] == 2
    third = lie["spanning_brackets"][2]
    assert third["name"] == "[g1, g2]"
    assert third["field"] in (["sin(theta)", "-cos(theta)", "0"], ["-sin(theta)", "cos(theta)", "0"])
    assert not lie["rank_drop"]["found"]


def test_five_d_full_rank_at_depth_4(five_d):
    lie = five_d["controllability"]["lie"]
    assert lie["full_rank_everywhere_depth"] == 4
    assert [lv["rank_min"] for lv in lie["levels"]] == [2, 3, 4, 5]
    names = [b["name"] for b in lie["spanning_brackets"]]
    assert names == ["g1", "g2", "[g1, g2]", "[g1, [g1, g2]]", "[g1, [g1, [g1, g2]]]"]
    assert [b["field"] for b in lie["spanning_brackets"]][2:] == [
        ["0", "0", "-1", "0", "0"], ["0", "0", "0", "1", "0"], ["0", "0", "0", "0", "-1"]]


def test_vanishing_brackets_are_not_controllable(flat):
    ctrl = flat["controllability"]
    assert not ctrl["controllable"]
    assert ctrl["lie"]["rank"] == 2 and ctrl["lie"]["rank_drop"]["everywhere"]
    assert ctrl["lie"]["full_rank_at_samples_depth"] is None
    assert check_exit_code(flat) == 1
    assert check_summary(flat).startswith("No guarantee from the paper; the method may still work")
    assert "not controllable (Lie bracket rank 2 < 3" in check_summary(flat)


def test_rank_drop_on_a_set_is_found_and_spelled_out():
    # g1 = x1 e1, g2 = x1 e2: every bracket vanishes on x1 = 0, full rank elsewhere
    r = make("x1 x2", [("x1", "0"), ("0", "x1")], lower=(-1, -1), upper=(1, 1))
    lie = r["controllability"]["lie"]
    assert lie["generic_rank"] == 2 and lie["rank"] == 0
    assert lie["rank_drop"]["found"] and lie["rank_drop"]["equations"] == ["x1 = 0"]
    assert all(abs(p[0]) < 1e-6 for p in lie["rank_drop"]["points"])
    assert not r["controllability"]["controllable"] and check_exit_code(r) == 1
    assert "rank drops to 0 < 2 on x1 = 0" in check_summary(r)


def test_grushin_singular_line_is_covered_at_depth_2():
    # g1 = e1, g2 = x1 e2: rank 1 on x1 = 0 at depth 1, restored by [g1, g2] = e2
    r = make("x1 x2", [("1", "0"), ("0", "x1")], lower=(-1, -1), upper=(1, 1))
    lie = r["controllability"]["lie"]
    assert lie["full_rank_at_samples_depth"] == 1 and lie["full_rank_everywhere_depth"] == 2
    assert lie["levels"][0]["singular_points"] > 0 and lie["levels"][0]["singular_points_full_rank"] == 0
    assert r["controllability"]["controllable"] and not lie["rank_drop"]["found"]


# ---------------------------------------------------------------- boundary
def test_unicycle_box_faces_fail_on_measure_zero_sets(unicycle):
    b = unicycle["boundary"]
    assert b["periodic"] == ["theta"]
    assert not any(s["surface"].startswith("theta") for s in b["surfaces"])
    for c in ("-3", "3"):
        sx, sy = surface(unicycle, f"x = {c}"), surface(unicycle, f"y = {c}")
        assert sx["status"] == sy["status"] == MEASURE_ZERO
        assert sx["failing_set"] == f"x = {c}, cos(theta) = 0"
        assert sy["failing_set"] == f"y = {c}, sin(theta) = 0"
        assert sx["fraction_within_tol"] == 0.0
        assert all(abs(math.cos(p[2])) < 1e-8 and p[0] == float(c) for p in sx["points"])
        assert all(abs(math.sin(p[2])) < 1e-8 for p in sy["points"])


def test_unicycle_disc_fails_where_heading_is_tangent(unicycle):
    s = surface(unicycle, "obstacle 1: |(x, y) - (1, 0.5)| = 0.5")
    assert s["status"] == MEASURE_ZERO
    assert s["failing_set"] == "|(x, y) - (1, 0.5)| = 0.5, (x - 1)*cos(theta) + (y - 0.5)*sin(theta) = 0"
    assert s["points"]
    for x, y, th in s["points"]:
        n = np.array([x - 1.0, y - 0.5])
        assert abs(np.linalg.norm(n) - 0.5) < 1e-9
        assert abs(n @ [math.cos(th), math.sin(th)]) < 1e-8  # heading tangent to the circle


def test_five_d_faces_exact_findings(five_d):
    for c in ("-4", "4"):
        for k in (1, 2):
            assert surface(five_d, f"x{k} = {c}")["status"] == HOLDS
        sign = "-" if c == "-4" else ""  # n is the outward normal
        assert surface(five_d, f"x1 = {c}")["reason"] == f"n . g1 = {sign}1 on the surface"
        assert surface(five_d, f"x2 = {c}")["reason"] == f"n . g2 = {sign}1 on the surface"
        for k in (3, 4, 5):
            s = surface(five_d, f"x{k} = {c}")
            assert s["status"] == MEASURE_ZERO
            assert s["failing_set"] == f"x{k} = {c}, x{k - 1} = 0"
            assert all(abs(p[k - 2]) < 1e-8 for p in s["points"])
    assert check_exit_code(five_d) == 0 and check_exit_code(five_d, strict=True) == 1


def test_face_with_no_crossing_field_fails_on_positive_measure(flat):
    for c in ("-1", "1"):
        assert surface(flat, f"x3 = {c}")["status"] == POSITIVE
    assert flat["boundary"]["positive_measure_failures"] == ["x3 = -1", "x3 = 1"]


def test_box_obstacle_faces():
    r = make("x y theta", [("cos(theta)", "sin(theta)", "0"), ("0", "0", "1")],
             lower=(-3, -3, -math.pi), upper=(3, 3, math.pi), periodic=(2,),
             obstacles=[Box((0, 1), (-1.0, -1.0), (1.0, 2.0))])
    s = surface(r, "obstacle 1 (box in x, y): y = 2")
    assert s["status"] == MEASURE_ZERO and s["failing_set"] == "y = 2, sin(theta) = 0"
    assert all(-1 <= p[0] <= 1 for p in s["points"])


def test_each_box_obstacle_face_is_sampled_on_its_own_box():
    # two boxes: the first one's faces are found on the first box, not filtered by the second's extent
    r = make("x y theta", [("cos(theta)", "sin(theta)", "0"), ("0", "0", "1")],
             lower=(-3, -3, -math.pi), upper=(3, 3, math.pi), periodic=(2,),
             obstacles=[Box((0, 1), (-1.0, -1.0), (1.0, 2.0)), Box((0, 1), (2.0, -2.5), (2.5, -2.0))])
    s = surface(r, "obstacle 1 (box in x, y): y = 2")
    assert s["status"] == MEASURE_ZERO and s["failing_set"] == "y = 2, sin(theta) = 0"
    assert s["points"] and all(-1 <= p[0] <= 1 for p in s["points"])


def test_unbounded_domain_has_no_boundary(paper_lti):
    assert paper_lti["boundary"]["surfaces"] == [] and paper_lti["boundary"]["non_characteristic"]


# ---------------------------------------------------------------- LTI
def test_kalman_rank_known_cases():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    assert np.array_equal(kalman_matrix(A, B), [[0.0, 1.0], [1.0, 0.0]])
    assert matrix_rank(kalman_matrix(A, B), 1e-8) == 2  # double integrator
    assert matrix_rank(kalman_matrix(np.diag([-1.0, -2.0]), np.array([[1.0], [0.0]])), 1e-8) == 1
    assert not lti_analysis(np.diag([-1.0, -2.0]), np.array([[1.0], [0.0]]), 1.0, 1e-8)["controllable"]


def test_hurwitz_detection():
    assert is_hurwitz(-np.diag([1.0, 2.0]))
    assert not is_hurwitz(np.zeros((2, 2)))  # marginal
    assert not is_hurwitz(-np.array(PAPER_A, float))
    assert is_hurwitz(np.array([[-0.1, 5.0], [-5.0, -0.1]]))


def test_paper_lti_forward_drift_is_only_marginally_stable(paper_lti):
    lti = paper_lti["lti"]
    assert paper_lti["system"]["class"] == "lti"
    assert lti["kalman_rank"] == 4 and lti["controllable"]
    eig = sorted(round(re, 12) + 0.0 for re, im in lti["eigenvalues_forward_drift"])
    assert eig == [-1.0, -1.0, 0.0, 0.0]
    assert all(abs(im) < 1e-12 for _, im in lti["eigenvalues_forward_drift"])
    assert not lti["hurwitz"] and lti["sigma_inf"] is None
    assert lti["gramian_invertible"]
    v = paper_lti["verdict"]
    assert v["status"] == "none" and "not Hurwitz" in v["sentence"]
    assert "reverse starts from the exact forward terminal law" in v["sentence"]
    assert check_exit_code(paper_lti) == 0  # controllable: no guarantee, but not a failure


def test_gramian_van_loan_matches_quadrature():
    A = np.array([[0.0, 1.0], [-2.0, -0.5]])
    B = np.array([[0.0], [1.0]])
    expm = scipy.linalg.expm
    ref, _ = scipy.integrate.quad_vec(lambda s: 2 * expm(-A * s) @ B @ B.T @ expm(-A.T * s), 0.0, 1.5)
    np.testing.assert_allclose(gramian(A, B, 1.5), ref, rtol=1e-9, atol=1e-12)


def test_stable_lti_verdict_and_stationary_covariance():
    A = np.array([[0.0, 1.0], [-1.0, 0.0]]) + np.eye(2)  # -A Hurwitz: eigenvalues -1 +- i
    B = np.array([[0.0], [1.0]])
    r = with_drift_lti(A, B)
    lti = r["lti"]
    assert lti["hurwitz"] and lti["controllable"]
    S = np.array(lti["sigma_inf"])
    np.testing.assert_allclose(-A @ S - S @ A.T + 2 * B @ B.T, 0.0, atol=1e-10)
    assert r["verdict"]["status"] == "applies" and THM_LTI.removeprefix("the ") in r["verdict"]["sentence"]
    assert "the paper's the" not in r["verdict"]["sentence"].lower()


def test_uncontrollable_lti_exits_1():
    r = with_drift_lti(np.diag([1.0, 2.0]), np.array([[1.0], [0.0]]))
    assert r["lti"]["kalman_rank"] == 1 and not r["controllability"]["controllable"]
    assert check_exit_code(r) == 1 and "Kalman rank 1 < 2" in check_summary(r)


# ---------------------------------------------------------------- verdict, exit codes, output
def test_driftless_verdict_names_the_theorem_and_the_c2_caveat(unicycle, five_d):
    for r in (unicycle, five_d):
        v = r["verdict"]
        assert v["status"] == "up_to_measure_zero"
        s = check_summary(r)
        assert THM_ALG2 in s and THM_ALG1 in s and "not a C^2 boundary" in s
        assert s.count(". ") == 0 and s.endswith(".")  # one sentence
    assert "x3 = 4, x2 = 0" in check_summary(five_d)


def test_a_box_that_wraps_in_all_coordinates_but_one_has_no_edges():
    # a torus has no boundary, a slab S^1 x [-1, 1] two flat faces: neither is "not C^2"
    torus = make("a b", [("1", "0.5*cos(a)"), ("0", "1")], lower=(-math.pi, -math.pi), upper=(math.pi, math.pi),
                 periodic=(0, 1))
    assert not torus["boundary"]["box_edges"] and torus["boundary"]["c2_boundary"]
    assert torus["verdict"]["status"] == "applies" and "C^2" in check_summary(torus)
    slab = make("a b", [("1", "0"), ("0", "1")], lower=(-math.pi, -1), upper=(math.pi, 1), periodic=(0,))
    assert slab["verdict"]["status"] == "applies"
    box = make("a b", [("1", "0"), ("0", "1")], lower=(-1, -1), upper=(1, 1))
    assert box["boundary"]["box_edges"] and "not a C^2 boundary" in check_summary(box)
    assert box["verdict"]["status"] == "up_to_measure_zero"


def test_fields_that_are_not_real_on_part_of_the_domain_fail_the_check_by_name():
    # log(x) on [-1, 1] is nan for x < 0: read as a rank drop, the verdict said "not controllable"
    r = make("x y", [("log(x)", "0"), ("0", "1")], lower=(-1, -1), upper=(1, 1))
    f = r["finite"]
    assert not f["ok"] and 0.3 < f["fraction_bad"] < 0.7 and all(p[0] < 0 for p in f["points"])
    assert f["fields"] == ["u1's x component log(x)"]
    assert check_exit_code(r) == 1
    why = check_failure(r)
    assert why.startswith("the dynamics are not finite (or not real)") and "log(x)" in why
    assert "restrict the domain" in why
    assert "not controllable" not in check_summary(r)
    # on x in [0.5, 2] the same fields are fine
    ok = make("x y", [("log(x)", "0"), ("0", "1")], lower=(0.5, -1), upper=(2, 1))
    assert ok["finite"]["ok"] and "finite" not in check_summary(ok)


def test_fields_with_abs_or_sign_are_not_called_smooth():
    # sign(y) switches on y = 0: the theorems' smooth fields hold only up to that set (measure zero)
    torus = dict(lower=(-math.pi, -math.pi), upper=(math.pi, math.pi), periodic=(0, 1))
    r = make("a b", [("sign(b)", "0"), ("0", "1")], **torus)
    assert r["nonsmooth"] == ["u1's a component sign(b)"]
    assert r["verdict"]["status"] == "up_to_measure_zero" and "not smooth where abs or sign" in check_summary(r)
    smooth = make("a b", [("cos(b)", "0"), ("0", "1")], **torus)
    assert smooth["nonsmooth"] == [] and "not smooth" not in check_summary(smooth)


def test_a_field_singular_at_the_target_centre_gets_a_verdict(tmp_path):
    # auto's noise rate at the target's centre evaluated 1/x at x = 0 in Python floats: ZeroDivisionError
    from diffplan.problem.loader import load_problem_text as text

    p = text("""
states: [x, y]
controls: [u, v]
dynamics: {inputs: {u: [1/x, 0], v: [0, 1]}}
domain: {box: {x: [-1, 1], y: [-1, 1]}}
target: {gaussian: {mean: [0, 0], cov: 0.1}}
horizon: 2.0
dt: 0.05
""")
    assert run_check(p, compile_system(p))["verdict"]["status"] in ("applies", "up_to_measure_zero", "none")


def test_a_wall_where_the_fields_vanish_only_on_it_gets_the_wall_moved_inside():
    # sqrt(x) on x in [0, 1]: no input crosses x = 0, but every one crosses x = 0.05 (a new user's
    # file was told "make the coordinate periodic or the domain unbounded", where sqrt(x) is not real)
    r = make("x y", [("sqrt(x)", "0"), ("0", "1")], lower=(0, -1), upper=(1, 1))
    assert check_exit_code(r) == 1
    face = next(s for s in r["boundary"]["surfaces"] if s["surface"] == "x = 0")
    assert face["inset"] == {"state": "x", "value": 0.05, "interval": [0.05, 1.0]}
    assert "so move it there, x: [0.05, 1]" in check_failure(r)
    # sqrt(1 - x): the same at the upper wall, moved down to 0.95
    upper = make("x y", [("sqrt(1 - x)", "0"), ("0", "1")], lower=(0, -1), upper=(1, 1))
    assert "so move it there, x: [0, 0.95]" in check_failure(upper)
    # 1 - x^2 vanishes on both walls x = -1, 1 only: the Lie rank drops there, and the advice moves
    # both inside instead of asking for another input; x vanishes inside, at x = 0: no walls to move
    walls = check_failure(make("x y", [("1 - x**2", "0"), ("0", "1")], lower=(-1, -1), upper=(1, 1)))
    assert walls.startswith("the system is not controllable") and "on the domain's walls x = -1, x = 1" in walls
    assert walls.endswith("so move the walls inside, x: [-0.9, 0.9]") and "add an input" not in walls
    inner = check_failure(make("x y", [("x", "0"), ("0", "1")], lower=(-1, -1), upper=(1, 1)))
    assert "walls" not in inner and inner.endswith("add an input field, or check the fields for a typo")
    # a coordinate no input moves: no wall parallel to it is crossed, so nothing is moved
    none = make("x y", [("1", "0")], lower=(-1, -1), upper=(1, 1))
    assert all("inset" not in s for s in none["boundary"]["surfaces"])
    assert "move it there" not in (check_failure(none) or "")


def test_an_obstacle_no_input_crosses_gets_advice_about_obstacles_not_walls():
    # a double integrator with a disc in its positions: the inputs move the velocities only; the
    # advice was "make the coordinate periodic or the domain unbounded" (it is unbounded already)
    r = make("x vx y vy", [("0", "1", "0", "0"), ("0", "0", "0", "1")], drift=("vx", "0", "vy", "0"),
             obstacles=[Ball((0, 2), (1.0, 0.0), 0.5)],
             noise=GaussianNoise((0.0,) * 4, tuple(tuple(float(i == j) for j in range(4)) for i in range(4))))
    assert check_exit_code(r) == 1
    why = check_failure(r)
    assert "obstacle 1" in why and "(the inputs move vx, vy directly)" in why and "nothing keeps" in why
    assert "periodic" not in why


def test_general_drift_has_no_guarantee():
    r = make("q p", [("0", "1")], drift=("p", "-sin(q)"), lower=(-3, -3), upper=(3, 3),
             noise=GaussianNoise((0.0, 0.0), ((1.0, 0.0), (0.0, 1.0))))
    assert r["system"]["class"] == "drift" and r["controllability"]["controllable"]
    assert NO_GUARANTEE in check_summary(r).lower() and "general drift" in check_summary(r)


def test_dirac_target_breaks_the_smoothness_assumption():
    zero = ((0.0, 0.0), (0.0, 0.0))
    r = make("x1 x2", [("1", "0"), ("0", "1")], lower=(-1, -1), upper=(1, 1),
             target=MixtureTarget((1.0,), ((0.0, 0.0),), (zero,)))
    assert r["verdict"]["status"] == "none" and "Smoothness of Density" in check_summary(r)


def _result(controllable, statuses):
    surfaces = [{"surface": f"s{i}", "status": s} for i, s in enumerate(statuses)]
    return {"controllability": {"controllable": controllable},
            "boundary": {"surfaces": surfaces,
                         "failures": [s["surface"] for s in surfaces if s["status"] != HOLDS],
                         "positive_measure_failures": [s["surface"] for s in surfaces if s["status"] == POSITIVE]}}


@pytest.mark.parametrize("controllable, statuses, plain, strict", [
    (True, [HOLDS, HOLDS], 0, 0),
    (True, [HOLDS, MEASURE_ZERO], 0, 1),
    (True, [MEASURE_ZERO, POSITIVE], 1, 1),
    (False, [HOLDS], 1, 1),
    (True, [], 0, 0),
])
def test_exit_code_rules(controllable, statuses, plain, strict):
    r = _result(controllable, statuses)
    assert check_exit_code(r) == plain and check_exit_code(r, strict=True) == strict


def test_result_is_json_and_seeded(five_d):
    text = json.dumps(five_d, allow_nan=False)
    again = make("x1 x2 x3 x4 x5", [("1", "0", "x2", "x3", "x4"), ("0", "1", "0", "0", "0")],
                 lower=(-4,) * 5, upper=(4,) * 5)
    strip = lambda r: {k: v for k, v in r.items() if k != "timing_s"}  # noqa: E731
    assert strip(json.loads(text)) == strip(json.loads(json.dumps(again)))


def test_render_spells_out_failing_sets(unicycle, paper_lti):
    out = io.StringIO()
    console = Console(file=out, width=200, color_system=None)
    render_check(unicycle, console)
    render_check(paper_lti, console)
    text = out.getvalue()
    for needle in ("[g1, g2]", "x = 3, cos(theta) = 0", "fails on a set of measure zero", "C^2",
                   "Kalman rank", "-1, -1, 0, 0", THM_ALG2):
        assert needle in text


# ---------------------------------------------------------------- symbolic failures: the numerical route
def test_tan_steering_car_gets_a_verdict():
    # det of the spanning brackets is 1/cos(phi)^4: sympy's factor_list raised PolynomialError here
    r = make("x y th phi", [("cos(th)", "sin(th)", "tan(phi)", "0"), ("0", "0", "0", "1")],
             lower=(-3, -3, -math.pi, -0.6), upper=(3, 3, math.pi, 0.6), periodic=(2,))
    lie = r["controllability"]["lie"]
    assert r["controllability"]["controllable"] and lie["full_rank_everywhere_depth"] == 3
    assert lie["method"] == "symbolic" and lie["method_reasons"] == []  # the numerator is constant
    assert r["verdict"]["status"] == "up_to_measure_zero" and check_exit_code(r) == 0


def test_rational_determinant_is_factored_through_its_numerator():
    x1, x2 = sympy.symbols("x1 x2", real=True)
    assert check_lie._det_factors(sympy.Matrix([[1, 0], [0, 4.0 / sympy.cos(x2) ** 4]])) is None
    got = check_lie._det_factors(sympy.Matrix([[1, 0], [0, x1 / sympy.sqrt(1 + x1 ** 2)]]))
    assert got == [x1]


def test_double_zero_of_the_determinant_is_a_rank_drop():
    # xdot = (x2, -x1) + u (x1, x2): det = x1^2 + x2^2, every field vanishes at the origin
    r = make("x1 x2", [("x1", "x2")], drift=("x2", "-x1"), lower=(-1, -1), upper=(1, 1))
    lie = r["controllability"]["lie"]
    assert not r["controllability"]["controllable"] and lie["rank"] == 0 and lie["generic_rank"] == 2
    assert lie["rank_drop"]["equations"] == ["x1**2 + x2**2 = 0"]
    assert all(max(map(abs, p)) < 1e-6 for p in lie["rank_drop"]["points"])


def test_symbolic_guard_reports_exceptions_and_time():
    guard = check_lie.Symbolic(per_step=0.2)
    with pytest.raises(check_lie.SymbolicFailed, match="ZeroDivisionError"):
        guard("divide", lambda: 1 / 0)

    def stubborn():  # swallows every Exception, as some sympy code does
        while True:
            try:
                time.sleep(0.01)
            except Exception:
                pass

    before = signal.getsignal(signal.SIGALRM)
    t0 = time.perf_counter()
    with pytest.raises(check_lie.SymbolicFailed, match="took longer than 0.2 s"):
        guard("loop", stubborn)
    assert time.perf_counter() - t0 < 2.0
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)  # the alarm is off again
    assert signal.getsignal(signal.SIGALRM) == before
    time.sleep(0.2)  # and no late alarm goes off
    with pytest.raises(check_lie.SymbolicFailed, match="disabled"):
        check_lie.Symbolic(per_step=0)("anything", lambda: 1)
    assert guard.attempt("divide", lambda: 1 / 0, default="x") == "x" and "divide" in guard.notes[0]


def test_numerical_brackets_match_the_symbolic_ones():
    import torch

    xs = sympy.symbols("x y th phi", real=True)
    g1 = sympy.Matrix([sympy.cos(xs[2]), sympy.sin(xs[2]), sympy.tan(xs[3]), 0])
    g2 = sympy.Matrix([0, 0, 0, 1])

    class _Sys:  # what torch_field needs of a CompiledSystem
        x = xs

    t1, t2 = check_lie.torch_field(_Sys, g1), check_lie.torch_field(_Sys, g2)
    sym = check_lie.lie_bracket(g1, check_lie.lie_bracket(g1, g2, xs), xs)
    num = check_lie.bracket_torch(t1, check_lie.bracket_torch(t1, t2))
    pts = np.random.default_rng(0).uniform(-0.6, 0.6, (50, 4))
    want = sympy.lambdify([xs], list(sym), "numpy")
    ref = np.stack([np.broadcast_to(np.asarray(v, float), (50,)) for v in want(list(pts.T))], axis=1)
    got = num(torch.as_tensor(pts)).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


def test_factor_list_failure_takes_the_numerical_route(monkeypatch):
    def refuse(*args, **kwargs):
        raise NotImplementedError("no factorisation today")

    monkeypatch.setattr(sympy, "factor_list", refuse)
    r = make("x1 x2", [("1", "0"), ("0", "x1")], lower=(-1, -1), upper=(1, 1))  # Grushin
    lie = r["controllability"]["lie"]
    assert r["controllability"]["controllable"] and lie["full_rank_everywhere_depth"] == 2
    assert lie["levels"][0]["singular_points"] > 0  # found by Newton, without the equations
    assert lie["method"] == "numerical" and r["controllability"]["method"] == "numerical"
    assert any("NotImplementedError (no factorisation today)" in w for w in lie["method_reasons"])
    r = make("x1 x2", [("x1", "0"), ("0", "x1")], lower=(-1, -1), upper=(1, 1))
    lie = r["controllability"]["lie"]
    assert not r["controllability"]["controllable"] and lie["rank_drop"]["equations"] == []
    assert lie["rank_drop"]["found"] and all(abs(p[0]) < 1e-6 for p in lie["rank_drop"]["points"])
    assert "rank drops to 0 < 2 on the points (" in check_summary(r)


def test_slow_bracket_times_out_into_automatic_differentiation(monkeypatch):
    real = check_lie.lie_bracket

    def slow(f, g, x):
        time.sleep(30)
        return real(f, g, x)

    monkeypatch.setattr(check_lie, "SYMBOLIC_SECONDS", 0.2)
    monkeypatch.setattr(check_lie, "lie_bracket", slow)
    t0 = time.perf_counter()
    r = make("x y theta", [("cos(theta)", "sin(theta)", "0"), ("0", "0", "1")],
             lower=(-3, -3, -math.pi), upper=(3, 3, math.pi), periodic=(2,))
    assert time.perf_counter() - t0 < 10.0
    lie = r["controllability"]["lie"]
    assert r["controllability"]["controllable"] and lie["full_rank_everywhere_depth"] == 2
    assert lie["method"] == "numerical" and lie["numerical_brackets"] == 1
    assert lie["method_reasons"][0] == "Lie bracket [g1, g2]: sympy took longer than 0.2 s"
    assert lie["spanning_brackets"][2] == {"name": "[g1, g2]", "depth": 2, "field": None}
    out = io.StringIO()
    render_check(r, Console(file=out, width=200, color_system=None))
    text = out.getvalue()
    assert "route: numerical" in text and "took longer than 0.2 s" in text and "numerical: no expression" in text


def test_failure_outside_the_guard_reruns_everything_numerically(monkeypatch):
    import diffplan.stages.check.stage as check_mod

    real = check_mod.lie_rank_analysis

    def flaky(*args, guard, **kwargs):
        if guard.per_step > 0:
            raise RuntimeError("unexpected")
        return real(*args, guard=guard, **kwargs)

    monkeypatch.setattr(check_mod, "lie_rank_analysis", flaky)
    r = make("x1 x2 x3", [("1", "0", "-x2"), ("0", "1", "x1")], lower=(-1,) * 3, upper=(1,) * 3)
    lie = r["controllability"]["lie"]
    assert r["controllability"]["controllable"] and lie["full_rank_everywhere_depth"] == 2
    assert lie["method"] == "numerical"
    assert lie["method_reasons"][0].startswith("the symbolic route failed (RuntimeError: unexpected")


def test_boundary_numerical_route_keeps_the_statuses(monkeypatch, unicycle, flat):
    monkeypatch.setattr(check_lie, "SYMBOLIC_SECONDS", 0.0)
    u = make("x y theta", [("cos(theta)", "sin(theta)", "0"), ("0", "0", "1")],
             lower=(-3, -3, -math.pi), upper=(3, 3, math.pi), periodic=(2,),
             obstacles=[Ball((0, 1), (1.0, 0.5), 0.5)])
    f = make("x1 x2 x3", [("1", "0", "0"), ("0", "1", "0")], lower=(-1,) * 3, upper=(1,) * 3)
    for num, ref in ((u, unicycle), (f, flat)):
        assert [s["status"] for s in num["boundary"]["surfaces"]] == [s["status"] for s in ref["boundary"]["surfaces"]]
        assert all(s["method"].startswith("numerical: ") and "symbolic route disabled" in s["method_reason"]
                   for s in num["boundary"]["surfaces"])
        assert num["boundary"]["method"] == "numerical" and ref["boundary"]["method"] == "symbolic"
        assert num["verdict"]["status"] == ref["verdict"]["status"] and num["exit_code"] == ref["exit_code"]
    assert surface(u, "x = 3")["failing_set"] == "x = 3, cos(theta) = 0"  # unfactored, still readable


# ---------------------------------------------------------------- shipped problems
SHIPPED = ["unicycle", "unicycle_obstacles", "five_d_bilinear", "lti_bistable"]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_problems(name):
    problem = load_problem(ROOT / "problems" / f"{name}.yaml")
    r = run_check(problem, compile_system(problem))
    json.dumps(r, allow_nan=False)
    assert r["timing_s"]["total"] < 10.0
    lie = r["controllability"]["lie"]
    if name == "lti_bistable":
        assert r["lti"]["kalman_rank"] == 4 and not r["lti"]["hurwitz"]
        assert check_exit_code(r) == 0
        return
    assert r["controllability"]["controllable"]
    assert lie["full_rank_everywhere_depth"] == (4 if name == "five_d_bilinear" else 2)
    statuses = {s["surface"]: s["status"] for s in r["boundary"]["surfaces"]}
    assert POSITIVE not in statuses.values() and MEASURE_ZERO in statuses.values()
    assert check_exit_code(r) == 0 and check_exit_code(r, strict=True) == 1
    if name == "unicycle_obstacles":
        discs = [s for s in r["boundary"]["surfaces"] if s["kind"] == "ball"]
        assert len(discs) == 2 and all(s["status"] == MEASURE_ZERO for s in discs)


def test_a_drift_system_whose_walls_no_input_crosses_fails_and_says_why():
    # a double integrator on a box in (x, v): the input moves v only, so x's walls are characteristic
    # everywhere; before, the verdict named only the drift and `run` said "check failed" with no reason
    r = make("x v", [("0", "1")], drift=("v", "0"), lower=(-1, -1), upper=(1, 1))
    assert r["boundary"]["positive_measure_failures"] == ["x = -1", "x = 1"]
    assert check_exit_code(r) == 1
    assert "characteristic on 2 surfaces" in check_summary(r)
    why = check_failure(r)
    assert why.startswith("the boundary is characteristic on x = -1, x = 1") and "periodic" in why
    ok = make("x v", [("1", "0"), ("0", "1")], drift=("v", "0"), lower=(-1, -1), upper=(1, 1))
    assert check_exit_code(ok) == 0 and check_failure(ok) is None
    assert "characteristic" not in check_summary(ok)
