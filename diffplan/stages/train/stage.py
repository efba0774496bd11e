"""The stage entry points: `run_train` (writes an artifact) and `load_controller` (reads one
back as a feedback law), both through the algorithm registry (`registry.ALGORITHMS`); the
artifact loaders the registry names (`load_network`, `load_gramian`, `load_kde`)."""
from __future__ import annotations

import json
import pickle
import time
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ...errors import StageError
from ...jsonutil import jsonable
from ...numerics.nets import MLP, NetConfig
from ...pipeline.fileio import write_text
from .common import CHECKPOINT, FORMAT, TRAIN_STATE, WEIGHTS, _geometry, _kde_walls, _noise
from .controller import Controller, DesignRange, InputEnvelope, ObstacleGuard, Saturation
from .gramian import GramianController
from .handover import HandoverController
from .kde_control import KDEController
from .kl import INIT_DIR, PolicyNetController
from .registry import ALGORITHMS, algorithm_of
from .score import ScoreNetController, _NoiseScore, _ScaleTable

if TYPE_CHECKING:  # annotations only
    from ...numerics.system import CompiledSystem
    from ...problem.model import Problem
    from ..forward.stage import ForwardData

__all__ = ["run_train", "load_controller", "guard_rate", "load_network", "load_gramian", "load_kde"]


def run_train(problem: Problem, system: CompiledSystem, forward: ForwardData, out: Path, *, device: str = "cpu",
              resume: Path | None = None, warm: Any = None) -> dict[str, Any]:
    """Stage `train`: the feedback law, by the algorithm `ALGORITHMS` resolves for the problem.

    Args:
        problem: the problem (options from `problem.train`).
        system: its compiled system.
        forward: the forward stage's `ForwardData`.
        out: the empty folder the artifact is written into.
        device: the torch device.
        resume: an interrupted artifact of the same key to continue from, or None.
        warm: for a `kl` law with train.init = score, the cached `score` train artifact (an
            `Artifact`) of its warm start's settings, copied instead of fitted; or None.

    Returns:
        The JSON-able meta (algorithm, settings, loss history, wall time; `complete` False
        when interrupted).
    """
    algo = algorithm_of(problem)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    times = np.asarray(forward.times)
    parts = np.asarray(forward.particles)
    if parts.ndim != 3 or parts.shape[0] != len(times) or parts.shape[2] != problem.d:
        raise StageError(f"forward particles must be of shape (snapshots, particles, {problem.d}) with "
                         f"{len(times)} snapshots, got {parts.shape}")
    prev_wall = 0.0
    if resume is not None:
        try:
            prev_wall = float(json.loads((Path(resume) / TRAIN_STATE).read_text()).get("wall_s", 0.0))
        except (OSError, ValueError):
            prev_wall = 0.0
        if not ((Path(resume) / CHECKPOINT).exists() or (Path(resume) / INIT_DIR / CHECKPOINT).exists()):
            resume = None
    t0 = time.perf_counter()
    meta = algo.train(problem, system, forward, out, device, resume, **({"warm": warm} if warm is not None else {}))
    wall = time.perf_counter() - t0 + prev_wall
    complete = bool(meta.pop("_complete", True))
    if (out / TRAIN_STATE).exists():  # the wall time carries over to a resumed run
        st = json.loads((out / TRAIN_STATE).read_text())
        st["wall_s"] = wall
        write_text(out / TRAIN_STATE, json.dumps(st))
    meta.update({"format": FORMAT, "algorithm": algo.name, "settings": jsonable(asdict(problem.train)),
                 "wall_s": wall, "complete": complete, "device": str(device)})
    return jsonable(meta)


def load_controller(dir: Path, meta: dict[str, Any], problem: Problem, system: CompiledSystem, forward: ForwardData,
                    *, device: str = "cpu") -> Controller:
    """The feedback pi(t, x) an artifact describes (weights loaded with weights_only=True).

    With obstacles, the laws `ALGORITHMS` marks guarded (score, kde, kl) come with an
    `ObstacleGuard` at rate 1 / (2 dt), dt the rollout's largest step (`guard_rate`); a start
    problem's law (the first leg) comes with its `InputEnvelope`; with `rollout.handover` > 0 a law
    marked handover (score, kl) is wrapped in a `HandoverController` (the KDE field where the
    forward density is low) first (docs/theory.md#handover-and-obstacle-guard).

    Args:
        dir: the train artifact folder.
        meta: its meta.
        problem: the problem it was trained for.
        system: its compiled system.
        forward: the forward stage's `ForwardData`.
        device: the torch device.

    Returns:
        A `Controller`: `ctrl(t, x)` with t the controlled time in [0, T], x (B, d) -> (B, m);
        outside that range and the domain, what its `DesignRange` says; saturated when the
        problem bounds the controls (`ctrl.unsaturated(t, x)`: what the law asks for).
    """
    algo = ALGORITHMS.get(meta.get("algorithm"))
    if algo is None:
        raise StageError(f"train artifact {dir}: unknown algorithm {meta.get('algorithm')!r}: "
                         f"expected one of {sorted(ALGORITHMS)}")
    ctrl = algo.load(Path(dir), meta, problem, system, forward, device)
    if problem.rollout.handover > 0 and algo.handover:
        ctrl = _handover(ctrl, problem, system, forward, device)
    if problem.obstacles and algo.guarded:
        ctrl.guard = ObstacleGuard(problem, system, rate=guard_rate(problem))
    ctrl.design = DesignRange(problem, system)
    if problem.leg == "start":  # the first leg runs outwards: its inputs within the law's own
        ctrl.envelope = InputEnvelope.fit(ctrl, float(problem.horizon), forward.times, forward.particles, device)
    if problem.bounds is not None:
        ctrl.saturation = Saturation(problem.bounds)
    return ctrl


def guard_rate(problem) -> float:
    """The obstacle guard's rate: 1 / (2 h), h the largest step of the rollout's grid (stretched),
    so that r h <= 1/2 holds at every step (a `dense_end` grid's largest step is up to twice
    horizon / steps; docs/theory.md#handover-and-obstacle-guard)."""
    from ..rollout.stage import rollout_grid

    opt = problem.rollout
    if opt.grid == "uniform":  # every step is the span / steps
        steps = opt.steps or max(1, round(float(problem.horizon) / problem.dt))
        return 0.5 * steps / (float(problem.horizon) * float(opt.stretch))
    return 0.5 / float(np.diff(rollout_grid(problem)).max())


def _handover(ctrl: Controller, problem, system, forward, device: str) -> HandoverController:
    """`rollout.handover`: ctrl blended into the KDE field where the forward density is low."""
    if not problem.noise.has_density:
        raise StageError("rollout.handover compares the forward density with the noise density p_n, and "
                         "`noise: forward` has none: use noise: uniform or gaussian, or handover: 0")
    geometry = _geometry(problem)
    noise = _noise(problem, geometry)
    ro = problem.rollout
    # renormalised at the walls and obstacles like the score targets (train.walls)
    kde = _kde_controller(problem, system, forward, device,
                          None if problem.noise.score_vanishes else _NoiseScore(system, noise),
                          ro.handover_bandwidth_scale or problem.train.bandwidth_scale)
    return HandoverController(ctrl, kde, noise, ro.handover)


def _kde_controller(problem, system, forward, device: str, noise_score, bandwidth_scale: float) -> KDEController:
    """The `kde` law on the forward snapshots, at train.bandwidth x bandwidth_scale, renormalised at
    the walls and obstacles as train.walls says (`common._kde_walls`), on a mixture of Gaussians
    whitened within its components as the score targets are (`score.kde_groups`)."""
    from .score import first_snapshot, kde_groups

    opts = problem.train
    return KDEController(system, forward.times, forward.particles, problem.horizon,
                         bandwidth=opts.bandwidth, periodic=problem.periods, memory_mb=opts.kde_memory_mb,
                         noise_score=noise_score, device=device, bandwidth_scale=bandwidth_scale,
                         walls=_kde_walls(problem), groups=kde_groups(problem, forward),
                         first=first_snapshot(problem, forward.times))


def _subtracts(meta: dict, problem) -> bool:
    """The law subtracts grad log p_n (`noise_score` in meta); for a uniform p_n it vanishes inside
    the domain: nothing to subtract."""
    return bool(meta.get("noise_score")) and not problem.noise.score_vanishes


def load_network(dir: Path, meta: dict, problem, system, forward, device: str) -> Controller:
    """score and kl: the MLP's weights; a score network (kl too when train.init is score, the
    meta then holds `target_scale`) becomes s_theta(T - t, x) - grad_c log p_n(x)."""
    algo = meta["algorithm"]
    cfg = NetConfig.from_json(meta["net"])
    net = MLP(cfg).to(device)
    try:
        state = torch.load(dir / meta.get("weights", WEIGHTS), weights_only=True, map_location=device)
        net.load_state_dict(state)
    except (OSError, RuntimeError, KeyError, pickle.UnpicklingError) as err:
        # weights_only refuses anything but tensors and plain containers
        raise StageError(f"train artifact {dir}: cannot load the network weights ({err}); "
                         f"rerun `diffplan train`") from err
    net.eval()
    if algo != "score" and "target_scale" not in meta:
        return PolicyNetController(net)
    ts = meta["target_scale"]
    noise = _NoiseScore(system, _noise(problem, _geometry(problem))) if _subtracts(meta, problem) else None
    ctrl = ScoreNetController(net, _ScaleTable(ts["times"], ts["scale"], device), problem.horizon, noise)
    ctrl.algorithm = algo
    return ctrl


def load_gramian(dir: Path, meta: dict, problem, system, forward, device: str) -> Controller:
    """gramian: B^T grad log p^f_{T-t}, from the forward stage's closed-form law."""
    law = forward.lti_law() if hasattr(forward, "lti_law") else None
    if law is None:
        raise StageError("the gramian controller needs the forward stage's closed-form LTI law")
    return GramianController(law, system.B, problem.horizon)


def load_kde(dir: Path, meta: dict, problem, system, forward, device: str) -> Controller:
    """kde: the KDE score of the forward snapshots, evaluated on the fly."""
    noise = _NoiseScore(system, _noise(problem, _geometry(problem))) if _subtracts(meta, problem) else None
    return _kde_controller(problem, system, forward, device, noise, problem.train.bandwidth_scale)
