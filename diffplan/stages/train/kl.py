"""Algorithm 1 (`kl`): a controller network trained by backpropagation through the reverse
rollout, loss the KDE-KL (or the energy distance) to the forward marginals p^f_{T - t_k}."""
from __future__ import annotations

import math
import shutil
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ...errors import StageError
from ...numerics.kde import kde_kl
from ...numerics.nets import MLP, NetConfig
from ...pipeline.cache import MANIFEST
from ...pipeline.distributed import gather_rows
from ...pipeline.distributed import world as distributed_world
from ...pipeline.fileio import save_torch
from ...progress import log
from ...solvers.ode import euler_step
from .common import CHECKPOINT, WEIGHTS, _generator, _geometry, _net_config, _noise
from .controller import Controller, Saturation
from .fit_quality import convergence_warning, measure_convergence
from .loop import _resume_epoch, fit
from .score import _NoiseScore, _ScaleTable, train_score

__all__ = [
    "INIT_DIR", "PolicyNetController", "energy_distance", "fine_tune_warning", "KLSetup", "kl_setup",
    "closed_loop_velocity",
    "KLTrainer", "train_kl",
]

INIT_DIR = "init"  # train.init = score: where the warm start's own artifact goes


class PolicyNetController(Controller):
    """Algorithm 1: pi(t, x) = pi_theta(t, x)."""

    algorithm = "kl"

    def __init__(self, net: MLP):
        self.net = net.eval()

    def evaluate(self, t, x):
        p = next(self.net.parameters())
        return self.net(t, x.to(device=p.device, dtype=p.dtype)).to(device=x.device, dtype=x.dtype)


class _MeanDistance(torch.autograd.Function):
    """E|a - b| over all pairs of two stacks (S, n, d), (S, m, d): (S,), with a hand-written backward.

    d/da_i mean_j |a_i - b_j| = (1/nm) (a_i sum_j 1/r_ij - sum_j b_j / r_ij): the backward is one
    matmul with the saved 1/r, instead of autograd's chain through sqrt, clamp and the matmul.
    """

    @staticmethod
    def forward(ctx, a, b):
        A = torch.cat([a, a.square().sum(-1, keepdim=True), torch.ones_like(a[..., :1])], -1)
        B = torch.cat([-2 * b, torch.ones_like(b[..., :1]), b.square().sum(-1, keepdim=True)], -1)
        r = torch.bmm(A, B.transpose(1, 2)).clamp_min_(0).add_(1e-12).sqrt_()  # |a_i - b_j| (eps: d|0| finite)
        value = r.mean((1, 2))
        ctx.save_for_backward(a, b, r.reciprocal_())
        return value

    @staticmethod
    def backward(ctx, g):
        a, b, inv_r = ctx.saved_tensors
        n, m = a.shape[1], b.shape[1]
        scale = (g / (n * m)).view(-1, 1, 1)
        ga = gb = None
        if ctx.needs_input_grad[0]:
            ga = (a * inv_r.sum(2, keepdim=True) - torch.bmm(inv_r, b)) * scale
        if ctx.needs_input_grad[1]:
            gb = (b * inv_r.sum(1).unsqueeze(-1) - torch.bmm(inv_r.transpose(1, 2), a)) * scale
        return ga, gb


def energy_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """2 E|X - Y| - E|X - X'| - E|Y - Y'| (V-statistics) for stacks (S, n, d), (S, m, d): (S,)."""
    md = _MeanDistance.apply
    return 2 * md(x, y) - md(x, x) - md(y, y)


def _embed_periodic(x: torch.Tensor, periodic) -> torch.Tensor:
    """Periodic coordinates onto circles of circumference P, (R cos, R sin) with R = P / (2 pi):
    Euclidean distances become chords, which match wrapped differences for small steps."""
    if not periodic:
        return x
    per = dict(periodic)
    cols = []
    for i in range(x.shape[-1]):
        if i in per:
            R = per[i] / (2 * math.pi)
            cols += [R * torch.cos(x[..., i] / R), R * torch.sin(x[..., i] / R)]
        else:
            cols.append(x[..., i])
    return torch.stack(cols, -1)


@dataclass
class KLSetup:
    steps: int
    dt: float
    loss_steps: list          # rollout step index of each loss snapshot
    loss_snap: list           # forward snapshot index compared at each (p^f_{T - t})
    weights: torch.Tensor     # (S,) normalised


def kl_setup(problem, forward_times) -> KLSetup:
    T = float(problem.horizon)
    steps = max(1, int(round(T / problem.dt)))
    dt = T / steps
    times = np.asarray(forward_times, dtype=np.float64)
    K = len(times)
    S = min(problem.train.loss_snapshots, K - 1) if K > 1 else 1
    # the snapshots nearest to evenly spaced times, always including tau = 0 (controlled t = T,
    # the target); not every n-th snapshot, which on a dense_start grid would crowd the loss
    # into the last steps of the rollout
    ks = sorted({int(np.argmin(np.abs(times - v))) for v in np.linspace(times[0], times[-1], S + 1)[:-1]} | {0})
    pairs = {}
    for k in ks:
        j = int(round((T - times[k]) / dt))
        if 1 <= j <= steps:
            pairs.setdefault(j, k)
    if steps not in pairs:
        pairs[steps] = 0
    loss_steps = sorted(pairs)
    w = torch.tensor([problem.train.terminal_weight if j == steps else 1.0 for j in loss_steps],
                     dtype=torch.float64)
    if float(w.sum()) <= 0:
        w = torch.ones_like(w)
    return KLSetup(steps, dt, loss_steps, [pairs[j] for j in loss_steps], w / w.sum())


def _reflector(problem, geometry=None):
    """put_back(x_prev, x_new) -> x in the free set, differentiable a.e. (a mirror is piecewise linear).

    Box faces: the repeated mirror is a triangle-wave fold, periodic coordinates a remainder.
    Obstacles: a point that ended inside is mirrored across the surface along its normal
    (radially for a ball, across the nearest face for a box), then the box fold again. To first
    order in the step this is the geometry's segment mirror, which the rollout stage uses; it
    is written here with out-of-place ops only, because Geometry.reflect's indexed in-place
    updates cannot be backpropagated through.
    """
    dom = problem.domain
    if not dom.bounded and not problem.obstacles:
        return lambda x_prev, x_new: x_new
    d = problem.d
    per_dims = dict((i, float(dom.upper[i] - dom.lower[i])) for i in dom.periodic) if dom.bounded else {}
    cache: dict = {}

    def consts(like):
        key = (like.dtype, like.device)
        if key not in cache:
            kw = dict(dtype=like.dtype, device=like.device)
            box = None
            if dom.bounded:
                lo = torch.tensor(dom.lower, **kw)
                per = torch.zeros(d, dtype=torch.bool, device=like.device)
                per[list(dom.periodic)] = True
                box = (lo, torch.tensor(dom.upper, **kw) - lo, per)
            cache[key] = box
        return cache[key]

    def fold(x, box):
        lo, w, per = box
        y = x - lo
        folded = w - torch.abs(w - torch.remainder(y, 2 * w))  # mirror at both faces, repeatedly
        if dom.periodic:
            folded = torch.where(per, torch.remainder(y, w), folded)
        return lo + folded

    def out_of_obstacles(x):
        for ob in problem.obstacles:
            dims = list(ob.dims)
            xs = ob.mirror(x[:, dims], per_dims)
            cols = list(x.unbind(1))
            for k, j in enumerate(dims):
                cols[j] = xs[:, k]
            x = torch.stack(cols, 1)
        return x

    def put_back(x_prev, x_new):
        box = consts(x_new)
        x = fold(x_new, box) if box is not None else x_new
        if problem.obstacles:
            x = out_of_obstacles(x)
            if box is not None:
                x = fold(x, box)
        return x

    return put_back


def closed_loop_velocity(system) -> Callable:
    """v(x, u) = g0(x) + G(x) u as d expressions in (x, u), lambdified once and stacked.

    Cheaper under autograd than building G (d x m entries) and contracting it: the rollout
    below evaluates it at every step and backpropagates through all of them.
    """
    import sympy

    from ...numerics.system import lambdify_torch

    us = sympy.symbols(f"_u0:{system.m}", real=True)
    exprs = list(system.g0 + system.G * sympy.Matrix(us))
    fn = lambdify_torch([list(system.x), list(us)], exprs)

    def velocity(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        vals = fn(x.unbind(1), u.unbind(1))
        cols = [v if isinstance(v, torch.Tensor) else torch.full_like(x[:, 0], float(v)) for v in vals]
        return torch.stack(cols, 1)

    return velocity


class KLTrainer:
    """Backpropagation through the reverse rollout Z_{k+1} = Z_k + dt (g0 + G pi_theta(t_k, Z_k)),
    the registry's Euler step (`solvers.ode.euler_step`) with the differentiable reflection; with
    bounded controls, pi_theta saturated (`controller.Saturation`)."""

    def __init__(self, problem, system, forward, net: MLP, *, device="cpu", dtype=torch.float32):
        self.problem, self.system, self.net = problem, system, net
        self.opts = problem.train
        self.device, self.dtype = device, dtype
        self.setup = kl_setup(problem, forward.times)
        self.geometry = _geometry(problem)
        self.put_back = _reflector(problem)
        self.noise = _noise(problem, self.geometry)
        from ...numerics.distributions.laws import target_distribution

        self.target = target_distribution(problem)
        self.ref = torch.as_tensor(np.array(forward.particles), dtype=dtype, device=device)  # (K, N, d)
        self.periodic = problem.periods
        self.velocity = closed_loop_velocity(system)
        self.grid = torch.arange(self.setup.steps, dtype=torch.float64) * self.setup.dt
        self.weights = self.setup.weights.to(device=device, dtype=dtype)
        # () -> policy(k, z) for one rollout; None: the network itself, pi(t_k, z) = net(t_k, z)
        self.policy_factory: Callable[[], Callable] | None = None
        # bounded controls: the rollout the loss sees is driven by the saturated inputs
        self.saturation = Saturation(problem.bounds) if problem.bounds is not None else None
        self.rolled_out = None  # data-parallel: the particles this rank rolled out in its last epoch

    def start(self, n: int, gen: torch.Generator) -> torch.Tensor:
        if self.noise is not None:
            x = self.noise.sample(n, gen, dtype=torch.float64)
        else:
            pts = self.ref[-1]
            x = pts[torch.randint(len(pts), (n,), generator=gen).to(pts.device)]
        return torch.as_tensor(x).to(device=self.device, dtype=self.dtype)

    def references(self, n: int, gen: torch.Generator) -> torch.Tensor:
        """(S, n, d): fresh target samples at the terminal snapshot, forward subsamples elsewhere."""
        clouds = []
        for k in self.setup.loss_snap:
            if k == 0:
                y = torch.as_tensor(self.target.sample(n, gen, dtype=torch.float64))
                clouds.append(y.to(device=self.device, dtype=self.dtype))
            else:
                pts = self.ref[k]
                clouds.append(pts[torch.randint(len(pts), (n,), generator=gen).to(pts.device)])
        return torch.stack(clouds)

    def rollout(self, z: torch.Tensor, policy=None) -> torch.Tensor:
        """States at the loss steps (S, n, d); policy(k, z) -> (n, m) defaults to the network."""
        dt = self.setup.dt
        if policy is None:
            policy = (self.policy_factory() if self.policy_factory is not None
                      else self.net.stepper(self.grid.to(device=self.device, dtype=self.dtype)))
        want = set(self.setup.loss_steps)
        snaps = []
        for k in range(self.setup.steps):
            def f(t, z, k=k):  # the policy is indexed by the step, t_k = k dt
                u = policy(k, z)
                if self.saturation is not None:
                    u = self.saturation(u)
                return self.velocity(z, u), u

            z = self.put_back(z, euler_step(f, k * dt, z, dt)[0])
            if k + 1 in want:
                snaps.append(z)
        return torch.stack(snaps)

    def loss(self, snaps: torch.Tensor, refs: torch.Tensor) -> torch.Tensor:
        if self.opts.loss == "energy":
            per = energy_distance(_embed_periodic(snaps, self.periodic), _embed_periodic(refs, self.periodic))
        else:
            per = kde_kl(snaps, refs, bandwidth=self.opts.bandwidth, periodic=self.periodic,
                         memory_mb=self.opts.kde_memory_mb)
        return (per * self.weights).sum()

    def epoch_loss(self, gen: torch.Generator, n: int | None = None, policy=None) -> torch.Tensor:
        """The loss of one rollout of n particles. Data-parallel: every rank draws the same start
        and references, rolls out its contiguous share of the start, and the shares' snapshots
        are gathered with a gather that carries gradients, so each rank holds the whole loss and
        backpropagates into its own share only (docs/cli.md#data-parallel-training)."""
        n = n or self.opts.particles
        z0 = self.start(n, gen)
        refs = self.references(n, gen)
        size, rank = distributed_world()
        if size == 1:
            return self.loss(self.rollout(z0, policy), refs)
        shares = z0.tensor_split(size)
        snaps = self.rollout(shares[rank], policy)  # (S, n_rank, d)
        self.rolled_out = snaps.shape[1]  # what this rank rolled out (the artifact records it)
        rows = gather_rows(snaps.transpose(0, 1), [len(s) for s in shares])  # (n, S, d), the start's order
        return self.loss(rows.transpose(0, 1), refs)


class _ScorePolicy:
    """train.init = score: the policy of Algorithm 2's controller on the rollout grid,
    pi(t_k, z) = sigma(T - t_k) s_theta(T - t_k, z) - grad_c log p_n(z), differentiable in theta."""

    def __init__(self, net: MLP, scales, horizon: float, grid: torch.Tensor, noise_score=None, *,
                 device="cpu", dtype=torch.float32):
        tau = (float(horizon) - grid.to(torch.float64)).clamp_min(0.0)
        self.net, self.noise_score = net, noise_score
        self.tau = tau.to(device=device, dtype=dtype)
        self.sigma = scales(tau.to(device)).to(dtype)  # (steps, m)

    def __call__(self) -> Callable:
        step = self.net.stepper(self.tau)
        sigma, noise = self.sigma, self.noise_score
        if noise is None:
            return lambda k, z: step(k, z) * sigma[k]
        return lambda k, z: step(k, z) * sigma[k] - noise(z)


def _warm_start(problem, system, forward, out: Path, device: str, resume: Path | None, cached=None):
    """Fit Algorithm 2's score network into out/init (train.init = score), or copy it there from
    `cached`, a `score` train artifact of the same settings: (net, its meta), or (None, meta) when
    that fit was interrupted."""
    if forward.process != "system":
        raise StageError(f"train.init: score starts from Algorithm 2's network, which reverses the "
                         f"system forward process, but the forward stage ran `{forward.process}`; "
                         f"leave forward.process at auto or set it to system")
    warm = problem.train_init or replace(problem.train, algorithm="score", init="none")
    init_dir = Path(out) / INIT_DIR
    init_dir.mkdir(parents=True, exist_ok=True)
    if cached is not None:
        log(f"train: the warm start (train.init: score) is the cached score fit of the same settings "
            f"({cached.path})")
        for f in sorted(Path(cached.path).iterdir()):
            if f.is_file() and f.name != MANIFEST:
                shutil.copyfile(f, init_dir / f.name)
        meta = dict(cached.meta)
    else:
        prev = Path(resume) / INIT_DIR if resume is not None else None
        if prev is not None and not (prev / CHECKPOINT).exists():
            prev = None
        meta = train_score(replace(problem, train=warm), system, forward, init_dir, device, prev,
                           label="train: the warm start (train.init: score)", keys="train.score")
    if not meta.get("_complete", True):
        return None, meta
    net = MLP(NetConfig.from_json(meta["net"])).to(device)
    net.load_state_dict(torch.load(init_dir / WEIGHTS, weights_only=True, map_location=device))
    return net, meta


def fine_tune_warning(state, opts) -> str | None:
    """A warm-started kl whose epochs never beat the warm start's held-out loss (its best epoch is
    0: the law is the score network's, and the epochs were spent for nothing), or None."""
    if state.best_epoch != 0 or state.epoch == 0:
        return None
    return (f"warning: train: kl: no epoch of the fine-tune beat its warm start's held-out loss "
            f"{state.best:.4g} ({state.epoch} epochs): the law is the score network's as it was.\n"
            f"  A smaller step may descend where this one did not: train.kl.lr (now {opts.lr:g}) lower, "
            f"or train.kl.epochs=0 to skip the fine-tune")


def train_kl(problem, system, forward, out: Path, device: str, resume: Path | None, warm=None) -> dict:
    """Algorithm 1 into `out`; with train.init = score from the score network, fitted first or,
    given `warm` (a cached `score` train artifact of the warm start's settings), copied from it."""
    opts = problem.train
    init_meta = None
    if opts.init == "score":
        net, init_meta = _warm_start(problem, system, forward, out, device, resume, warm)
        if net is None:  # interrupted in the warm start: --resume continues it
            return {"init": {k: v for k, v in init_meta.items() if k != "_complete"},
                    "history": [], "_complete": False}
        cfg = net.cfg
        if resume is not None and not (Path(resume) / CHECKPOINT).exists():
            resume = None  # nothing of Algorithm 1 to resume yet
    else:
        cfg = _net_config(problem, opts, system.m, float(problem.horizon), np.asarray(forward.particles))
        net = MLP(cfg, seed=opts.seed).to(device)
    trainer = KLTrainer(problem, system, forward, net, device=device)
    if init_meta is not None:
        ts = init_meta["target_scale"]
        subtract = bool(init_meta.get("noise_score")) and not problem.noise.score_vanishes
        noise = _NoiseScore(system, _noise(problem, trainer.geometry)) if subtract else None
        trainer.policy_factory = _ScorePolicy(net, _ScaleTable(ts["times"], ts["scale"], device),
                                              problem.horizon, trainer.grid, noise, device=device,
                                              dtype=trainer.dtype)
    zero = lambda k, z: z.new_zeros(z.shape[0], system.m)  # noqa: E731

    world = distributed_world()[0]

    def step(epoch: int) -> float:
        loss = trainer.epoch_loss(_generator(opts.seed, 3, epoch))
        # data-parallel: every rank holds the whole loss; the gather's backward sums the ranks'
        # gradients of each share, and the loop sums the losses, so each rank counts 1/world of it
        (loss / world if world > 1 else loss).backward()
        return float(loss.detach()) / world

    val_seed = _generator(opts.seed, 4).initial_seed()

    def validate() -> float:  # the same fixed held-out draw every time
        return float(trainer.epoch_loss(torch.Generator().manual_seed(val_seed)))

    with torch.no_grad():
        uncontrolled = float(trainer.epoch_loss(torch.Generator().manual_seed(val_seed), policy=zero))
    eval_every = max(1, opts.epochs // 50)
    start_epoch = _resume_epoch(resume)
    t1 = time.perf_counter()
    state, best, complete = fit(net, step, validate, opts, out, eval_every=eval_every,
                                label=f"train: kl ({opts.loss})", resume=resume)
    fit_s = time.perf_counter() - t1
    net.load_state_dict(best)
    save_torch(best, out / WEIGHTS)
    convergence = measure_convergence(state.history, opts, f"train: kl ({opts.loss})")
    warning = convergence_warning(convergence, asdict(opts))
    if warning is None and init_meta is not None and complete:
        warning = fine_tune_warning(state, opts)
    if warning:
        log(warning)
    s = trainer.setup
    meta = {
        "net": cfg.to_json(),
        "weights": WEIGHTS,
        "time_map": {"network_time": "controlled", "horizon": float(problem.horizon),
                     "controller": "pi(t, x) = net(t, x)"},
        "rollout": {"steps": s.steps, "dt": s.dt, "loss_steps": s.loss_steps, "loss_snapshots": s.loss_snap,
                    "loss_weights": s.weights.tolist(), "particles": opts.particles, "loss": opts.loss},
        "history": state.history, "best_epoch": state.best_epoch, "epochs_run": state.epoch,
        "validation": {"val_loss": state.best, "uncontrolled_loss": uncontrolled,
                       "ratio": state.best / uncontrolled if uncontrolled > 0 else None},
        "convergence": convergence,
        "warnings": [*(init_meta or {}).get("warnings", ()), *([warning] if warning else [])],
        "timing": {"fit_s": fit_s, "s_per_epoch": fit_s / max(state.epoch - start_epoch, 1)},
        **({"data_parallel": {"ranks": world, "particles": trainer.rolled_out}} if world > 1 else {}),
        "_complete": complete,
    }
    if init_meta is not None:
        # the controller keeps Algorithm 2's form (network at forward time, per-time scale)
        meta["time_map"] = dict(init_meta["time_map"])
        meta["target_scale"] = init_meta["target_scale"]
        meta["noise_score"] = init_meta["noise_score"]
        meta["validation"]["init_loss"] = state.history[0]["val"] if state.history else None
        meta["init"] = {"algorithm": "score", "dir": INIT_DIR,
                        **{k: init_meta[k] for k in ("best_epoch", "epochs_run", "validation", "fit", "timing", "data")}}
    return meta
