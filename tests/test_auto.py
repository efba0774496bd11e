"""`auto` stage options: each rule's known answer, the keys they leave alone, where users see them."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import CAR, PROBLEMS, ROOT, UNICYCLE

from diffplan.problem import auto as A
from diffplan.problem.loader import load_problem

LTI = """
states: [p, q]
controls: [u]
dynamics: {{A: [[0.1, 1], [-1, 0.1]], B: [[0], [{b}]]}}
domain: {{unbounded: true}}
target: {target}
horizon: {horizon}
dt: {dt}
"""
DIRACS = "{mixture: [{weight: 0.5, mean: [-1, 0], cov: 0}, {weight: 0.5, mean: [1, 0], cov: 0}]}"
GAUSS = "{gaussian: {mean: [0, 0], cov: 0.1}}"
DRIFTLESS = """
states: [x, y]
controls: [u, v]
dynamics: {inputs: {u: [1, 0], v: [0, 1]}}
domain: {box: {x: [-1, 1], y: [-1, 1]}}
target: {gaussian: {mean: [0, 0], cov: 0.1}}
horizon: 2.0
dt: 0.05
"""


def lti(load_text, target=DIRACS, b=1, horizon=4.0, dt=0.01, overrides=()):
    return load_text(LTI.format(target=target, b=b, horizon=horizon, dt=dt), overrides)


def resolved(problem) -> dict:
    return {k: (v, why) for k, v, why in problem.resolved}


def test_dirac_eps_is_the_time_the_forward_spread_reaches_a_quarter_radius(load_text):
    p = lti(load_text)
    # lambda = max(1, |B|^2) = 1: eps = r^2 / (2 * 4^2) = 0.05^2 / 32 = 7.8125e-5, two digits down
    assert p.rollout.eps == 7.8e-5 and p.rollout.grid == "dense_end"
    assert "2 Dirac component(s)" in resolved(p)["rollout.eps"][1]
    # an input field of norm 3 spreads 3x faster: lambda = 9
    assert lti(load_text, b=3).rollout.eps == pytest.approx(0.05 ** 2 / (32 * 9), rel=0.02)
    # the radius enters squared
    assert lti(load_text, overrides=["rollout.dirac_radius=0.1"]).rollout.eps == 3.1e-4
    # capped at 1% of the horizon
    assert lti(load_text, horizon=0.001, dt=0.0001).rollout.eps == pytest.approx(1e-5)


def test_a_target_with_a_density_runs_to_T_on_a_uniform_grid(load_text):
    p = lti(load_text, target=GAUSS)
    assert p.rollout.eps == 0.0 and p.rollout.grid == "uniform"
    # given values win, and eps > 0 given by hand still refines the grid
    p = lti(load_text, target=GAUSS, overrides=["rollout.eps=0.01"])
    assert p.rollout.eps == 0.01 and p.rollout.grid == "dense_end" and "rollout.eps" not in resolved(p)
    p = lti(load_text, overrides=["rollout.grid=uniform", "rollout.eps=auto"])
    assert p.rollout.grid == "uniform" and p.rollout.eps == 7.8e-5


def test_snapshots_fit_a_short_horizon(load_text):
    assert lti(load_text, target=GAUSS).forward.snapshots == A.DEFAULT_SNAPSHOTS
    p = lti(load_text, target=GAUSS, horizon=1.0, dt=0.1)
    assert p.forward.snapshots == 11 and "10 steps" in resolved(p)["forward.snapshots"][1]
    assert lti(load_text, target=GAUSS, horizon=1.0, dt=0.1, overrides=["forward.substeps=2"]).forward.snapshots == 21


def test_a_short_horizon_runs_its_forward_stage(load_text, tmp_path):
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline

    short = ["horizon=0.5", "forward.particles=50", "forward.substeps=1"]
    p = load_text(DRIFTLESS, short)
    data = Pipeline(p, cache=Cache(tmp_path / "c")).load("forward")
    assert p.forward.snapshots == 11 and len(data.times) == 11
    # the value given by hand is still refused with the reason
    with pytest.raises(Exception, match="forward.snapshots = 50 needs at least 49 steps"):
        Pipeline(load_text(DRIFTLESS, [*short, "forward.snapshots=50"]), cache=Cache(tmp_path / "d")).load("forward")


def test_auto_resolves_to_the_same_keys_as_the_values_written_out(load_text):
    auto = lti(load_text)
    written = lti(load_text, overrides=["rollout.eps=7.8e-5", "rollout.grid=dense_end", "forward.snapshots=50",
                                        "forward.substeps=1", "forward.spacing=uniform", "train.extra_queries=0",
                                        "train.walls=none", "forward.particles=2000", "train.algorithm=gramian",
                                        "train.bandwidth_scale=1.0", "rollout.handover=0", "rollout.steps=0",
                                        "rollout.handover_bandwidth_scale=0"])
    for section in ("forward", "train", "rollout"):
        assert auto.fingerprint(section) == written.fingerprint(section)
    assert written.resolved == ()
    assert ("train.algorithm", "gramian") in [(o, v) for o, v, _ in auto.resolved]
    # a driftless system: `algorithm: score` and `process: system` written out are what auto gives
    # (before 2026-12-23 the written algorithm moved the train key, the written process the forward's)
    said = load_text(DRIFTLESS + "train: {algorithm: score}\nforward: {process: system}\n", name="said.yaml")
    unsaid = load_text(DRIFTLESS, name="unsaid.yaml")
    for section in ("forward", "train", "rollout"):
        assert said.fingerprint(section) == unsaid.fingerprint(section)
    # the shipped problems' keys did not move: what auto gives is what they had
    uni = load_problem(PROBLEMS / "unicycle.yaml")
    assert (uni.rollout.eps, uni.rollout.grid) == (0.0, "uniform")


def test_a_score_fit_is_keyed_without_the_options_only_algorithm_1_reads(load_text):
    # a file that keeps Algorithm 1's settings for `--set train.algorithm=kl` keys its score fit as
    # one that does not (before 2026-12-23 train.loss moved the score fit's key)
    kl_settings = "train: {loss: energy, particles: 300, terminal_weight: 3.0, loss_snapshots: 4}\n"
    plain, keeps = load_text(DRIFTLESS, name="plain.yaml"), load_text(DRIFTLESS + kl_settings, name="keeps.yaml")
    assert plain.fingerprint("train") == keeps.fingerprint("train")
    # under kl they are read, and each one is keyed
    kl = load_text(DRIFTLESS, ["train.algorithm=kl"], name="kl.yaml").fingerprint("train")
    for option in ("loss=energy", "particles=300", "terminal_weight=3.0", "loss_snapshots=4"):
        moved = load_text(DRIFTLESS, ["train.algorithm=kl", f"train.{option}"], name="kl2.yaml")
        assert moved.fingerprint("train") != kl, option


def test_auto_is_accepted_in_the_file_and_rejects_other_words(load_text):
    p = load_text(LTI.format(target=DIRACS, b=1, horizon=4.0, dt=0.01)
                  + "rollout: {eps: auto, grid: auto}\nforward: {snapshots: auto}\n")
    assert p.rollout.eps == 7.8e-5
    with pytest.raises(Exception, match=r"rollout\.eps.*auto"):
        lti(load_text, overrides=["rollout.eps=soon"])
    with pytest.raises(Exception, match=r"forward\.snapshots"):
        lti(load_text, overrides=["forward.snapshots=2.5"])


def test_status_and_report_show_what_auto_chose(tmp_path):
    from test_cli import diffplan

    src = PROBLEMS / "unstable_oscillator.yaml"
    out = diffplan("status", str(src), "--json", "--cache-dir", str(tmp_path / "c"), cwd=ROOT)
    assert out.returncode == 0, out.stderr
    rows = {r["stage"]: r for r in json.loads(out.stdout)}
    assert [a["option"] for a in rows["rollout"]["auto"]] == ["rollout.eps", "rollout.grid", "rollout.handover",
                                                              "rollout.steps", "rollout.handover_bandwidth_scale"]
    assert [a["option"] for a in rows["forward"]["auto"]] == ["forward.particles", "forward.substeps",
                                                              "forward.spacing", "forward.snapshots"]
    # the closed form: train.algorithm is decided (gramian); its lti process is no value a file writes
    assert [(a["option"], a["value"]) for a in rows["train"]["auto"]][-1] == ("train.algorithm", "gramian")
    text = diffplan("status", str(src), "--cache-dir", str(tmp_path / "c"), cwd=ROOT).stdout
    assert "options chosen by auto" in text and "dense_end" in text


def test_the_unstable_oscillator_lands_on_its_diracs_with_the_defaults(tmp_path):
    """problems/unstable_oscillator.yaml sets no stage option: before `auto` the rollout stopped with
    'stop short of T', and with eps alone the uniform grid diverged (energy ratio ~2600)."""
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline

    p = load_problem(PROBLEMS / "unstable_oscillator.yaml", ["rollout.particles=1000"])
    pipe = Pipeline(p, cache=Cache(tmp_path / "c"))
    m = pipe.load("rollout").metrics
    assert m["in_target"] >= 0.99  # within dirac_radius 0.05 of some Dirac
    assert np.allclose(m["dirac_fraction"], [0.3, 0.4, 0.3], atol=0.05)
    assert m["energy_ratio"] < 0.012  # 0.006 measured
    report = pipe.get("report")
    html = (report.path / "report.html").read_text()
    assert "Options chosen by <code>auto</code>" in html and "Dirac component" in html
    assert math.isfinite(m["effort_mean"])


@pytest.mark.parametrize("algorithm, substeps, spacing, extra", [
    ("score", A.SCORE_SUBSTEPS, "dense_start", A.SCORE_EXTRA_QUERIES),
    ("kde", A.SCORE_SUBSTEPS, "dense_start", 0),
    ("kl", 1, "uniform", 0),
])
def test_a_law_fitted_to_kde_scores_gets_the_finer_forward_and_the_extra_targets(
        load_text, algorithm, substeps, spacing, extra):
    p = load_text(DRIFTLESS, [f"train.algorithm={algorithm}"])
    assert (p.forward.substeps, p.forward.spacing, p.train.extra_queries) == (substeps, spacing, extra)
    why = resolved(p)
    assert f"train.algorithm {algorithm}" in why["forward.substeps"][1]
    # the rule counts substeps before it caps the snapshots: 40 steps * 4 > 49
    assert p.forward.snapshots == (50 if substeps == 4 else 41)


@pytest.mark.parametrize("cov, algorithm, substeps, spacing", [
    (0.03, "score", 4, "fine_start"),    # tau = 0.015 < dt = 0.05: ceil(dt / tau) = 4 substeps
    (0.005, "score", 20, "fine_start"),  # tau = 0.0025: 20 substeps, a substep within tau
    (0.005, "kde", 20, "fine_start"),
    (0.1, "score", 4, "dense_start"),    # tau = 0.05 = dt: the dt grid resolves it
    (0.005, "kl", 1, "uniform"),         # Algorithm 1 compares its rollout with snapshots on the dt grid
    (0.005, "score/5", 4, "dense_start"),  # 5 snapshots: too few to spread down to one substep
])
def test_a_target_narrower_than_one_dt_of_noise_gets_snapshots_on_the_substeps(load_text, cov, algorithm, substeps,
                                                                             spacing):
    algorithm, _, few = algorithm.partition("/")
    p = load_text(DRIFTLESS.replace("cov: 0.1", f"cov: {cov}"),
                  [f"train.algorithm={algorithm}", *([f"forward.snapshots={few}"] if few else [])])
    assert (p.forward.substeps, p.forward.spacing) == (substeps, spacing)
    if spacing == "fine_start":
        assert "time scale tau" in resolved(p)["forward.spacing"][1]
    assert A.target_time_scale(p.target, p.dynamics.inputs, p.states) == pytest.approx(cov / 2)
    if spacing == "fine_start":  # snapshots kept on the dt grid by the file: no substeps for them
        kept = load_text(DRIFTLESS.replace("cov: 0.1", f"cov: {cov}"),
                         [f"train.algorithm={algorithm}", "forward.spacing=dense_start"])
        assert kept.forward.substeps == A.SCORE_SUBSTEPS


def test_the_warm_start_of_kl_is_a_score_fit(load_text):
    p = load_text(DRIFTLESS, ["train.algorithm=kl", "train.init=score"])
    assert (p.forward.substeps, p.forward.spacing) == (A.SCORE_SUBSTEPS, "dense_start")
    assert p.train_init.extra_queries == A.SCORE_EXTRA_QUERIES and p.train.extra_queries == 0
    # given values win, in the kl block too
    p = load_text(DRIFTLESS + "train: {algorithm: kl, init: score, extra_queries: 7}\n"
                              "forward: {substeps: 2, spacing: uniform}\n")
    assert (p.forward.substeps, p.forward.spacing, p.train_init.extra_queries) == (2, "uniform", 7)


def test_deep_brackets_pick_algorithm_1_from_the_score_network(load_text):
    """A driftless system that needs brackets of depth 3 (a car with steering): auto is kl from the
    score network, a short fine-tune on the energy distance; the top-level options are the score
    fit's. Depth 2 (the unicycle) and a written algorithm keep what they had."""
    from diffplan.problem.stage_options import AUTO_KL
    from diffplan.stages.train.registry import KL_DEPTH

    car = load_text(CAR, name="car.yaml")
    t, why = car.train, resolved(car)
    assert (t.algorithm, t.init, t.epochs, t.loss) == ("kl", AUTO_KL["init"], AUTO_KL["epochs"], AUTO_KL["loss"])
    assert "Lie brackets of depth 3" in why["train.algorithm"][1] and KL_DEPTH == 3
    assert {k for k in why if k.startswith("train.kl.")} == {"train.kl.init", "train.kl.epochs", "train.kl.loss"}
    assert car.train_init.algorithm == "score" and car.train_init.epochs == 2000  # the top-level default
    assert (car.forward.particles, car.forward.process) == (A.SCORE_PARTICLES, "system")
    # the same keys as the settings written out
    written = load_text(CAR, ["train.algorithm=kl", "train.init=score", "train.kl.epochs=120",
                              "train.loss=energy"], name="written.yaml")
    for section in ("forward", "train", "rollout"):
        assert car.fingerprint(section) == written.fingerprint(section), section
    # the file's top-level epochs are the score fit's; the kl block's and --set win
    filed = load_text(CAR + "train: {epochs: 300, kl: {epochs: 40}}\n", name="filed.yaml")
    assert (filed.train.epochs, filed.train_init.epochs) == (40, 300)
    top = load_text(CAR + "train: {epochs: 300, loss: kl}\n", name="top.yaml")
    assert (top.train.epochs, top.train_init.epochs, top.train.loss) == (120, 300, "kl")
    assert load_text(CAR, ["train.kl.epochs=7"], name="cli.yaml").train.epochs == 7
    scratch = load_text(CAR + "train: {init: none}\n", name="scratch.yaml")  # kl from random weights: its own
    assert (scratch.train.algorithm, scratch.train.init, scratch.train.epochs, scratch.train.loss) == (
        "kl", "none", 2000, "kl") and scratch.train_init is None
    said = load_text(CAR, ["train.algorithm=score"], name="said.yaml")
    assert said.train.algorithm == "score" and said.train_init is None
    assert load_text(UNICYCLE, name="uni.yaml").train.algorithm == "score"
    # with a start, the first leg keeps score (auto without the depth)
    start = load_text(CAR.replace("horizon: 5.0", "noise: {uniform: {}}\nhorizon: 5.0\nstart: {gaussian: "
                                  "{mean: [1, 1, 0, 0], cov: 0.05}}"), name="start.yaml")
    assert start.train.algorithm == "kl" and start.start_problem.train.algorithm == "score"
    assert start.start_problem.train.epochs == 2000


@pytest.mark.parametrize("name", ["five_d_bilinear", "lti_bistable", "plane_box", "unicycle", "unicycle_obstacles",
                                  "unstable_oscillator"])
def test_the_shipped_files_set_no_stage_option_the_defaults_give(name, tmp_path):
    """Issue 18: a shipped file keeps a tuning key only where the defaults do otherwise. Every
    forward, train and rollout option it sets is removed in turn: some stage key must move.
    (train.kl, the options of the `kl` variant run_all.py runs, and train.algorithm, which a file
    may name though auto gives the same, are the exceptions; an option Algorithm 1 alone reads is
    removed with train.algorithm set to kl, where it is keyed.)"""
    import copy

    import yaml

    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem_text
    from diffplan.problem.options import ALGORITHM_ONLY

    doc = yaml.safe_load((PROBLEMS / f"{name}.yaml").read_text())
    cache = Cache(tmp_path)

    def keys(d):
        pipe = Pipeline(load_problem_text(yaml.safe_dump(d), file=name, base_dir=PROBLEMS), cache=cache)
        return [pipe.key(s) for s in ("forward", "train", "rollout")]

    same = []
    for section in ("forward", "train", "rollout"):
        for option in (doc.get(section) or {}):
            if (section, option) in (("train", "kl"), ("train", "algorithm")):  # the issue lets a file name it
                continue
            more, less = copy.deepcopy(doc), copy.deepcopy(doc)
            del less[section][option]
            if section == "train" and option in ALGORITHM_ONLY["kl"]:  # read by the kl variant alone: keyed there
                more["train"]["algorithm"] = less["train"]["algorithm"] = "kl"
            if keys(less) == keys(more):
                same.append(f"{section}.{option}")
    assert not same, f"problems/{name}.yaml sets what the defaults give: {same}"


def test_walls_renormalize_only_kde_scores_on_a_domain_with_walls_and_key_nothing_else(load_text):
    box = load_text(DRIFTLESS)
    assert box.train.walls == "renormalize" and "score on a bounded domain" in resolved(box)["train.walls"][1]
    # its key moved with it: `none` written out is another train key, `renormalize` written out the same
    assert load_text(DRIFTLESS, ["train.walls=renormalize"]).fingerprint("train") == box.fingerprint("train")
    assert load_text(DRIFTLESS, ["train.walls=none"]).fingerprint("train") != box.fingerprint("train")
    assert load_text(DRIFTLESS, ["train.algorithm=kde"]).train.walls == "renormalize"
    # Algorithm 1 from random weights, and R^d, have nothing to renormalise: `none`, which leaves the key as it was
    kl = load_text(DRIFTLESS, ["train.algorithm=kl"])
    assert kl.train.walls == "none" and "no KDE scores" in resolved(kl)["train.walls"][1]
    assert "walls" not in json.dumps(kl.fingerprint("train"))
    free = lti(load_text, target=GAUSS, overrides=["train.algorithm=score"])
    assert free.train.walls == "none" and resolved(free)["train.walls"][1] == "no walls"
    # a box whose every coordinate wraps (a torus) has no walls either
    torus = load_text(DRIFTLESS.replace("domain: {box: {x: [-1, 1], y: [-1, 1]}}",
                                        "domain: {box: {x: [-1, 1], y: [-1, 1]}, periodic: [x, y]}"))
    assert torus.train.walls == "none"
    # kl warm-started from score: its score fit renormalises
    warm = load_text(DRIFTLESS, ["train.algorithm=kl", "train.init=score"])
    assert warm.train.walls == "none" and warm.train_init.walls == "renormalize"


def test_renormalising_at_obstacles_keys_apart_only_the_trains_that_have_obstacles_to_renormalise_at():
    """Since the walls' renormalisation covers the obstacles too, the trains it changes (obstacles
    and `renormalize`, for the fit or its warm start) key apart; every other train keeps its key."""
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline

    def material(name, *sets):
        return Pipeline(load_problem(PROBLEMS / name, list(sets)), cache=Cache(ROOT / "unused")).material("train")

    assert material("unicycle_obstacles.yaml", "train.walls=renormalize")["walls_at"] == "box and obstacles"
    warm = ("train.walls=renormalize", "train.algorithm=kl")  # the shipped kl: warm-started from score
    assert load_problem(PROBLEMS / "unicycle_obstacles.yaml", list(warm)).train_init.walls == "renormalize"
    assert material("unicycle_obstacles.yaml", *warm)["walls_at"] == "box and obstacles"
    assert "walls_at" not in material("unicycle_obstacles.yaml")  # the shipped file's walls: none
    assert "walls_at" not in material("unicycle_obstacles.yaml", "train.algorithm=kl", "train.init=none")
    assert "walls_at" not in material("unicycle.yaml")  # renormalised, but no obstacles


def test_forward_particles_are_8000_where_the_law_is_fitted_to_kde_scores_else_2000(load_text):
    score = load_text(DRIFTLESS)
    assert score.forward.particles == A.SCORE_PARTICLES == 8000
    assert "fitted to KDE scores" in resolved(score)["forward.particles"][1]
    assert load_text(DRIFTLESS, ["train.algorithm=kde"]).forward.particles == 8000
    assert load_text(DRIFTLESS, ["train.algorithm=kl", "train.init=score"]).forward.particles == 8000
    assert load_text(DRIFTLESS, ["train.algorithm=kl"]).forward.particles == 2000
    assert lti(load_text).forward.particles == A.DEFAULT_PARTICLES == 2000  # gramian
    # a given count wins and is not listed as resolved; 2000 by hand keys as the old default did
    given = load_text(DRIFTLESS, ["forward.particles=3000"])
    assert given.forward.particles == 3000 and "forward.particles" not in resolved(given)
    gram = lti(load_text, overrides=["forward.particles=2000"])
    assert gram.fingerprint("forward") == lti(load_text).fingerprint("forward")


def test_a_score_fit_is_renormalised_at_box_obstacles_and_at_the_domains_walls_alone_near_balls():
    """`train.walls: auto` for score with obstacles: `renormalize` where every obstacle is a box, whose
    kernel mass is exact, else `domain` (docs/results.md#the-kde-at-a-boxs-corners-2026-12-24): the
    targets' renormalisation then keeps the domain's walls and drops the obstacles; the kde law
    and a problem with no obstacles stay `renormalize`."""
    from diffplan.stages.train.common import _kde_walls

    plane = load_problem(PROBLEMS / "plane_box.yaml")
    assert plane.train.walls == "renormalize" and "every one a box" in dict(
        (k, why) for k, _, why in plane.resolved)["train.walls"]
    assert len(_kde_walls(plane)[2]) == 1
    discs = load_problem(PROBLEMS / "unicycle_obstacles.yaml", ["train.walls=auto"])
    assert discs.train.walls == "domain" and "domain's walls only" in dict(
        (k, why) for k, _, why in discs.resolved)["train.walls"]
    assert _kde_walls(discs)[2] == ()
    full = load_problem(PROBLEMS / "unicycle_obstacles.yaml", ["train.walls=renormalize"])
    assert len(_kde_walls(full)[2]) == 2 and full.fingerprint("train") != discs.fingerprint("train")
    assert load_problem(PROBLEMS / "unicycle_obstacles.yaml", ["train.algorithm=kde", "train.walls=auto"]
                        ).train.walls == "renormalize"
    assert load_problem(PROBLEMS / "unicycle.yaml").train.walls == "renormalize"  # no obstacles
    # the warm start of kl from score, with obstacles: boxes renormalised, balls the domain's walls only
    warm = load_problem(PROBLEMS / "unicycle_obstacles.yaml", ["train.algorithm=kl", "train.walls=auto"])
    assert warm.train_init.walls == "domain"
    assert load_problem(PROBLEMS / "plane_box.yaml", ["train.algorithm=kl", "train.init=score"]
                        ).train_init.walls == "renormalize"


OBSTACLE = DRIFTLESS.replace("horizon: 2.0", "obstacles:\n  - {ball: {center: {x: 0.5, y: 0.5}, radius: 0.2}}\n"
                                             "horizon: 2.0")


def test_the_handover_is_on_by_default_where_obstacles_are_present_and_off_elsewhere(load_text):
    """Issue 18: with obstacles the defaults use what held particles back least (the handover to the
    KDE field, on its narrower kernel); resolved in place, so a file that writes the values out
    keeps its keys, and a file without obstacles keeps the keys it had (off)."""
    ob = load_text(OBSTACLE)
    assert (ob.rollout.handover, ob.rollout.handover_bandwidth_scale) == (A.HANDOVER, A.HANDOVER_BANDWIDTH_SCALE)
    assert "obstacles" in resolved(ob)["rollout.handover"][1]
    written = load_text(OBSTACLE, [f"rollout.handover={A.HANDOVER}",
                                   f"rollout.handover_bandwidth_scale={A.HANDOVER_BANDWIDTH_SCALE}"])
    assert written.fingerprint("rollout") == ob.fingerprint("rollout")
    assert load_text(OBSTACLE, ["rollout.handover=0"]).fingerprint("rollout") != ob.fingerprint("rollout")
    # Algorithm 1 hands over too; the kde law is the KDE field already
    assert load_text(OBSTACLE, ["train.algorithm=kl"]).rollout.handover == A.HANDOVER
    kde = load_text(OBSTACLE, ["train.algorithm=kde"])
    assert kde.rollout.handover == 0 and "no learned law" in resolved(kde)["rollout.handover"][1]
    # no obstacles: off, and the key of a file that says so
    free = load_text(DRIFTLESS)
    assert (free.rollout.handover, free.rollout.handover_bandwidth_scale) == (0, 0)
    assert resolved(free)["rollout.handover"][1] == "no obstacles"
    off = load_text(DRIFTLESS, ["rollout.handover=0", "rollout.handover_bandwidth_scale=0"])
    assert off.fingerprint("rollout") == free.fingerprint("rollout")
    # by hand: the handover's kernel follows it, unless set too
    assert load_text(DRIFTLESS, ["rollout.handover=0.2"]).rollout.handover_bandwidth_scale == A.HANDOVER_BANDWIDTH_SCALE
    assert load_text(OBSTACLE, ["rollout.handover_bandwidth_scale=0.5"]).rollout.handover_bandwidth_scale == 0.5
    assert load_text(OBSTACLE, ["rollout.handover=0"]).rollout.handover_bandwidth_scale == 0


def test_the_handover_stays_off_by_default_where_p_n_has_no_density(load_text):
    """`noise: forward` has no density to compare the forward density with: auto leaves the
    handover off (set by hand it is refused, with the reason)."""
    text = OBSTACLE.replace("horizon: 2.0", "noise: forward\nhorizon: 2.0")
    fwd = load_text(text)
    assert fwd.rollout.handover == 0 and "no density" in resolved(fwd)["rollout.handover"][1]
    with pytest.raises(Exception, match="rollout.handover"):
        load_text(text, ["rollout.handover=0.1"])


def test_a_start_problems_first_leg_runs_without_the_handover_and_keeps_its_keys(load_text):
    text = OBSTACLE.replace("horizon: 2.0", "noise: {uniform: {}}\nhorizon: 2.0\n"
                                            "start: {gaussian: {mean: [-0.5, -0.5], cov: 0.02}}")
    p = load_text(text)
    assert p.rollout.handover == A.HANDOVER
    leg = p.start_problem
    assert (leg.rollout.handover, leg.rollout.handover_bandwidth_scale) == (0, 0)
    assert [k for k, _, _ in leg.resolved].count("rollout.handover") == 1
    for sets in (["rollout.handover=0", "rollout.handover_bandwidth_scale=0", "rollout.steps=0"],
                 ["rollout.handover=0.1"]):  # off, and on by hand: the first leg's keys are auto's
        assert load_text(text, sets).start_problem.fingerprint("rollout") == leg.fingerprint("rollout")
