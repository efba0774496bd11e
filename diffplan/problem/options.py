"""Stage options: one frozen dataclass per stage section of the problem file.

Each field carries its documentation and its constraints in `metadata`, so
the loader validates every option (file and `--set` alike) from this one
description, and the docs/tests can list them. Keep this module free of torch.

metadata keys:
  doc      one line for help text and docs (required)
  min/max  inclusive numeric bounds; gt: exclusive lower bound
  choices  allowed strings (for str fields, or the string half of `float | str`)
  names    True for a tuple of state names (validated against `states`)
  integer  True for an `Any` field whose number must be an integer (e.g. `auto` or a count)

A value `auto` is resolved when the problem is read (`diffplan.problem.auto`): the stages, the cache
keys and `status` see the resolved value, and the problem records the reason.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..solvers import ODE_SCHEMES  # torch-free: the registry's names
from ..stages.forward.processes import PROCESSES
from ..stages.train.registry import ALGORITHMS

__all__ = [
    "opt", "ForwardOptions", "TrainOptions", "WARM_START_OPTIONS", "RolloutOptions", "ReportOptions",
    "CheckOptions", "RobustnessOptions", "KEYLESS_DEFAULTS", "STAGE_OPTIONS",
]


def opt(default: Any, doc: str, **constraints: Any) -> Any:
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for sequence defaults")
    return field(default=default, metadata={"doc": doc, **constraints})


@dataclass(frozen=True)
class ForwardOptions:
    particles: Any = opt("auto", "number of forward particles drawn from p_target (auto: 8000 where the law is "
                         "fitted to KDE scores: score, kde, kl from score; else 2000)", choices=("auto",), min=2,
                         integer=True)
    snapshots: Any = opt("auto", "recorded marginals, t = 0 first and t = T last (auto: 50, fewer when "
                         "horizon / dt * substeps has fewer steps)", choices=("auto",), min=2, integer=True)
    seed: int = opt(0, "seed of the forward stage's random draws", min=0)
    substeps: Any = opt("auto", "SDE steps per dt (a finer forward simulation; the other stages keep dt); "
                        "auto: 4 where the law is fitted to KDE scores (score, kde), ceil(dt / tau) (4 to 64) "
                        "there for a target narrower than one dt of the noise (with fine_start), else 1",
                        choices=("auto",), min=1, integer=True)
    spacing: str = opt("auto", "snapshot times: uniform, dense_start (refined near t = 0, where the "
                       "marginals change fastest, down to one dt), or fine_start (down to one substep); "
                       "auto: dense_start where the law is fitted to KDE scores (score, kde), fine_start "
                       "there for a target narrower than one dt of the noise, else uniform",
                       choices=("auto", "uniform", "dense_start", "fine_start"))
    process: str = opt("auto", "forward SDE: isotropic (Algorithm 1), system (Algorithm 2), "
                       "auto (from train.algorithm)",
                       choices=("auto", *(name for name, pick in PROCESSES.items() if pick)))
    batch: int = opt(200_000, "particles simulated at once (memory bound)", min=1)


@dataclass(frozen=True)
class TrainOptions:
    algorithm: str = opt("auto", "score (Algorithm 2) | kl (Algorithm 1) | gramian (LTI closed form) "
                         "| kde (KDE score, no network) | auto (gramian for LTI; kl from the score network for a "
                         "driftless system that needs Lie brackets of depth 3 or more; else score)",
                         choices=("auto", *ALGORITHMS))
    epochs: int = opt(2000, "optimisation steps (score: passes over minibatches; kl: rollouts)", min=0)
    lr: float = opt(1.0e-3, "Adam learning rate", gt=0.0)
    lr_schedule: str = opt("cosine", "learning-rate schedule", choices=("constant", "cosine"))
    hidden: tuple[int, ...] = opt((128, 128, 128), "hidden layer widths of the MLP", min=1)
    activation: str = opt("silu", "hidden activation", choices=("relu", "silu", "tanh", "gelu"))
    time_features: int = opt(16, "size of the sinusoidal time embedding", min=1)
    batch_size: int = opt(4096, "minibatch size (score regression)", min=1)
    val_fraction: float = opt(0.1, "held-out fraction whose loss is reported", min=0.0, max=0.5)
    seed: int = opt(0, "seed of initialisation, minibatches and fresh draws", min=0)
    bandwidth: Any = opt("scott", "KDE bandwidth: scott | silverman (on whitened coordinates) "
                         "or a positive number", choices=("scott", "silverman"), gt=0.0)
    bandwidth_scale: Any = opt("auto", "Algorithm 2: factor on the KDE bandwidth of the score (targets, the kde "
                               "controller); below 1, less smoothing bias and more noise; auto: 0.75 for score "
                               "(and a warm start from it), else 1", choices=("auto",), gt=0.0)
    fit_particles: int = opt(0, "Algorithm 2: forward particles per snapshot where the KDE score is a "
                             "target (0: all); the KDE itself uses all of them", min=0)
    extra_queries: Any = opt("auto", "Algorithm 2: points per snapshot, drawn from the noise distribution, "
                             "where the KDE score is a target too (covers where few particles go); auto: 2000 "
                             "for score, else 0", choices=("auto",), min=0, integer=True)
    walls: str = opt("auto", "Algorithm 2's KDE scores (score targets, the kde law, the handover's field) "
                     "near the domain's walls: renormalize (the KDE divided by its kernel's mass inside the box "
                     "and outside the obstacles, "
                     "docs/theory.md#kde-near-the-walls) | domain (inside the box only) | none; auto: renormalize "
                     "for score and kde on a bounded domain, domain for score with obstacles that are not all boxes",
                     choices=("auto", "renormalize", "domain", "none"))
    kde_memory_mb: float = opt(256.0, "memory bound of one KDE kernel chunk, MB", gt=0.0)
    loss: str = opt("kl", "Algorithm 1 loss: kl (the paper's KDE-KL) | energy (energy distance)",
                    choices=("kl", "energy"))
    particles: int = opt(1000, "Algorithm 1: particles per rollout", min=2)
    terminal_weight: float = opt(10.0, "Algorithm 1: weight of the terminal snapshot", min=0.0)
    loss_snapshots: int = opt(20, "Algorithm 1: snapshot times in the loss", min=1)
    init: str = opt("none", "Algorithm 1: start from random weights (none) or from Algorithm 2's network "
                    "(score), fitted first with the train options outside the kl block (and the kl "
                    "block's bandwidth_scale, fit_particles, extra_queries)",
                    choices=("none", "score"))


# Algorithm 2's own options: Algorithm 1 has no use for them except through its warm start, so
# given in the `kl` block they set the options of the score fit that `init: score` starts from.
WARM_START_OPTIONS = ("bandwidth_scale", "fit_particles", "extra_queries", "walls")


@dataclass(frozen=True)
class RolloutOptions:
    particles: int = opt(2000, "fresh particles the feedback is applied to", min=1)
    seed: int = opt(1, "seed of the fresh particles and target samples", min=0)
    integrator: str = opt("rk4", "ODE scheme: euler, heun, rk4 on the grid; dopri5 chooses its steps by "
                          "error control (rtol, atol)", choices=ODE_SCHEMES)
    grid: str = opt("auto", "time grid of the fixed-step schemes: uniform, or dense_end (refined near T); "
                    "auto: dense_end when eps > 0, else uniform", choices=("auto", "uniform", "dense_end"))
    steps: Any = opt("auto", "integration steps (0: horizon / dt); the adaptive schemes' largest step is "
                     "horizon / steps where walls or obstacles reflect; auto: 2 horizon / dt where the handover "
                     "is on at obstacles, else 0", choices=("auto",), min=0, integer=True)
    rtol: float = opt(1.0e-4, "adaptive schemes: relative tolerance of each step's error", gt=0.0)
    atol: float = opt(1.0e-6, "adaptive schemes: absolute tolerance of each step's error", gt=0.0)
    max_step: float = opt(0.0, "adaptive schemes: the largest step (0: horizon / steps where walls or "
                          "obstacles reflect, else unbounded)", min=0.0)
    eps: Any = opt("auto", "stop at T - eps (Dirac targets need eps > 0); auto: 0, or for a target with Dirac "
                   "components the time at which the forward law's spread about them is dirac_radius / 4",
                   choices=("auto",), min=0.0)
    trajectories: int = opt(32, "trajectories stored for the report", min=0)
    frames: int = opt(30, "times at which the swarm (up to 1000 particles) is stored for the report's animation "
                          "(0: none)", min=0)
    target_samples: int = opt(2000, "fresh target samples the metrics compare against", min=2)
    dirac_radius: float = opt(0.05, "a particle within this of a Dirac counts as on it", gt=0.0)
    snapshots: int = opt(11, "times at which the time-resolved metrics are taken", min=2)
    handover: Any = opt("auto", "score and kl laws: where the KDE density of the forward snapshots at "
                        "T - t is below this times the noise density p_n, blend into the KDE field "
                        "(all of it below 1/e of that); 0: off; auto: 0.1 where obstacles are present and "
                        "p_n has a density, else 0", choices=("auto",), min=0.0)
    handover_bandwidth_scale: Any = opt("auto", "the handover KDE's bandwidth: train.bandwidth times this "
                                        "(0: train.bandwidth_scale); auto: 0.35 where the handover is on, "
                                        "else 0", choices=("auto",), min=0.0)
    stretch: float = opt(1.0, "driftless systems: the law run s times slower over s (T - eps), inputs divided by s "
                              "(the same paths: what bounded controls need to restore the target)", gt=0.0)


@dataclass(frozen=True)
class ReportOptions:
    plot: tuple[str, ...] = opt((), "the two state coordinates the pictures show "
                                "(default: the first two states)", names=True)
    snapshots: int = opt(6, "panels in the snapshot strip", min=2)
    format: str = opt("html", "report format", choices=("html", "md"))
    robustness: bool = opt(False, "include the robustness sweep (`diffplan robustness`): `run` then computes it")
    animate: bool = opt(True, "an animation of the swarm over the whole horizon at the top of the report (a GIF; "
                              "an MP4 too when ffmpeg is on the machine); needs rollout.frames")


@dataclass(frozen=True)
class RobustnessOptions:
    particles: int = opt(500, "particles of each perturbed rollout (the first of the rollout's seeded start draws)",
                         min=2)
    control_rates: tuple[float, ...] = opt((), "zero-order-hold rates tried, per unit time (Hz); empty: 2/dt "
                                           "halved five times", gt=0.0)
    process_noise: tuple[float, ...] = opt((), "standard deviations per square root of unit time of the noise "
                                           "added to every state; empty: L x (0.01, 0.02, 0.05, 0.1, 0.2, 0.5), L "
                                           "the start cloud's rms spread", gt=0.0)
    sensor_noise: tuple[float, ...] = opt((), "standard deviations of the noise on the state the law sees; "
                                          "empty: as process_noise", gt=0.0)
    gain_error: tuple[float, ...] = opt((-0.4, -0.2, -0.1, -0.05, 0.05, 0.1, 0.2, 0.4), "relative errors e tried on "
                                        "each control's gain (u -> (1 + e) u) and each parameter (p -> (1 + e) p); "
                                        "the negative and the positive ones are a series each", gt=-1.0)
    combined: tuple[str, ...] = opt((), "one more row, every perturbation at once: kind=size entries, e.g. "
                                    "[control_rate=10, process_noise=0.05, gain.v=0.1]")
    tolerance: float = opt(1.5, "a size is tolerated while the energy ratio stays within this factor of the "
                                "unperturbed one and at most 1% more particles are put back from an obstacle (the "
                                "recommended control rate: the lowest tolerated)", gt=1.0)
    breaks: float = opt(0.5, "the energy ratio at which the law counts as broken", gt=0.0)
    extend: int = opt(3, "sizes added beyond the largest (doubled; rates halved) until the law breaks", min=0)
    seed: int = opt(0, "seed of the noise draws", min=0)


@dataclass(frozen=True)
class CheckOptions:
    depth: int = opt(0, "Lie bracket depth (0: enough for the dimension, deeper where only the singular set "
                        "lacks rank; at most 8)", min=0, max=8)
    samples: int = opt(256, "interior points where the bracket rank is evaluated", min=1)
    boundary_samples: int = opt(2000, "points sampled per boundary surface when not solved "
                                "symbolically", min=1)
    seed: int = opt(0, "seed of the sample points", min=0)
    tol: float = opt(1e-8, "rank and |n . g| tolerance", gt=0.0)


# options added after their section was keyed, with the default at which they leave its key as it was
# (`canon.section_contents` drops them there): a new option does not invalidate every cached artifact
KEYLESS_DEFAULTS: dict[tuple[str, str], Any] = {("rollout", "stretch"): 1.0, ("report", "robustness"): False,
                                               ("train", "walls"): "none"}

# train options that one algorithm alone reads (`stages/train/kl.py`): not in the train key of another
# (`canon.section_contents` drops them), so a file that keeps Algorithm 1's settings for
# `--set train.algorithm=kl` keys its score fit as one that does not
ALGORITHM_ONLY: dict[str, tuple[str, ...]] = {"kl": ("loss", "particles", "terminal_weight", "loss_snapshots")}

STAGE_OPTIONS: dict[str, type] = {
    "forward": ForwardOptions,
    "train": TrainOptions,
    "rollout": RolloutOptions,
    "report": ReportOptions,
    "check": CheckOptions,
    "robustness": RobustnessOptions,
}

