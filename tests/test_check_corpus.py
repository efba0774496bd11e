"""`check` over a corpus of textbook systems, each with its known answer.

Every system is a problem file (written to tmp_path, loaded by the loader), so the
corpus covers what users can declare: transcendental and rational fields (tan,
sqrt, exp, tanh, abs), periodic coordinates, drift, LTI matrices. For each one
`check` must give the known verdict, with no exception; "unknown" is never an
answer. The same corpus runs again with the symbolic route switched off
(`check_lie.SYMBOLIC_SECONDS = 0`: brackets by automatic differentiation,
determinant zeros by Newton only, boundary surfaces sampled), which must give the
same verdicts; and through the CLI, whose exit code must follow the verdict
(0 controllable, 1 not: diffplan/errors.py), never 3 (internal error).

Known answers (d = states):
- controllable everywhere: kinematic car (depth 3), car with one trailer (4),
  planar rigid body (1), rolling disc (3), Brockett integrator (2), chained forms
  with 1, 2 and 3 chains (3, 2, 2), rational fields (2 and 3), sqrt and exp/tanh
  Grushin-type fields whose depth-2 bracket vanishes on x1 = 0 (3), abs on a
  half-space where it is smooth (2), g2 = (0, x1^2) in 2-D (3: one level beyond the
  default depth 2, to which check goes on), g2 = (0, abs(x1)) across its kink (2, with
  the line x1 = 0 found at depth 1), the double integrator (Kalman), the Dubins car
  with its constant forward speed as drift (accessible at depth 2; no theorem for
  drift, exit 0);
- not controllable: two commuting fields in 3-D (x3 - x1 x2 is invariant), fields
  with x3 invariant, an LTI pair with the uncontrollable mode x3, a linear system
  whose third coordinate nothing moves (given as expressions), the bilinear
  rotation + scaling xdot = (x2, -x1) + u (x1, x2) (every field vanishes at the
  origin, which no trajectory leaves), and g1 = (x, 0), g2 = (0, 1): the rank is 2
  off the line x = 0 and 1 on it, which no trajectory crosses (xdot = x u1), so
  Chow-Rashevsky fails there: not controllable, rank drop on "x = 0".
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from diffplan.numerics.system import compile_system
from diffplan.problem.loader import load_problem
from diffplan.stages.check import lie as check_lie
from diffplan.stages.check.boundary import POSITIVE
from diffplan.stages.check.stage import check_exit_code, run_check

BOX3 = "{x1: [-1, 1], x2: [-1, 1], x3: [-1, 1]}"


def _tail(d: int, mean: str | None = None) -> str:
    mean = mean or ", ".join(["0"] * d)
    return f"target: {{gaussian: {{mean: [{mean}], cov: 0.1}}}}\nhorizon: 1.0\ndt: 0.05\n"


@dataclass
class Case:
    name: str
    yaml: str
    controllable: bool
    cls: str  # driftless | drift | lti
    status: str  # verdict status
    depth: int | None = None  # full rank everywhere first at this depth (Lie basis)
    extra: dict = field(default_factory=dict)

    @property
    def exit_code(self) -> int:
        return 0 if self.controllable else 1


CORPUS = [
    Case("kinematic_car", """
states: [x, y, th, phi]
controls: [v, w]
parameters: {L: 1}
dynamics:
  inputs:
    v: [cos(th), sin(th), tan(phi)/L, 0]
    w: [0, 0, 0, 1]
domain:
  box: {x: [-3, 3], y: [-3, 3], th: [-pi, pi], phi: [-0.6, 0.6]}
  periodic: [th]
""" + _tail(4), True, "driftless", "up_to_measure_zero", 3,
         {"spanning": ["g1", "g2", "[g1, g2]", "[g1, [g1, g2]]"]}),
    Case("car_one_trailer", """
states: [x, y, phi, th0, th1]
controls: [v, w]
parameters: {L: 1, d1: 1}
dynamics:
  inputs:
    v: [cos(th0), sin(th0), 0, tan(phi)/L, sin(th0 - th1)/d1]
    w: [0, 0, 1, 0, 0]
domain:
  box: {x: [-3, 3], y: [-3, 3], phi: [-0.6, 0.6], th0: [-pi, pi], th1: [-pi, pi]}
  periodic: [th0, th1]
""" + _tail(5), True, "driftless", "up_to_measure_zero", 4),
    Case("dubins_constant_speed", """
states: [x, y, th]
controls: [w]
dynamics:
  drift: [cos(th), sin(th), 0]
  inputs:
    w: [0, 0, 1]
domain: {unbounded: true}
noise: forward
""" + _tail(3), True, "drift", "none", 2),
    Case("planar_rigid_body", """
states: [x, y, th]
controls: [u1, u2, u3]
dynamics:
  inputs:
    u1: [cos(th), sin(th), 0]
    u2: [-sin(th), cos(th), 0]
    u3: [0, 0, 1]
domain:
  box: {x: [-2, 2], y: [-2, 2], th: [-pi, pi]}
  periodic: [th]
""" + _tail(3), True, "driftless", "up_to_measure_zero", 1),
    Case("rolling_disc", """
states: [x, y, th, phi]
controls: [roll, turn]
parameters: {R: 0.5}
dynamics:
  inputs:
    roll: [R*cos(th), R*sin(th), 0, 1]
    turn: [0, 0, 1, 0]
domain:
  box: {x: [-2, 2], y: [-2, 2], th: [-pi, pi], phi: [-pi, pi]}
  periodic: [th, phi]
""" + _tail(4), True, "driftless", "up_to_measure_zero", 3),
    Case("brockett_integrator", f"""
states: [x1, x2, x3]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0, -x2]
    u2: [0, 1, x1]
domain:
  box: {BOX3}
""" + _tail(3), True, "driftless", "up_to_measure_zero", 2,
         {"bracket": ("[g1, g2]", ["0", "0", "2"])}),
    Case("chained_one_chain", """
states: [x1, x2, x3, x4]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0, x2, x3]
    u2: [0, 1, 0, 0]
domain:
  box: {x1: [-1, 1], x2: [-1, 1], x3: [-1, 1], x4: [-1, 1]}
""" + _tail(4), True, "driftless", "up_to_measure_zero", 3),
    Case("chained_two_chains", """
states: [x1, x2, x3, x4, x5]
controls: [u1, u2, u3]
dynamics:
  inputs:
    u1: [1, 0, 0, x2, x3]
    u2: [0, 1, 0, 0, 0]
    u3: [0, 0, 1, 0, 0]
domain:
  box: {x1: [-1, 1], x2: [-1, 1], x3: [-1, 1], x4: [-1, 1], x5: [-1, 1]}
""" + _tail(5), True, "driftless", "up_to_measure_zero", 2),
    Case("chained_three_chains", """
states: [x1, x2, x3, x4, x5, x6, x7]
controls: [u1, u2, u3, u4]
dynamics:
  inputs:
    u1: [1, 0, 0, 0, x2, x3, x4]
    u2: [0, 1, 0, 0, 0, 0, 0]
    u3: [0, 0, 1, 0, 0, 0, 0]
    u4: [0, 0, 0, 1, 0, 0, 0]
domain:
  box: {x1: [-1, 1], x2: [-1, 1], x3: [-1, 1], x4: [-1, 1], x5: [-1, 1], x6: [-1, 1], x7: [-1, 1]}
""" + _tail(7), True, "driftless", "up_to_measure_zero", 2),
    Case("rational_heisenberg", f"""
states: [x1, x2, x3]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0, x2/(1 + x1**2)]
    u2: [0, 1, 0]
domain:
  box: {BOX3}
""" + _tail(3), True, "driftless", "up_to_measure_zero", 2),
    Case("rational_grushin", f"""
states: [x1, x2, x3]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0, 0]
    u2: [0, 1, x1**2/(1 + x1**2)]
domain:
  box: {BOX3}
""" + _tail(3), True, "driftless", "up_to_measure_zero", 3, {"singular_line": True}),
    Case("sqrt_grushin", f"""
states: [x1, x2, x3]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0, 0]
    u2: [0, 1, sqrt(1 + x1**2)]
domain:
  box: {BOX3}
""" + _tail(3), True, "driftless", "up_to_measure_zero", 3, {"singular_line": True}),
    Case("exp_tanh", f"""
states: [x1, x2, x3]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0, 0]
    u2: [0, exp(x1), tanh(x1)]
domain:
  box: {BOX3}
""" + _tail(3), True, "driftless", "up_to_measure_zero", 3),
    Case("abs_on_a_half_space", """
states: [x1, x2, x3]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0, 0]
    u2: [0, 1, abs(x1)]
domain:
  box: {x1: [0.5, 2], x2: [-1, 1], x3: [-1, 1]}
""" + _tail(3, "1, 0, 0"), True, "driftless", "up_to_measure_zero", 2),
    # g2 vanishes on the line x1 = 0 with its first bracket; the second bracket (0, 2) spans there,
    # one level beyond the default depth for d = 2, which check goes on to (not controllable before)
    Case("grushin_square_2d", """
states: [x1, x2]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0]
    u2: [0, x1**2]
domain:
  box: {x1: [-1, 1], x2: [-1, 1]}
""" + _tail(2), True, "driftless", "up_to_measure_zero", 3, {"singular_levels": (2, 3)}),
    # abs has a kink at its zero: g2 vanishes on x1 = 0 (rank 1 there at depth 1), and its bracket
    # (0, sign(x1)) spans beside it (the line was missed before: Newton bounced 1e-7 off the kink)
    Case("abs_kink_2d", """
states: [x1, x2]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0]
    u2: [0, abs(x1)]
domain:
  box: {x1: [-1, 1], x2: [-1, 1]}
""" + _tail(2), True, "driftless", "up_to_measure_zero", 2, {"singular_levels": (1, 2)}),
    Case("lti_double_integrator", """
states: [q, p]
controls: [u]
dynamics:
  A: [[0, 1], [0, 0]]
  B: [[0], [1]]
domain: {unbounded: true}
noise: forward
""" + _tail(2), True, "lti", "none", extra={"kalman_rank": 2}),
    # ---- not controllable
    Case("lti_uncontrollable_mode", """
states: [x1, x2, x3]
controls: [u]
dynamics:
  A: [[-1, 0, 0], [1, -2, 0], [0, 0, -3]]
  B: [[1], [0], [0]]
domain: {unbounded: true}
noise: forward
""" + _tail(3), False, "lti", "none", extra={"kalman_rank": 2}),
    Case("linear_third_coordinate_unmoved", """
states: [q, p, z]
controls: [u]
dynamics:
  drift: [p, 0, 0]
  inputs:
    u: [0, 1, 0]
domain: {unbounded: true}
noise: forward
""" + _tail(3), False, "lti", "none", extra={"kalman_rank": 2}),
    Case("commuting_fields_3d", f"""
states: [x1, x2, x3]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [1, 0, x2]
    u2: [0, 1, x1]
domain:
  box: {BOX3}
""" + _tail(3), False, "driftless", "none", extra={"rank": 2, "everywhere": True}),
    Case("x3_invariant", f"""
states: [x1, x2, x3]
controls: [u1, u2, u3]
dynamics:
  inputs:
    u1: [1, 0, 0]
    u2: [0, 1, 0]
    u3: [x2, -x1, 0]
domain:
  box: {BOX3}
""" + _tail(3), False, "driftless", "none",
         extra={"rank": 2, "everywhere": True, "positive_faces": ["x3 = -1", "x3 = 1"]}),
    Case("bilinear_rotation_scaling", """
states: [x1, x2]
controls: [u]
dynamics:
  drift: [x2, -x1]
  inputs:
    u: [x1, x2]
domain:
  box: {x1: [-1, 1], x2: [-1, 1]}
""" + _tail(2), False, "drift", "none", extra={"rank": 0, "drop_at": (0.0, 0.0)}),
    Case("input_vanishes_on_x_eq_0", """
states: [x, y]
controls: [u1, u2]
dynamics:
  inputs:
    u1: [x, 0]
    u2: [0, 1]
domain:
  box: {x: [-1, 1], y: [-1, 1]}
""" + _tail(2), False, "driftless", "none",
         extra={"rank": 1, "generic_rank": 2, "equations": ["x = 0"], "drop_coordinate": 0}),
]
IDS = [c.name for c in CORPUS]


def _write(case: Case, folder: Path) -> Path:
    path = folder / f"{case.name}.yaml"
    path.write_text(f"name: {case.name}\n{case.yaml.lstrip()}")
    return path


def _run_all(folder: Path) -> tuple[dict, float]:
    out, t0 = {}, time.perf_counter()
    for case in CORPUS:
        problem = load_problem(_write(case, folder))
        out[case.name] = run_check(problem, compile_system(problem))
    return out, time.perf_counter() - t0


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    res, _ = _run_all(tmp_path_factory.mktemp("corpus"))
    return res


@pytest.fixture(scope="module")
def numerical(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(check_lie, "SYMBOLIC_SECONDS", 0.0)
        res, _ = _run_all(tmp_path_factory.mktemp("corpus_numerical"))
    return res


def test_corpus_is_big_enough():
    assert len(CORPUS) >= 15
    assert sum(not c.controllable for c in CORPUS) >= 3
    assert len({c.name for c in CORPUS}) == len(CORPUS)


def _assert_known_answer(case: Case, r: dict) -> None:
    ctrl, lie = r["controllability"], r["controllability"]["lie"]
    assert r["system"]["class"] == case.cls
    assert ctrl["controllable"] is case.controllable, r["verdict"]["sentence"]
    assert r["verdict"]["status"] == case.status, r["verdict"]["sentence"]
    assert r["exit_code"] == check_exit_code(r) == case.exit_code
    assert ctrl["method"] in ("symbolic", "numerical", "kalman")
    if case.depth is not None:
        assert lie["full_rank_everywhere_depth"] == case.depth
        assert lie["rank"] == r["system"]["d"] and not lie["rank_drop"]["found"]
    x = case.extra
    if "kalman_rank" in x:
        assert r["lti"]["kalman_rank"] == x["kalman_rank"] and ctrl["basis"] == "kalman"
    if case.controllable:
        assert not r["boundary"]["positive_measure_failures"]
    elif case.cls != "lti":
        assert "not controllable" in r["verdict"]["sentence"] or "not even accessible" in r["verdict"]["sentence"]
    if "rank" in x:
        assert lie["rank"] == x["rank"] and lie["rank_drop"]["found"]
    if x.get("everywhere"):
        assert lie["rank_drop"]["everywhere"] and lie["full_rank_at_samples_depth"] is None
    if "generic_rank" in x:
        assert lie["generic_rank"] == x["generic_rank"] and not lie["rank_drop"]["everywhere"]
    if "drop_coordinate" in x:  # the drop is on the hypersurface, not at random samples
        pts = lie["rank_drop"]["points"]
        assert pts and all(abs(p[x["drop_coordinate"]]) < 1e-6 for p in pts)
    if "drop_at" in x:
        assert any(max(abs(a - b) for a, b in zip(p, x["drop_at"])) < 1e-6 for p in lie["rank_drop"]["points"])
    if "positive_faces" in x:
        assert r["boundary"]["positive_measure_failures"] == x["positive_faces"]
        assert all(s["status"] == POSITIVE for s in r["boundary"]["surfaces"] if s["surface"] in x["positive_faces"])
    if "singular_levels" in x:  # (first, last): singular points from level first, rank-deficient
        first, last = x["singular_levels"]  # at every level before last, all of full rank at last
        lv = lie["levels"]
        assert lie["full_rank_at_samples_depth"] <= first and len(lv) == last
        assert all(v["singular_points"] > 0 and v["singular_points_full_rank"] < v["singular_points"]
                   for v in lv[first - 1:last - 1])
        assert lv[last - 1]["singular_points_full_rank"] == lv[last - 1]["singular_points"] > 0
        assert all(abs(p[0]) < 1e-6 for p in lie["rank_drop"]["points"])
    if x.get("singular_line"):  # depth 2 spans off x1 = 0 only; depth 3 covers the line
        lv = lie["levels"]
        assert lie["full_rank_at_samples_depth"] == 2
        assert lv[1]["singular_points"] > 0 and lv[1]["singular_points_full_rank"] == 0
        assert lv[2]["singular_points_full_rank"] == lv[2]["singular_points"]


@pytest.mark.parametrize("case", CORPUS, ids=IDS)
def test_known_answer(case, results):
    r = results[case.name]
    _assert_known_answer(case, r)
    lie = r["controllability"]["lie"]
    x = case.extra
    if "spanning" in x:
        assert [b["name"] for b in lie["spanning_brackets"]] == x["spanning"]
    if "bracket" in x:
        name, fld = x["bracket"]
        assert {b["name"]: b["field"] for b in lie["spanning_brackets"]}[name] == fld
    if "equations" in x:  # sympy factors the determinant on the symbolic route
        assert lie["rank_drop"]["equations"] == x["equations"]
        assert f"rank drops to {x['rank']} < {r['system']['d']} on {x['equations'][0]}" in r["verdict"]["sentence"]


@pytest.mark.parametrize("case", [c for c in CORPUS if c.cls == "driftless"], ids=lambda c: c.name)
def test_the_loaders_bracket_depth_is_checks(case, results, tmp_path):
    """`problem.auto.bracket_depth` (numpy, torch-free; the rollout's miss advice reads it) gives
    check's depth of full rank at its samples, for every driftless system of the corpus."""
    from diffplan.problem.auto import bracket_depth

    f = tmp_path / f"{case.name}.yaml"
    f.write_text(case.yaml)
    p = load_problem(f)
    lie = results[case.name]["controllability"]["lie"]
    want, got = lie["full_rank_at_samples_depth"], bracket_depth(p.dynamics.inputs, p.states, p.domain)
    # check asks every sample, auto 90% of its points: a sample of check's within 1e-4 of the line
    # where g2 = (0, x1^2) vanishes to second order counts in check alone (grushin_square_2d)
    assert got == want or (got < want and lie["levels"][got - 1]["full_rank_fraction"] >= 0.9), (got, want)


@pytest.mark.parametrize("case", CORPUS, ids=IDS)
def test_numerical_route_gives_the_same_answer(case, numerical, results):
    r, ref = numerical[case.name], results[case.name]
    _assert_known_answer(case, r)
    if case.cls != "lti":
        assert r["controllability"]["method"] == "numerical"
        assert any("symbolic route disabled" in why for why in r["controllability"]["method_reasons"])
    assert [s["status"] for s in r["boundary"]["surfaces"]] == [s["status"] for s in ref["boundary"]["surfaces"]]
    for key in ("rank", "generic_rank", "full_rank_at_samples_depth", "full_rank_everywhere_depth"):
        assert r["controllability"]["lie"][key] == ref["controllability"]["lie"][key], key


def test_the_cli_exit_code_follows_the_verdict(tmp_path):
    from typer.testing import CliRunner

    from diffplan.cli import app

    runner = CliRunner()
    for case in CORPUS:
        path = _write(case, tmp_path)
        out = runner.invoke(app, ["check", str(path), "--json", "--cache-dir", str(tmp_path / "cache")])
        assert "internal error" not in out.output, out.output
        assert out.exit_code == case.exit_code, (case.name, out.output[-2000:])
        # what to change comes with a failure: in the JSON, and on stderr ("check failed: ...")
        failure = json.loads(out.stdout)["failure"]
        assert (failure is not None) == (case.exit_code == 1), (case.name, failure)
        assert ("check failed: " in out.stderr) == (case.exit_code == 1), (case.name, out.stderr)


def test_a_field_with_abs_is_shown_as_the_file_writes_it_and_its_zeros_as_equations(results):
    """The check names functions as a problem file does (abs, not sympy's Abs), and a failing set
    where abs(x1) (or a power of x1) vanishes reads x1 = 0."""
    r = results["abs_kink_2d"]
    assert r["system"]["inputs"]["g2"] == ["0", "abs(x1)"]
    sets = [s["failing_set"] for s in r["boundary"]["surfaces"] if s["failing_set"]]
    assert sets == ["x2 = -1, x1 = 0", "x2 = 1, x1 = 0"], sets
    assert "Abs" not in r["verdict"]["sentence"] and "x1 = 0" in r["verdict"]["sentence"]
