"""The problem loader: shipped problems, fingerprints, overrides, and golden error messages."""
from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest
import sympy
from conftest import PROBLEMS, ROOT, SHIPPED, TEST_PROBLEMS, shipped_ids

from diffplan.errors import ProblemError
from diffplan.geometry.shapes import Ball
from diffplan.numerics.distributions.kinds import (
    ForwardNoise,
    GaussianTarget,
    MixtureTarget,
    UniformNoise,
    UniformTarget,
)
from diffplan.problem.loader import load_problem, load_problem_text
from diffplan.problem.nodes import NodeReader
from diffplan.problem.options import STAGE_OPTIONS
from diffplan.problem.overrides import parse_override
from diffplan.problem.writer import render_init
from diffplan.problem.yamlpos import compose

BASE = """\
states: [x, y, theta]
controls: [v, omega]
dynamics:
  inputs:
    v: [cos(theta), sin(theta), 0]
    omega: [0, 0, 1]
domain:
  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}
  periodic: [theta]
target: {gaussian: {mean: [0, 0, 0], cov: 0.2}}
horizon: 5.0
dt: 0.05
"""
UNICYCLE_INPUTS = """\
  inputs:
    v: [cos(theta), sin(theta), 0]
    omega: [0, 0, 1]"""


def load(text, overrides=()):
    return load_problem_text(text, file="p.yaml", overrides=overrides)


def error_of(text, overrides=()) -> str:
    with pytest.raises(ProblemError) as info:
        load(text, overrides)
    return str(info.value)


# ------------------------------------------------------------ shipped problems
def test_a_mean_on_a_periodic_coordinate_is_taken_modulo_its_period():
    """A heading of -0.3 on a window [0, 2 pi] is the point 2 pi - 0.3 of the circle: the same
    problem (and keys) as that written out, where it was refused as outside the domain."""
    seam = BASE.replace("theta: [-pi, pi]}", "theta: [0, 2*pi]}")
    a = load(seam.replace("mean: [0, 0, 0]", "mean: [0, 0, -0.3]"))
    b = load(seam.replace("mean: [0, 0, 0]", f"mean: [0, 0, {2 * np.pi - 0.3!r}]"))
    assert a.target.mean[2] == pytest.approx(2 * np.pi - 0.3, abs=1e-12)
    assert a.fingerprint("rollout") == b.fingerprint("rollout")
    # a linear coordinate is not wrapped
    assert "x = 7 is not in [-3, 3]" in error_of(seam.replace("mean: [0, 0, 0]", "mean: [7, 0, -0.3]"))


def test_every_shipped_problem_is_here():
    assert shipped_ids() == ["car", "five_d_bilinear", "lti_bistable", "plane_box", "room", "unicycle",
                            "unicycle_obstacles", "unstable_oscillator"]


@pytest.mark.parametrize("path", SHIPPED, ids=shipped_ids())
def test_shipped_problem_loads(path):
    p = load_problem(path)
    assert p.name == path.stem and p.description
    assert p.source == path.resolve()
    assert [k for k, _ in p.sections] == ["states", "controls", "bounds", "dynamics", "domain", "obstacles",
                                          "target", "start", "noise", "horizon", "dt", *STAGE_OPTIONS]
    assert 0 < p.dt <= p.horizon


def test_unicycle_matches_the_paper_table():
    p = load_problem(PROBLEMS / "unicycle.yaml")
    th = sympy.Symbol("theta", real=True)
    assert p.states == ("x", "y", "theta") and p.controls == ("v", "omega")
    assert p.dynamics.drift == (0, 0, 0)
    assert p.dynamics.inputs == ((sympy.cos(th), sympy.sin(th), 0), (0, 0, 1))
    assert not p.dynamics.is_lti and p.dynamics.is_driftless
    assert p.domain.lower == (-3.0, -3.0, -np.pi) and p.domain.upper == (3.0, 3.0, np.pi)
    assert p.domain.periodic == (2,)
    assert p.target == GaussianTarget((0.0, 0.0, 0.0), tuple(tuple(0.2 * np.eye(3)[i]) for i in range(3)))
    assert p.noise == UniformNoise()
    assert (p.horizon, p.dt) == (5.0, 0.05)
    # no tuning key since 2026-12-24: every stage option is the default or auto's
    assert (p.train.algorithm, p.forward.particles, p.forward.snapshots, p.forward.substeps) == ("score", 8000, 50, 4)
    assert (p.train.bandwidth_scale, p.train.fit_particles, p.train.walls) == (0.75, 0, "renormalize")
    assert (p.train.epochs, p.train.batch_size, p.train.lr, p.train.extra_queries) == (2000, 4096, 1e-3, 2000)
    assert p.rollout.particles == 2000 and p.report.plot == ("x", "y")


def test_unicycle_obstacles():
    p = load_problem(PROBLEMS / "unicycle_obstacles.yaml")
    assert p.horizon == 10.0
    assert p.obstacles == (Ball((0, 1), (0.0, 1.8), 0.6), Ball((0, 1), (0.0, -1.8), 0.6))


def test_five_d_bilinear_split_from_xdot():
    p = load_problem(PROBLEMS / "five_d_bilinear.yaml")
    x1, x2, x3, x4, x5 = p.symbols()
    assert p.dynamics.drift == (0,) * 5
    assert p.dynamics.inputs == ((1, 0, x2, x3, x4), (0, 1, 0, 0, 0))
    assert p.domain.lower == (-4.0,) * 5 and p.domain.upper == (4.0,) * 5
    assert np.allclose(p.target.cov, 0.5 * np.eye(5))
    assert (p.horizon, p.train.algorithm, p.train.loss) == (6.0, "kl", "energy")


def test_lti_bistable():
    p = load_problem(PROBLEMS / "lti_bistable.yaml")
    assert p.dynamics.A == ((0, 1, 0, 0), (0, 1, 0, 0), (0, 0, 0, 1), (0, 0, 0, 1))
    assert p.dynamics.B == ((0, 0), (1, 0), (0, 0), (0, 1))
    x1, x2, x3, x4 = p.symbols()
    assert p.dynamics.drift == (x2, x2, x4, x4)
    assert not p.domain.bounded and p.noise == ForwardNoise()
    assert p.target == MixtureTarget((0.5, 0.5), ((-5.0, 0.0, 5.0, 0.0), (5.0, 0.0, -5.0, 0.0)),
                                     (((0.0,) * 4,) * 4,) * 2)
    r = p.rollout
    assert (r.integrator, r.grid, r.eps, r.dirac_radius, p.dt) == ("rk4", "dense_end", 7.8e-5, 0.05, 0.01)
    assert p.train.algorithm == "gramian"


# ----------------------------------------------------------------- fingerprints
def test_xdot_and_inputs_forms_give_the_same_system():
    a = load_problem(PROBLEMS / "unicycle.yaml")
    b = load_problem(TEST_PROBLEMS / "unicycle_xdot.yaml")
    assert a.dynamics == b.dynamics
    for section, _ in a.sections:
        assert a.fingerprint(section) == b.fingerprint(section), section


def test_matrix_and_expression_forms_give_the_same_fingerprint():
    a = load_problem(PROBLEMS / "lti_bistable.yaml")
    text = (PROBLEMS / "lti_bistable.yaml").read_text()
    start, end = text.index("dynamics:"), text.index("domain:")
    b = load(text[:start] + "dynamics:\n  xdot: [x2, x2 + u1, x4, x4 + u2]\n" + text[end:])
    assert b.dynamics.A == a.dynamics.A and b.dynamics.B == a.dynamics.B
    assert a.fingerprint("dynamics") == b.fingerprint("dynamics")


def test_description_changes_no_fingerprint_and_horizon_only_its_own():
    a = load(BASE)
    b = load("description: something else entirely\nname: other\n" + BASE)
    c = load(BASE.replace("horizon: 5.0", "horizon: 6.0"))
    assert a.sections == b.sections
    changed = [k for (k, va), (_, vc) in zip(a.sections, c.sections) if va != vc]
    assert changed == ["horizon"]
    assert a.fingerprint("horizon") == 5.0 and c.fingerprint("horizon") == 6.0


def test_fingerprints_are_canonical_json():
    import json

    for path in SHIPPED:
        p = load_problem(path)
        for section, value in p.sections:
            assert json.loads(json.dumps(value)) == value, section
    with pytest.raises(KeyError):
        p.fingerprint("description")


def test_writing_every_default_explicitly_changes_no_key():
    a = load(BASE)
    extra = []
    for sec, cls in STAGE_OPTIONS.items():
        opts = getattr(a, sec)
        body = ", ".join(f"{f.name}: {_flow(getattr(opts, f.name))}" for f in dataclasses.fields(cls))
        extra.append(f"{sec}: {{{body}}}")
    b = load(BASE + "noise: {uniform: {}}\nobstacles: []\n" + "\n".join(extra) + "\n")
    assert a.sections == b.sections


def _flow(v):
    if isinstance(v, tuple):
        return "[" + ", ".join(map(str, v)) + "]"
    return repr(v) if isinstance(v, float) else str(v)


def test_overrides_apply_and_count_in_the_key():
    a = load(BASE)
    b = load(BASE, ["train.epochs=200", "forward.particles=5000", "report.plot=[x, theta]"])
    assert (b.train.epochs, b.forward.particles, b.report.plot) == (200, 5000, ("x", "theta"))
    assert a.fingerprint("train") != b.fingerprint("train")
    assert a.fingerprint("rollout") == b.fingerprint("rollout")
    c = load(BASE + "obstacles:\n  - {ball: {center: {x: 1, y: 1}, radius: 0.5}}\n",
             ["obstacles[0].ball.radius=0.25", "horizon=2"])
    assert c.obstacles[0].radius == 0.25 and c.horizon == 2.0
    d = load(BASE, ["target={gaussian: {mean: [1, 0, 0], cov: [0.1, 0.2, 0.3]}}"])
    assert np.allclose(d.target.cov, np.diag([0.1, 0.2, 0.3]))


def test_parse_override():
    ov = parse_override("train.epochs=200")
    assert (ov.key, ov.path, ov.value) == ("train.epochs", ("train", "epochs"), 200)
    ov = parse_override("obstacles[1].ball.center={x: 1}")
    assert ov.path == ("obstacles", 1, "ball", "center") and ov.value == {"x": 1}
    assert parse_override("report.plot=[x, y]").value == ["x", "y"]
    with pytest.raises(ProblemError, match="expected key.path=value"):
        parse_override("train.epochs")
    with pytest.raises(ProblemError, match="invalid key path"):
        parse_override("train..epochs=1")


# ------------------------------------------------------------------- features
def test_node_reader_reads_bare_yaml_without_a_problem():
    # the generic reader needs no states: its located messages come from the node alone
    r = NodeReader()
    a = r.mapping(compose("a: {b: 3.5, c: [1, 2]}\n", "f.yaml"), "", ("a",))["a"]
    e = r.mapping(a, "a", ("b", "c"))
    assert r.number(e["b"], "a.b", gt=3.0) == 3.5
    with pytest.raises(ProblemError, match=r"^f\.yaml:1:8: a\.b: expected an integer, got 3\.5$"):
        r.integer(e["b"], r.join("a", "b"))
    with pytest.raises(ProblemError, match=r"^f\.yaml:1:13: a: unknown key `c` \(did you mean `cc`\?\)$"):
        r.mapping(a, "a", ("b", "cc"))
    with pytest.raises(ProblemError, match=r"^g\.yaml:1:1: box\.x: lower must be < upper, got \[2, 1\]$"):
        r.interval(compose("[2, 1]", "g.yaml"), "box.x")


def test_lti_detected_from_expressions():
    p = load(BASE.replace(UNICYCLE_INPUTS, "  drift: [2*y, -x + 3*y, 0]\n  inputs: {v: [0, 1, 0], omega: [0, 0, 1]}"))
    assert p.dynamics.A == ((0.0, 2.0, 0.0), (-1.0, 3.0, 0.0), (0.0, 0.0, 0.0))
    assert p.dynamics.B == ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0))
    assert p.noise == ForwardNoise()  # drift and no noise given
    not_lti = [
        "  drift: [1 + y, 0, 0]\n  inputs: {v: [0, 1, 0], omega: [0, 0, 1]}",  # affine, not linear
        "  drift: [sin(y), 0, 0]\n  inputs: {v: [0, 1, 0], omega: [0, 0, 1]}",
        "  drift: [y, 0, 0]\n  inputs: {v: [0, x, 0], omega: [0, 0, 1]}",  # state-dependent input
    ]
    for dyn in not_lti:
        q = load(BASE.replace(UNICYCLE_INPUTS, dyn))
        assert q.dynamics.A is None and not q.dynamics.is_lti


def test_parameters_are_substituted():
    text = BASE.replace("controls:", "parameters: {r: 0.5, w: 2*r}\ncontrols:").replace(
        "v: [cos(theta), sin(theta), 0]", "v: [r*cos(theta), w*sin(theta), 0]")
    p = load(text)
    th = sympy.Symbol("theta", real=True)
    assert p.parameters == (("r", 0.5), ("w", 1.0))
    assert p.dynamics.inputs[0] == (0.5 * sympy.cos(th), sympy.sin(th), 0)
    assert not any(s.name in ("r", "w") for e in p.dynamics.inputs[0] for s in e.free_symbols)


def test_numeric_fields_take_constant_expressions_of_the_parameters():
    # the format page promises `2*r` in a radius; it was refused ("expected a number, got '2*r'")
    text = BASE.replace("controls:", "parameters: {r: 0.5, L: 3}\ncontrols:").replace(
        "x: [-3, 3]", "x: [-L, L]") + "obstacles: [{ball: {center: {x: L - r, y: 0}, radius: 2*r}}]\n"
    p = load(text)
    assert p.domain.lower[0] == -3.0 and p.domain.upper[0] == 3.0
    assert p.obstacles[0].radius == 1.0 and p.obstacles[0].center[0] == 2.5
    msg = error_of(text.replace("radius: 2*r", "radius: 2*q"))
    assert "p.yaml:" in msg and "obstacles[0].ball.radius" in msg and "pi, r, L" in msg and "'2*q'" in msg


def test_defaults():
    p = load(BASE)
    assert p.name == "p" and p.description == "" and p.source is None
    assert p.noise == UniformNoise() and p.obstacles == ()
    assert p.report.plot == ("x", "y")
    # the defaults, with `auto` decided for a score problem (diffplan.problem.auto)
    assert p.train == STAGE_OPTIONS["train"](algorithm="score", extra_queries=2000, walls="renormalize",
                                             bandwidth_scale=0.75)
    assert (p.forward.substeps, p.forward.spacing) == (4, "dense_start")


def test_targets():
    p = load(BASE.replace("target: {gaussian: {mean: [0, 0, 0], cov: 0.2}}",
                          "target: {uniform: {box: {x: [-0.5, 0.5]}}}"))
    assert p.target == UniformTarget((-0.5, -3.0, -np.pi), (0.5, 3.0, np.pi))
    p = load(BASE.replace("target: {gaussian: {mean: [0, 0, 0], cov: 0.2}}",
                          "target: {mixture: [{weight: 1, mean: [1, 0, 0], cov: 0},"
                          " {weight: 3, mean: [-1, 0, 0], cov: [[1, 0.5, 0], [0.5, 1, 0], [0, 0, 1]]}]}"))
    assert p.target.weights == (0.25, 0.75)
    assert p.target.covs[1][0] == (1.0, 0.5, 0.0)


def test_a_csv_header_names_the_columns_in_any_order(tmp_path, load_text):
    """A header row of the state names takes the columns by name (it was refused unless in the
    states' order); a header that misses a state or names another is an error that says which."""
    pts = np.random.default_rng(1).uniform(-1, 1, size=(20, 3))
    text = BASE.replace("target: {gaussian: {mean: [0, 0, 0], cov: 0.2}}", "target: {samples: pts.csv}")
    rows = lambda cols: "\n".join(",".join(repr(float(pts[i, j])) for j in cols) for i in range(len(pts)))  # noqa: E731
    (tmp_path / "pts.csv").write_text("theta,x,y\n" + rows([2, 0, 1]) + "\n")
    assert np.array_equal(load_text(text).target.samples, pts)
    (tmp_path / "pts.csv").write_text("x,y,theta\n" + rows([0, 1, 2]) + "\n")
    assert np.array_equal(load_text(text).target.samples, pts)
    (tmp_path / "pts.csv").write_text("x,y,z\n" + rows([0, 1, 2]) + "\n")
    with pytest.raises(ProblemError, match=r"the header 'x,y,z' does not name each state once: not a state: z; "
                                           r"missing: theta \(the states: x, y, theta\)"):
        load_text(text)
    (tmp_path / "pts.csv").write_text("x,x,y\n" + rows([0, 1, 2]) + "\n")
    with pytest.raises(ProblemError, match="missing: theta"):
        load_text(text)


def test_samples_target(tmp_path, load_text):
    pts = np.random.default_rng(0).uniform(-1, 1, size=(50, 3))
    np.save(tmp_path / "pts.npy", pts)
    text = BASE.replace("target: {gaussian: {mean: [0, 0, 0], cov: 0.2}}", "target: {samples: pts.npy}")
    p = load_text(text)
    assert np.array_equal(p.target.samples, pts) and not p.target.samples.flags.writeable
    assert p.target.sha256 == hashlib.sha256((tmp_path / "pts.npy").read_bytes()).hexdigest()
    assert p.fingerprint("target") == {"kind": "samples", "sha256": p.target.sha256}
    np.save(tmp_path / "pts.npy", pts[:, :2])
    with pytest.raises(ProblemError, match=r"must hold an array of shape \(n, 3\), got \(50, 2\)"):
        load_text(text)
    np.save(tmp_path / "pts.npy", np.array([object()] * 3, dtype=object), allow_pickle=True)
    with pytest.raises(ProblemError, match="not a readable .npy array"):
        load_text(text)  # allow_pickle=False: an object array is refused, never unpickled
    np.save(tmp_path / "pts.npy", pts * 10)
    with pytest.raises(ProblemError, match="samples lie outside the domain"):
        load_text(text)


UNTUNED = sorted((ROOT / "benchmarks" / "untuned").glob("*.yaml"))


@pytest.mark.parametrize("like", [None, *SHIPPED, *UNTUNED],
                         ids=["default", *shipped_ids(), *(f"untuned/{p.stem}" for p in UNTUNED)])
def test_render_init_is_a_valid_problem_with_the_same_keys(like, load_text):
    from diffplan.pipeline.runner import Pipeline

    base = None if like is None else load_problem(like)
    text = render_init("fresh", base)
    assert text.startswith("#") and "train:" in text
    p = load_text(text)
    assert p.name == "fresh"
    if base is None:
        assert "algorithm: auto" in text  # the example leaves auto to adapt as it is edited
        return
    assert p.sections == base.sections
    # every stage's key: the options `auto` decided are written `auto`, a warm start's score fit and
    # fine-tune apart (the car's top-level epochs 120 once made its score fit 120 epochs), and the
    # parameters kept (tan(phi)/L with L = 0.5 read back as 2*tan(phi), another key)
    stages = ["check", "forward", "train", "rollout", "report", "robustness"]
    stages += ["start_forward", "start_train"] if base.start is not None else []
    mine, theirs = Pipeline(p), Pipeline(base)
    assert {s: mine.key(s) for s in stages} == {s: theirs.key(s) for s in stages}
    assert dict(p.parameters) == dict(base.parameters)


# ------------------------------------------------------------- golden errors
GOLDEN = [
    ("unknown key", BASE + "horizn: 3\n",
     "p.yaml:13:1: unknown key `horizn` (did you mean `horizon`?)"),
    ("unknown option", BASE + "train: {epoch: 3}\n",
     "p.yaml:13:9: train: unknown option `epoch` (did you mean `epochs`?)"),
    ("undeclared symbol", BASE.replace("sin(theta), 0]", "sin(phi), 0]"),
     "p.yaml:5:25: dynamics.inputs.v[1]: undeclared symbol `phi` (did you mean `pi`?); "
     "declared: states x, y, theta; controls v, omega"),
    ("vector length", BASE.replace("omega: [0, 0, 1]", "omega: [0, 1]"),
     "p.yaml:6:12: dynamics.inputs.omega: expected 3 expressions (one per state: x, y, theta), got 2"),
    ("non-affine", BASE.replace(UNICYCLE_INPUTS, "  xdot: [v**2*cos(theta), v*sin(theta), omega]"),
     "p.yaml:4:10: dynamics.xdot[0]: not affine in the controls: the second derivative in v of "
     "v**2*cos(theta) is 2*cos(theta), not 0"),
    ("control in a function", BASE.replace(UNICYCLE_INPUTS, "  xdot: [v*cos(theta), v*sin(theta), abs(omega)]"),
     "p.yaml:4:38: dynamics.xdot[2]: not affine in the controls: control `omega` appears inside abs(omega)"),
    ("negative radius", BASE + "obstacles:\n  - {ball: {center: {x: 0, y: 1}, radius: -0.5}}\n",
     "p.yaml:14:43: obstacles[0].ball.radius: must be > 0, got -0.5"),
    ("non-PSD cov", BASE.replace("cov: 0.2}", "cov: [[1, 2, 0], [2, 1, 0], [0, 0, 1]]}"),
     "p.yaml:10:43: target.gaussian.cov: must be positive semi-definite; its smallest eigenvalue is -1"),
    ("non-symmetric cov", BASE.replace("cov: 0.2}", "cov: [[1, 0.5, 0], [0.2, 1, 0], [0, 0, 1]]}"),
     "p.yaml:10:43: target.gaussian.cov: must be symmetric; target.gaussian.cov[0][1] = 0.5 but "
     "target.gaussian.cov[1][0] = 0.2"),
    ("dt > horizon", BASE.replace("dt: 0.05", "dt: 10"), "p.yaml:12:5: dt: must be <= horizon (5), got 10"),
    ("dt <= 0", BASE.replace("dt: 0.05", "dt: 0"), "p.yaml:12:5: dt: must be > 0, got 0"),
    ("obstacle outside", BASE + "obstacles:\n  - {ball: {center: {x: 5, y: 1}, radius: 0.5}}\n",
     "p.yaml:14:21: obstacles[0].ball.center: the ball (center (5, 1), radius 0.5) lies outside "
     "the domain (x in [-3, 3], y in [-3, 3])"),
    ("target outside", BASE.replace("mean: [0, 0, 0]", "mean: [4, 0, 0]"),
     "p.yaml:10:27: target.gaussian.mean: (4, 0, 0) lies outside the domain: x = 4 is not in [-3, 3]"),
    ("uniform across a seam", BASE.replace("theta: [-pi, pi]}", "theta: [0, 2*pi]}").replace(
        "target: {gaussian: {mean: [0, 0, 0], cov: 0.2}}",
        "target: {uniform: {box: {x: [-1, 1], y: [-1, 1], theta: [-0.5, 0.5]}}}"),
     "p.yaml:10:57: target.uniform.box.theta: [-0.5, 0.5] reaches outside the domain: theta = -0.5 is not "
     "in [0, 6.28318530718]; `theta` wraps, but a uniform interval must lie inside its window "
     "[0, 6.28318530718]: to straddle the seam at 0, shift the window in domain.box (for example "
     "theta: [-3.14159265359, 3.14159265359])"),
    ("target in obstacle", BASE + "obstacles:\n  - {box: {lower: {x: -1, y: -1}, upper: {x: 1, y: 1}}}\n",
     "p.yaml:10:27: target.gaussian.mean: (0, 0, 0) lies inside obstacles[0]"),
    ("state without bounds", BASE.replace(", theta: [-pi, pi]", ""),
     "p.yaml:8:8: domain.box: state `theta` has no interval; a bounded domain needs [lower, upper] "
     "for every state (or use `domain: {unbounded: true}`)"),
    ("duplicate name", BASE.replace("controls: [v, omega]", "controls: [v, x]"),
     "p.yaml:2:15: controls[1]: `x` is already declared as a state"),
    ("bad choice", BASE + "train: {algorithm: scor}\n",
     "p.yaml:13:20: train.algorithm: must be one of auto, score, kl, gramian, kde; got 'scor' "
     "(did you mean `score`?)"),
    ("wrong type", BASE + "forward: {particles: many}\n",
     "p.yaml:13:22: forward.particles: expected an integer or one of auto, got 'many'"),
    ("option range", BASE + "train: {val_fraction: 0.7}\n",
     "p.yaml:13:23: train.val_fraction: must be <= 0.5, got 0.7"),
    ("check depth", BASE + "check: {depth: 9}\n", "p.yaml:13:16: check.depth: must be <= 8, got 9"),
    ("bandwidth", BASE + "train: {bandwidth: scot}\n",
     "p.yaml:13:20: train.bandwidth: expected a number or one of scott, silverman, got 'scot' "
     "(did you mean `scott`?)"),
    ("plot", BASE + "report: {plot: [x, z]}\n",
     "p.yaml:13:20: report.plot[1]: unknown state `z`; states: x, y, theta"),
    ("uniform noise unbounded", BASE.replace("  box: {x: [-3, 3], y: [-3, 3], theta: [-pi, pi]}\n"
                                             "  periodic: [theta]", "  unbounded: true") + "noise: {uniform: {}}\n",
     "p.yaml:12:8: noise: uniform noise needs a bounded domain, and the domain is unbounded; "
     "use `noise: forward` or `noise: {gaussian: ...}`"),
    ("code in an expression", BASE.replace("sin(theta), 0]", "\"__import__('os').system('touch PWNED')\", 0]"),
     "p.yaml:5:22: dynamics.inputs.v[1]: attribute access (`.system`) is not allowed"),
    ("huge power", BASE.replace("sin(theta), 0]", "9**9**9**9, 0]"),
     "p.yaml:5:24: dynamics.inputs.v[1]: exponent too large: |387420489| > 100"),
    ("two forms", BASE.replace("  inputs:", "  xdot: [v, v, v]\n  inputs:", 1),
     "p.yaml:4:3: dynamics: give the dynamics in one form: drift/inputs, xdot, or A/B matrices; "
     "got drift/inputs and xdot"),
    ("yaml syntax", BASE + "train: {epochs: [1, 2}\n",
     "p.yaml:13:22: invalid YAML: while parsing a flow sequence expected ',' or ']', but got '}'"),
    ("duplicate key", BASE + "horizon: 3\n", "p.yaml:13:1: duplicate key `horizon` (first at line 11)"),
    ("empty file", "", "p.yaml:1:1: missing required key `states`"),
]


@pytest.mark.parametrize("text, expected", [g[1:] for g in GOLDEN], ids=[g[0] for g in GOLDEN])
def test_golden_error(text, expected, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert error_of(text) == expected
    assert not (tmp_path / "PWNED").exists()


GOLDEN_SET = [
    ("train.epochs=abc", "--set train.epochs: train.epochs: expected an integer, got 'abc'"),
    ("train.epoch=3", "--set train.epoch: train: unknown option `epoch` (did you mean `epochs`?)"),
    ("horizon=-1", "--set horizon: horizon: must be > 0, got -1"),
    ("traim.epochs=3", "--set traim.epochs: unknown key `traim` (did you mean `train`?)"),
    ("obstacles[0].ball.radius=1",
     "--set obstacles[0].ball.radius: there is no `obstacles` list to index; set the whole list instead"),
    ("train.epochs", "--set train.epochs: expected key.path=value, e.g. train.epochs=200"),
    ("train.epochs=[1", "--set train.epochs: invalid YAML value '[1': expected ',' or ']', but got '<stream end>'"),
]


@pytest.mark.parametrize("override, expected", GOLDEN_SET, ids=[g[0] for g in GOLDEN_SET])
def test_golden_override_error(override, expected):
    with pytest.raises(ProblemError) as info:
        load(BASE, [override])
    assert str(info.value) == expected
    assert info.value.location is None and info.value.file.startswith("--set ")


def test_golden_error_from_a_file(monkeypatch):
    monkeypatch.chdir(ROOT)
    with pytest.raises(ProblemError) as info:
        load_problem("tests/problems/bad_radius.yaml")
    err = info.value
    assert str(err) == "tests/problems/bad_radius.yaml:14:39: obstacles[0].ball.radius: must be > 0, got -0.5"
    assert err.path == "obstacles[0].ball.radius"
    assert (err.location.line, err.location.col) == (14, 39)
    with pytest.raises(ProblemError) as info:
        load_problem("tests/problems/bad_syntax.yaml")
    assert str(info.value).startswith("tests/problems/bad_syntax.yaml:3:")
    with pytest.raises(ProblemError, match="no such problem file"):
        load_problem("tests/problems/missing.yaml")


def test_small_test_problem_loads():
    p = load_problem(TEST_PROBLEMS / "integrator2d.yaml")
    assert p.dynamics.is_lti and p.dynamics.A == ((0.0, 0.0), (0.0, 0.0))
    assert p.noise == UniformNoise() and p.train.algorithm == "kde"


# ------------------------------------------------------------ per-algorithm train blocks
BLOCKS = BASE + """\
train:
  algorithm: score
  epochs: 400
  lr: 3.0e-3
  score: {epochs: 900}
  kl: {epochs: 7, lr: 0.01}
"""


@pytest.mark.parametrize("overrides, algorithm, epochs, lr", [
    ((), "score", 900, 3e-3),                                   # the running algorithm's block
    (("train.algorithm=kl",), "kl", 7, 0.01),                   # another algorithm, its block
    (("train.algorithm=kde",), "kde", 400, 3e-3),               # no block: the top-level values
    (("train.algorithm=kl", "train.epochs=3"), "kl", 3, 0.01),  # --set wins over the block
    (("train.algorithm=kl", "train.kl.epochs=5"), "kl", 5, 0.01),
    (("train.algorithm=kl", "train.epochs=3", "train.kl.epochs=5"), "kl", 5, 0.01),  # the block's --set wins
    (("train.epochs=3", "train.kl.epochs=5"), "score", 3, 3e-3),  # over the file's score block too
])
def test_train_blocks_apply_to_their_algorithm(overrides, algorithm, epochs, lr):
    p = load(BLOCKS, overrides)
    assert (p.train.algorithm, p.train.epochs, p.train.lr) == (algorithm, epochs, lr)


def test_train_blocks_change_the_key_only_through_the_values_they_set():
    same = load(BLOCKS.replace("  score: {epochs: 900}\n", "").replace("epochs: 400", "epochs: 900"))
    assert load(BLOCKS).fingerprint("train") == same.fingerprint("train")


def test_auto_picks_its_block_after_resolving():
    p = load(BLOCKS.replace("algorithm: score", "algorithm: auto"))
    assert p.train.epochs == 900  # auto on a bounded nonlinear problem is score


@pytest.mark.parametrize("change, message", [
    (("kl: {epochs: 7", "kl: {algorithm: score, epochs: 7"), "p.yaml:18:8: train.kl: unknown option `algorithm`"),
    (("kl: {epochs: 7", "kl: {epoch: 7"), "did you mean `epochs`?"),
    (("kl: {epochs: 7", "kl: {epochs: -7"), "p.yaml:18:16: train.kl.epochs: must be >= 0, got -7"),
])
def test_train_blocks_are_validated_whichever_algorithm_runs(change, message):
    assert message in error_of(BLOCKS.replace(*change))


# ------------------------------------------------------------ train.init: score (Algorithm 1 warm start)
def test_kl_warm_start_reads_the_score_options_outside_the_kl_block():
    warm = BLOCKS.replace("kl: {epochs: 7, lr: 0.01}", "kl: {epochs: 7, lr: 0.01, init: score}")
    p = load(warm, ("train.algorithm=kl",))
    assert (p.train.algorithm, p.train.init, p.train.epochs, p.train.lr) == ("kl", "score", 7, 0.01)
    # the score network it starts from is fitted as `train.algorithm=score` would fit it
    score = load(warm).train
    assert p.train_init == dataclasses.replace(score, init="none")
    assert (p.train_init.algorithm, p.train_init.epochs, p.train_init.lr) == ("score", 900, 3e-3)
    # what the warm start reads is part of the train key; the forward process follows it
    assert p.fingerprint("train")["init_options"]["epochs"] == 900
    other = load(warm.replace("score: {epochs: 900}", "score: {epochs: 901}"), ("train.algorithm=kl",))
    assert other.fingerprint("train") != p.fingerprint("train")
    from diffplan.stages.forward.stage import resolve_process
    assert resolve_process(p) == "system"
    # without it, nothing changes: no init options, the isotropic process of Algorithm 1
    cold = load(BLOCKS, ("train.algorithm=kl",))
    assert cold.train_init is None and "init_options" not in cold.fingerprint("train")
    assert resolve_process(cold) == "isotropic"
    # init is an Algorithm 1 option: the score run ignores it, and --set can switch it off
    assert load(warm).train_init is None
    assert load(warm, ("train.algorithm=kl", "train.init=none")).train_init is None


def test_kl_block_algorithm2_options_set_the_warm_start_only():
    warm = BLOCKS.replace("kl: {epochs: 7, lr: 0.01}",
                          "kl: {epochs: 7, lr: 0.01, init: score, bandwidth_scale: 0.3, extra_queries: 50}")
    p = load(warm, ("train.algorithm=kl",))
    # Algorithm 2's own options in the kl block reach the score fit it starts from ...
    assert (p.train_init.bandwidth_scale, p.train_init.extra_queries) == (0.3, 50)
    # ... while its epochs and lr stay the score fit's, and the score run never sees them
    assert (p.train_init.epochs, p.train_init.lr) == (900, 3e-3)
    score = load(warm).train
    assert (score.bandwidth_scale, score.extra_queries) == (0.75, 2000)  # score's auto, not the block's 0.3, 50
    assert p.fingerprint("train")["init_options"]["bandwidth_scale"] == 0.3
    # --set on the block wins, as for any block option
    q = load(warm, ("train.algorithm=kl", "train.kl.bandwidth_scale=0.5"))
    assert q.train_init.bandwidth_scale == 0.5
    # options the kl block does not name come from outside it
    plain = load(BLOCKS.replace("kl: {epochs: 7, lr: 0.01}", "kl: {epochs: 7, init: score}")
                 .replace("score: {epochs: 900}", "score: {epochs: 900, bandwidth_scale: 0.6}"),
                 ("train.algorithm=kl",))
    assert plain.train_init.bandwidth_scale == 0.6


def test_kl_init_is_validated():
    bad = BLOCKS.replace("kl: {epochs: 7, lr: 0.01}", "kl: {epochs: 7, lr: 0.01, init: scor}")
    msg = error_of(bad)
    assert "train.kl.init" in msg and "`score`" in msg, msg


def test_rollout_handover_needs_a_noise_density():
    """rollout.handover compares the forward density with p_n: `noise: forward` has none."""
    text = BASE + "noise: forward\nrollout: {particles: 10, handover: 0.1}\n"
    msg = error_of(text)
    assert msg.startswith("p.yaml:14:36: rollout.handover:") and "noise: forward" in msg, msg
    assert "--set rollout.handover" in error_of(BASE + "noise: forward\n", ("rollout.handover=0.1",))
    assert load(text, ("rollout.handover=0",)).rollout.handover == 0.0
    p = load(BASE + "noise: {uniform: {}}\nrollout: {handover: 0.1, handover_bandwidth_scale: 0.35}\n")
    assert (p.rollout.handover, p.rollout.handover_bandwidth_scale) == (0.1, 0.35)
    assert "rollout.handover" in error_of(BASE + "rollout: {handover: -1}\n")
