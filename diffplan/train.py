"""Stage `train`: the feedback law pi(t, x), by one of four algorithms (`ALGORITHMS`).

    algo = resolve_algorithm(problem)          # score | kl | gramian | kde
    meta = run_train(problem, system, forward, out)
    ctrl = load_controller(out, meta, problem, system, forward)
    u = ctrl(t, x)                             # t in [0, T] (controlled time), x (B, d) -> (B, m)

- `score` (Algorithm 2): KDE nonholonomic-score targets Y_i log p^f_{t_k}(X_j)
  at every forward snapshot (cached as targets.npy), a network s_theta(t, x)
  fitted to them by least squares; pi(t, x) = s_theta(T - t, x) - grad_c log p_n(x).
- `kl` (Algorithm 1): a controller network trained by backpropagation through
  the reverse rollout, loss the KDE-KL (or energy distance) to p^f_{T - t_k}.
- `gramian` (LTI): pi(t, x) = B^T grad log p^f_{T-t}(x) from the closed-form law.
- `kde`: Algorithm 2's controller with the KDE score evaluated on the fly.

The optimisation loop (`fit`) is one function shared by the two network
algorithms: a step function computes a minibatch loss and its gradients,
gradients pass `_all_reduce_gradients` (the data-parallel point; a no-op in
one process), Adam steps with the scheduled learning rate. Ctrl-C keeps the
best model so far and a resumable checkpoint (meta["complete"] is False).

Artifact: meta (JSON: algorithm, settings, network config, normalisation,
time map, loss history, wall time), weights.pt (state_dict of tensors,
loaded with weights_only=True), targets.npy (score), checkpoint.pt and
train_state.json (resume).
"""
from __future__ import annotations

import json
from contextlib import contextmanager
import math
import pickle
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from .errors import StageError
from .kde import GaussianKDE, kde_kl
from .nets import MLP, NetConfig
from .progress import log, progress

WEIGHTS = "weights.pt"
CHECKPOINT = "checkpoint.pt"
TRAIN_STATE = "train_state.json"
TARGETS = "targets.npy"
FORMAT = 1


# ------------------------------------------------------------------ resolution
def resolve_algorithm(problem) -> str:
    """The train.algorithm option, with auto -> gramian for LTI problems on R^d, else score."""
    algo = problem.train.algorithm
    if algo == "auto":
        return "gramian" if problem.closed_form else "score"
    return algo


@contextmanager
def one_cpu_thread(device):
    """One intra-op thread on a CPU while the block runs (restored after).

    The tensors of KDE blocks, minibatch regression and BPTT rollouts are too small
    to gain from a second thread, and on shared cores OpenMP waits cost 2-30x
    (measured: unicycle KDE targets 3.7 s on one thread, 122 s on two under load;
    a score step 32 vs 362 ms; a five_d kl epoch 0.24 s vs 0.4-2.3 s).
    """
    threads = torch.get_num_threads()
    if str(device).startswith("cpu"):
        torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _geometry(problem):
    from .geometry import Geometry

    return Geometry.from_problem(problem)


def _noise(problem, geometry):
    if problem.noise.kind == "forward":
        return None
    from .distributions import noise_distribution

    return noise_distribution(problem, geometry)


def _subtracts_noise_score(problem) -> bool:
    """Algorithm 2's -grad_c log p_n term: the forward drift carries v_i = div g_i + Y_i log p_n
    whenever p_n is known (with or without g0), so the reverse subtracts Y_i log p_n back.
    With `noise: forward` there is no p_n and pi_i = Y_i log p^f_{T-t} alone (method.md)."""
    return problem.noise.kind != "forward"


def _generator(seed: int, stream: int, epoch: int = 0) -> torch.Generator:
    """An independent, reproducible stream per (seed, purpose, epoch): resuming needs no RNG state."""
    return torch.Generator().manual_seed((int(seed) * 1_000_003 + stream * 7919 + epoch) % (2**63))


# ----------------------------------------------------------------- controllers
class Controller:
    """pi(t, x): t the controlled time in [0, T], x (B, d) -> (B, m). Inference only (no grad)."""

    algorithm: str = ""
    guard: "ObstacleGuard | None" = None  # set by load_controller when the problem has obstacles

    def __call__(self, t: float, x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            u = self.evaluate(float(t), x)
            return self.guard(x, u) if self.guard is not None else u

    def evaluate(self, t: float, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


class ObstacleGuard:
    """u -> u' with the closed-loop velocity's component into each obstacle limited to rate times
    the distance to it: n . (g0 + G u') >= -rate * dist (n the outward normal of the obstacle).

    The exact reverse feedback is tangent to a reflecting surface (zero normal flux), so it never
    enters an obstacle; a fitted one leaks through it. The guard adds the least-norm correction
    G^T n (n^T G G^T n)^-1 (-rate dist - n . v) where the bound is violated: the distance then
    decays at most like exp(-rate t) and stays positive (rate dt <= 1/2 keeps rk4 and Euler steps
    outside too), inside it pushes out; elsewhere u is untouched.
    """

    def __init__(self, problem, system, rate: float):
        self.system, self.rate = system, float(rate)
        self.obstacles = list(problem.obstacles)
        # the bound holds off a thin shell (1% of the obstacle's size), not the surface itself, so
        # particles the field presses against an obstacle hover outside it instead of grazing it
        self.margin = {id(ob): 0.01 * (float(ob.radius) if ob.kind == "ball" else
                                      min(b - a for a, b in zip(ob.lower, ob.upper)))
                       for ob in self.obstacles}
        dom = problem.domain
        self.periods = ({i: float(dom.upper[i] - dom.lower[i]) for i in dom.periodic}
                        if dom.bounded else {})

    def _distance_normal(self, ob, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dims = list(ob.dims)
        n = torch.zeros_like(x)
        if ob.kind == "ball":
            rel = x[:, dims] - torch.tensor(ob.center, dtype=x.dtype, device=x.device)
            for k, j in enumerate(dims):  # the nearest periodic image
                if j in self.periods:
                    P = self.periods[j]
                    rel[:, k] = rel[:, k] - P * torch.round(rel[:, k] / P)
            r = rel.norm(dim=1).clamp_min(1e-12)
            n[:, dims] = rel / r.unsqueeze(1)
            return r - float(ob.radius), n
        lo = torch.tensor(ob.lower, dtype=x.dtype, device=x.device)
        hi = torch.tensor(ob.upper, dtype=x.dtype, device=x.device)
        xs = x[:, dims]
        gaps = torch.cat([lo - xs, xs - hi], 1)  # > 0: outside across that face
        g, face = gaps.max(1)  # signed distance to the box (exact inside, a lower bound outside)
        k = face % len(dims)
        sign = torch.where(face < len(dims), -1.0, 1.0).to(x.dtype)
        n[torch.arange(len(x), device=x.device), torch.as_tensor(dims, device=x.device)[k]] = sign
        return g, n

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        xd = x.to(torch.float64)
        ud = u.to(torch.float64)
        G = self.system.inputs(xd)  # (B, d, m)
        for ob in self.obstacles:
            dist, n = self._distance_normal(ob, xd)
            v = self.system.velocity(xd, ud)
            gn = torch.einsum("bdm,bd->bm", G, n)  # G^T n
            need = -self.rate * (dist - self.margin[id(ob)]) - (n * v).sum(1)  # > 0: approaching too fast
            q = gn.square().sum(1)
            fix = (need > 0) & (q > 1e-12)
            ud = ud + torch.where(fix, need / q.clamp_min(1e-12), 0.0).unsqueeze(1) * gn
        return ud.to(u.dtype)


class _NoiseScore:
    """grad_c log p_n(x) = G(x)^T grad log p_n(x): (B, m)."""

    def __init__(self, system, noise):
        self.system, self.noise = system, noise

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        s = torch.as_tensor(self.noise.score(x.double()), dtype=torch.float64, device=x.device)
        G = self.system.inputs(x.double())
        return torch.einsum("bdm,bd->bm", G, s).to(x.dtype)


class _ScaleTable:
    """Per-output target scale sigma(tau), log-linearly interpolated between snapshot times."""

    def __init__(self, times, scale, device="cpu"):
        self.times = torch.as_tensor(np.asarray(times, dtype=np.float64), device=device)
        self.log_scale = torch.log(torch.as_tensor(np.asarray(scale, dtype=np.float64), device=device))

    def __call__(self, tau: torch.Tensor) -> torch.Tensor:
        tau = tau.to(self.times.dtype).clamp(self.times[0], self.times[-1])
        i = torch.searchsorted(self.times, tau.contiguous(), right=True).clamp(1, len(self.times) - 1)
        t0, t1 = self.times[i - 1], self.times[i]
        w = ((tau - t0) / (t1 - t0).clamp_min(1e-300)).unsqueeze(-1)
        return torch.exp((1 - w) * self.log_scale[i - 1] + w * self.log_scale[i])


class ScoreNetController(Controller):
    """Algorithm 2: pi(t, x) = sigma(T - t) s_theta(T - t, x) - grad_c log p_n(x)."""

    algorithm = "score"

    def __init__(self, net: MLP, scales: _ScaleTable, horizon: float, noise_score=None):
        self.net, self.scales, self.horizon, self.noise_score = net.eval(), scales, float(horizon), noise_score

    def nonholonomic_score(self, tau: float, x: torch.Tensor) -> torch.Tensor:
        """The fitted Y log p^f_tau(x) at forward time tau: (B, m)."""
        p = next(self.net.parameters())
        tt = torch.full((x.shape[0],), float(tau), dtype=torch.float64, device=p.device)
        out = self.net(tt.to(p.dtype), x.to(device=p.device, dtype=p.dtype)).double()
        return (out * self.scales(tt)).to(device=x.device, dtype=x.dtype)

    def evaluate(self, t, x):
        u = self.nonholonomic_score(self.horizon - t, x)
        return u - self.noise_score(x) if self.noise_score is not None else u


class PolicyNetController(Controller):
    """Algorithm 1: pi(t, x) = pi_theta(t, x)."""

    algorithm = "kl"

    def __init__(self, net: MLP):
        self.net = net.eval()

    def evaluate(self, t, x):
        p = next(self.net.parameters())
        return self.net(t, x.to(device=p.device, dtype=p.dtype)).to(device=x.device, dtype=x.dtype)


class GramianController(Controller):
    """LTI: pi(t, x) = B^T grad log p^f_{T-t}(x), the exact closed-form score (method.md, LTI).

    The law memoises its per-time pieces (e^{-A tau}, Sigma_tau, precisions) by tau = T - t;
    `prepare(times)` computes them for a whole rollout grid in one batch beforehand (the
    rollout stage calls it with every time its integrator will ask for). Either way each
    call reuses them: the values are those of the uncached closed form.
    """

    algorithm = "gramian"

    def __init__(self, law, B: np.ndarray, horizon: float):
        self.law, self.horizon = law, float(horizon)
        self.B = torch.as_tensor(np.asarray(B, dtype=np.float64))

    def prepare(self, times) -> None:
        """Precompute the law's pieces at tau = T - t for every controlled time t in `times`."""
        taus = [self.horizon - float(t) for t in np.asarray(times, dtype=np.float64).reshape(-1)]
        self.law.precompute([tau for tau in taus if tau > 0])  # tau <= 0 raises when evaluated

    def evaluate(self, t, x):
        try:
            s = torch.as_tensor(self.law.score(self.horizon - t, x.double()), dtype=torch.float64)
        except ValueError as err:  # tau = 0 with a Dirac target: the score does not exist
            raise StageError(f"gramian controller at t = {t:g}: {err}; stop short of T "
                             "(rollout.eps > 0)") from err
        return (s.to(x.device) @ self.B.to(x.device)).to(x.dtype)


class KDEController(Controller):
    """Algorithm 2 without a network: the KDE nonholonomic score of the stored forward snapshots,
    linearly interpolated in time between the two snapshots around T - t."""

    algorithm = "kde"

    def __init__(self, system, times, particles, horizon: float, *, bandwidth, periodic, memory_mb,
                 noise_score=None, device="cpu"):
        self.system, self.horizon, self.noise_score = system, float(horizon), noise_score
        self.times = np.asarray(times, dtype=np.float64)
        self.particles = particles
        self.kw = dict(bandwidth=bandwidth, periodic=periodic, memory_mb=memory_mb)
        self.device = device
        self._kdes: dict[int, GaussianKDE] = {}

    def _kde(self, k: int) -> GaussianKDE:
        if k not in self._kdes:
            pts = torch.as_tensor(np.array(self.particles[k]), dtype=torch.float32, device=self.device)
            self._kdes[k] = GaussianKDE(pts, **self.kw)
        return self._kdes[k]

    def _at(self, k: int, x: torch.Tensor) -> torch.Tensor:
        kde = self._kde(k)
        s = kde.score(x.to(device=self.device, dtype=torch.float32)).to(torch.float64)
        if isinstance(self.kw["bandwidth"], str):  # the deconvolution of score_targets
            s = s * (1.0 + kde.h ** 2)
        G = self.system.inputs(x.to(device=self.device, dtype=torch.float64))
        return torch.einsum("bdm,bd->bm", G, s)

    def evaluate(self, t, x):
        tau = min(max(self.horizon - t, self.times[0]), self.times[-1])
        i = int(np.clip(np.searchsorted(self.times, tau, side="right"), 1, len(self.times) - 1))
        t0, t1 = self.times[i - 1], self.times[i]
        w = (tau - t0) / (t1 - t0) if t1 > t0 else 0.0
        u = self._at(i - 1, x) if w < 1e-9 else self._at(i, x) if w > 1 - 1e-9 else \
            (1 - w) * self._at(i - 1, x) + w * self._at(i, x)
        u = u.to(device=x.device, dtype=x.dtype)
        return u - self.noise_score(x) if self.noise_score is not None else u


# ------------------------------------------------------------ optimisation loop
@dataclass
class LoopState:
    epoch: int = 0  # next epoch to run
    history: list = field(default_factory=list)  # {epoch, train, val}
    best: float = math.inf
    best_epoch: int = -1


def _all_reduce_gradients(model: torch.nn.Module) -> None:
    """Data-parallel point: average gradients over processes (no-op without torch.distributed)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        world = dist.get_world_size()
        for p in model.parameters():
            if p.grad is not None:
                dist.all_reduce(p.grad)
                p.grad /= world


def _lr_at(opts, epoch: int) -> float:
    if opts.lr_schedule == "cosine" and opts.epochs > 0:
        return opts.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * epoch / opts.epochs)))
    return opts.lr


def _state_copy(model) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _resume_epoch(resume: Path | None) -> int:
    if resume is None:
        return 0
    return int(json.loads((Path(resume) / TRAIN_STATE).read_text())["epoch"])


def _save_checkpoint(out: Path, model, opt, best: dict, state: LoopState) -> None:
    """checkpoint.pt (tensors and plain containers only) and train_state.json, each written to a
    temporary name and renamed, so an interrupt mid-write never leaves a torn checkpoint."""
    tmp = out / (CHECKPOINT + ".tmp")
    torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "best": best}, tmp)
    tmp.replace(out / CHECKPOINT)
    tmp = out / (TRAIN_STATE + ".tmp")
    tmp.write_text(json.dumps({"epoch": state.epoch, "history": state.history, "best": state.best,
                               "best_epoch": state.best_epoch}))
    tmp.replace(out / TRAIN_STATE)


def fit(model: torch.nn.Module, step: Callable[[int], float], validate: Callable[[], float], opts,
        out: Path, *, eval_every: int, label: str, resume: Path | None = None) -> tuple[LoopState, dict, bool]:
    """Adam on `step(epoch)` (which computes a minibatch loss and calls backward, returning it).

    Returns (state, best state_dict, complete). Every eval writes a checkpoint; Ctrl-C stops
    cleanly, keeping the best model so far.
    """
    opt = torch.optim.Adam(model.parameters(), lr=opts.lr)
    state = LoopState()
    best = _state_copy(model)
    if resume is not None:
        ck = torch.load(Path(resume) / CHECKPOINT, weights_only=True, map_location="cpu")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        best = ck["best"]
        st = json.loads((Path(resume) / TRAIN_STATE).read_text())
        state = LoopState(epoch=int(st["epoch"]), history=list(st["history"]), best=float(st["best"]),
                          best_epoch=int(st["best_epoch"]))
        log(f"diffplan: train: resuming at epoch {state.epoch} of {opts.epochs}")

    def evaluate(epoch: int, train_loss: float | None) -> None:
        val = float(validate())
        state.history.append({"epoch": epoch, "train": train_loss, "val": val})
        if val < state.best or not math.isfinite(state.best):
            state.best, state.best_epoch = val, epoch
            best.update(_state_copy(model))
        _save_checkpoint(out, model, opt, best, state)

    complete = True
    running, n_run = 0.0, 0
    try:
        if not state.history:
            with torch.no_grad():
                evaluate(0, None)  # the untrained loss: what the training has to improve on
        with progress(label, total=opts.epochs) as bar:
            bar.advance(state.epoch)
            for epoch in range(state.epoch, opts.epochs):
                for g in opt.param_groups:
                    g["lr"] = _lr_at(opts, epoch)
                opt.zero_grad(set_to_none=True)
                loss = step(epoch)
                if not math.isfinite(loss):
                    raise StageError(f"{label}: the loss is {loss} at epoch {epoch}; try a smaller "
                                     f"train.lr (now {opts.lr:g})")
                _all_reduce_gradients(model)
                opt.step()
                running += loss
                n_run += 1
                state.epoch = epoch + 1
                if state.epoch % eval_every == 0 or state.epoch == opts.epochs:
                    model.eval()
                    with torch.no_grad():
                        evaluate(state.epoch, running / max(n_run, 1))
                    model.train()
                    running, n_run = 0.0, 0
                bar.advance(1, loss=float(loss))
    except KeyboardInterrupt:
        complete = False
        log(f"diffplan: train interrupted at epoch {state.epoch}; keeping the best model "
            f"(epoch {state.best_epoch}, val {state.best:.4g})")
        _save_checkpoint(out, model, opt, best, state)
    model.eval()
    return state, best, complete


# ------------------------------------------------------- Algorithm 2: score
def score_targets(system, times, particles, *, bandwidth, periodic, memory_mb, device="cpu",
                  label="train: KDE targets", deconvolve: bool = False) -> np.ndarray:
    """s_i(t_k, X_j) = Y_i log phat_{t_k}(X_j), leave-one-out, every snapshot: (K, N, m) float32.

    deconvolve: for a rule bandwidth (kernel h^2 Sigma on whitened coordinates) multiply by the
    Gaussian deconvolution factor 1 + h^2: the KDE of N(mu, Sigma) is N(mu, (1 + h^2) Sigma), whose
    score is the true one divided by 1 + h^2. Left in, that shrinkage under-contracts the reverse
    flow at every step (unicycle, 5000 particles, h = 0.30: terminal energy ratio 0.020 -> 0.012);
    where the density is flat the score, and the change, vanish. (Mirror images across the walls
    and obstacles were tried too: they impose d p / d n = 0, not the conormal zero-flux condition
    of the forward SDE, and made the obstacle unicycle worse.)
    """
    K, N, d = particles.shape
    out = np.empty((K, N, system.m), dtype=np.float32)
    with progress(label, total=K) as bar:
        for k in range(K):
            pts = torch.as_tensor(np.array(particles[k]), dtype=torch.float32, device=device)
            kde = GaussianKDE(pts, bandwidth=bandwidth, periodic=periodic, memory_mb=memory_mb)
            s = kde.score(pts, leave_one_out=True).double()
            if deconvolve and isinstance(bandwidth, str):
                s = s * (1.0 + kde.h ** 2)
            G = system.inputs(pts.double())
            out[k] = torch.einsum("bdm,bd->bm", G, s).cpu().numpy()
            bar.advance(1)
    return out


def _net_config(problem, opts, out: int, time_scale: float, particles) -> NetConfig:
    return NetConfig.for_problem(problem, out=out, hidden=opts.hidden, activation=opts.activation,
                                 time_features=opts.time_features, time_scale=time_scale, particles=particles)


def train_score(problem, system, forward, out: Path, device: str, resume: Path | None) -> dict:
    opts = problem.train
    times = np.asarray(forward.times, dtype=np.float64)
    parts = np.array(forward.particles)  # a private copy (the forward artifact is memory-mapped)
    K, N, d = parts.shape
    m = system.m
    periodic = problem.periods
    cached = Path(resume) / TARGETS if resume is not None else None
    t0 = time.perf_counter()
    if cached is not None and cached.exists():
        targets = np.load(cached, allow_pickle=False)
        if targets.shape != (K, N, m):
            targets = None
    else:
        targets = None
    if targets is None:
        with one_cpu_thread(device):
            targets = score_targets(system, times, parts, bandwidth=opts.bandwidth, periodic=periodic,
                                    memory_mb=opts.kde_memory_mb, device=device, deconvolve=True)
    np.save(out / TARGETS, targets)
    targets_s = time.perf_counter() - t0

    # per-snapshot, per-output RMS: every time gets equal weight in the loss, so the small
    # forward times, where the score is large and changes fast, are not drowned out (or vice versa)
    scale = np.sqrt(np.mean(targets.astype(np.float64) ** 2, axis=1))  # (K, m)
    floor = 1e-3 * max(float(scale.max()), 1e-12)
    scale = np.maximum(scale, floor)

    gen = _generator(opts.seed, 1)
    n_all = K * N
    perm = torch.randperm(n_all, generator=gen)
    n_val = int(round(opts.val_fraction * n_all))
    val_idx, train_idx = perm[:n_val], perm[n_val:]
    X = torch.as_tensor(parts.reshape(n_all, d), dtype=torch.float32, device=device)
    Tm = torch.as_tensor(np.repeat(times, N), dtype=torch.float32, device=device)
    Y = torch.as_tensor((targets / scale[:, None, :]).reshape(n_all, m), dtype=torch.float32, device=device)
    train_idx = train_idx.to(device)
    val_idx = val_idx[:50_000].to(device)  # the reported held-out loss needs no more

    cfg = _net_config(problem, opts, m, float(times[-1]) if times[-1] > 0 else 1.0, parts)
    net = MLP(cfg, seed=opts.seed).to(device)
    bs = min(opts.batch_size, len(train_idx))

    def step(epoch: int) -> float:
        g = _generator(opts.seed, 2, epoch)
        b = train_idx[torch.randint(len(train_idx), (bs,), generator=g).to(device)]
        loss = (net(Tm[b], X[b]) - Y[b]).square().sum(-1).mean()
        loss.backward()
        return float(loss.detach())

    def validate() -> float:
        idx = val_idx if len(val_idx) else train_idx[:50_000]
        return float((net(Tm[idx], X[idx]) - Y[idx]).square().sum(-1).mean())

    eval_every = max(1, opts.epochs // 100)
    t1 = time.perf_counter()
    with one_cpu_thread(device):
        state, best, complete = fit(net, step, validate, opts, out, eval_every=eval_every,
                                    label="train: score network", resume=resume)
    fit_s = time.perf_counter() - t1
    net.load_state_dict(best)
    torch.save(best, out / WEIGHTS)

    # held-out relative error in the targets' own units: |s_theta - s| / |s| over the held-out set
    idx = val_idx if len(val_idx) else train_idx[:50_000]
    with torch.no_grad():
        sc = torch.as_tensor(scale, dtype=torch.float32, device=device)
        k_of = (idx // N)
        pred = net(Tm[idx], X[idx]) * sc[k_of]
        true = Y[idx] * sc[k_of]
        rel = float((pred - true).norm() / true.norm().clamp_min(1e-30))
        rel_norm = float((net(Tm[idx], X[idx]) - Y[idx]).norm() / Y[idx].norm().clamp_min(1e-30))
    return {
        "net": cfg.to_json(),
        "weights": WEIGHTS,
        "targets": TARGETS,
        "time_map": {"network_time": "forward", "horizon": float(problem.horizon),
                     "controller": "pi(t, x) = sigma(T - t) * net(T - t, x) - grad_c log p_n(x)"},
        "target_scale": {"times": times.tolist(), "scale": scale.tolist()},
        "noise_score": _subtracts_noise_score(problem),
        "history": state.history, "best_epoch": state.best_epoch, "epochs_run": state.epoch,
        "validation": {"relative_error": rel, "relative_error_normalised": rel_norm,
                       "points": int(len(idx)), "val_loss": state.best},
        "timing": {"targets_s": targets_s, "fit_s": fit_s},
        "data": {"snapshots": K, "particles": N, "samples": n_all},
        "_complete": complete,
    }


# ------------------------------------------------------- Algorithm 1: kl / energy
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
    # evenly spaced forward snapshots, always including tau = 0 (controlled t = T, the target)
    ks = sorted({int(round(v)) for v in np.linspace(0, K - 1, S + 1)[:-1]} | {0})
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
            obs = []
            for ob in problem.obstacles:
                if ob.kind == "ball":
                    obs.append(("ball", list(ob.dims), torch.tensor(ob.center, **kw), float(ob.radius)))
                else:
                    obs.append(("box", list(ob.dims), torch.tensor(ob.lower, **kw), torch.tensor(ob.upper, **kw)))
            cache[key] = (box, obs)
        return cache[key]

    def fold(x, box):
        lo, w, per = box
        y = x - lo
        folded = w - torch.abs(w - torch.remainder(y, 2 * w))  # mirror at both faces, repeatedly
        if dom.periodic:
            folded = torch.where(per, torch.remainder(y, w), folded)
        return lo + folded

    def out_of_obstacles(x, obs):
        for kind, dims, a, b in obs:
            xs = x[:, dims]
            if kind == "ball":
                rel = xs - a
                for k, j in enumerate(dims):  # the nearest periodic image of the ball
                    if j in per_dims:
                        P = per_dims[j]
                        rel = torch.cat([rel[:, :k], (rel[:, k:k + 1] - P * torch.round(rel[:, k:k + 1] / P)),
                                         rel[:, k + 1:]], 1)
                dist = rel.norm(dim=1, keepdim=True).clamp_min(1e-12)
                moved = xs + rel * ((2 * b - dist) / dist - 1)  # radius r - e -> r + e
                xs = torch.where(dist < b, moved, xs)
            else:
                inside = ((xs > a) & (xs < b)).all(1, keepdim=True)
                depth = torch.cat([xs - a, b - xs], 1)
                face = torch.nn.functional.one_hot(depth.argmin(1), 2 * len(dims)).bool()
                moved = torch.where(face[:, :len(dims)], 2 * a - xs,
                                    torch.where(face[:, len(dims):], 2 * b - xs, xs))
                xs = torch.where(inside, moved, xs)
            cols = list(x.unbind(1))
            for k, j in enumerate(dims):
                cols[j] = xs[:, k]
            x = torch.stack(cols, 1)
        return x

    def put_back(x_prev, x_new):
        box, obs = consts(x_new)
        x = fold(x_new, box) if box is not None else x_new
        if obs:
            x = out_of_obstacles(x, obs)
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

    from .system import _torch_namespace

    us = sympy.symbols(f"_u0:{system.m}", real=True)
    exprs = list(system.g0 + system.G * sympy.Matrix(us))
    fn = sympy.lambdify([list(system.x), list(us)], exprs, modules=[_torch_namespace()])

    def velocity(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        vals = fn(x.unbind(1), u.unbind(1))
        cols = [v if isinstance(v, torch.Tensor) else torch.full_like(x[:, 0], float(v)) for v in vals]
        return torch.stack(cols, 1)

    return velocity


class KLTrainer:
    """Backpropagation through the reverse rollout Z_{k+1} = Z_k + dt (g0 + G pi_theta(t_k, Z_k))."""

    def __init__(self, problem, system, forward, net: MLP, *, device="cpu", dtype=torch.float32):
        self.problem, self.system, self.net = problem, system, net
        self.opts = problem.train
        self.device, self.dtype = device, dtype
        self.setup = kl_setup(problem, forward.times)
        self.geometry = _geometry(problem)
        self.put_back = _reflector(problem)
        self.noise = _noise(problem, self.geometry)
        from .distributions import target_distribution

        self.target = target_distribution(problem)
        self.ref = torch.as_tensor(np.array(forward.particles), dtype=dtype, device=device)  # (K, N, d)
        self.periodic = problem.periods
        self.velocity = closed_loop_velocity(system)
        self.grid = torch.arange(self.setup.steps, dtype=torch.float64) * self.setup.dt
        self.weights = self.setup.weights.to(device=device, dtype=dtype)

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
            policy = self.net.stepper(self.grid.to(device=self.device, dtype=self.dtype))
        want = set(self.setup.loss_steps)
        snaps = []
        for k in range(self.setup.steps):
            z = self.put_back(z, z + dt * self.velocity(z, policy(k, z)))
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
        n = n or self.opts.particles
        z0 = self.start(n, gen)
        refs = self.references(n, gen)
        return self.loss(self.rollout(z0, policy), refs)


def train_kl(problem, system, forward, out: Path, device: str, resume: Path | None) -> dict:
    opts = problem.train
    cfg = _net_config(problem, opts, system.m, float(problem.horizon), np.asarray(forward.particles))
    net = MLP(cfg, seed=opts.seed).to(device)
    trainer = KLTrainer(problem, system, forward, net, device=device)
    zero = lambda k, z: z.new_zeros(z.shape[0], system.m)  # noqa: E731

    def step(epoch: int) -> float:
        loss = trainer.epoch_loss(_generator(opts.seed, 3, epoch))
        loss.backward()
        return float(loss.detach())

    val_seed = _generator(opts.seed, 4).initial_seed()

    def validate() -> float:  # the same fixed held-out draw every time
        return float(trainer.epoch_loss(torch.Generator().manual_seed(val_seed)))

    with torch.no_grad():
        uncontrolled = float(trainer.epoch_loss(torch.Generator().manual_seed(val_seed), policy=zero))
    eval_every = max(1, opts.epochs // 50)
    start_epoch = _resume_epoch(resume)
    t1 = time.perf_counter()
    with one_cpu_thread(device):
        state, best, complete = fit(net, step, validate, opts, out, eval_every=eval_every,
                                    label=f"train: kl ({opts.loss})", resume=resume)
    fit_s = time.perf_counter() - t1
    net.load_state_dict(best)
    torch.save(best, out / WEIGHTS)
    s = trainer.setup
    return {
        "net": cfg.to_json(),
        "weights": WEIGHTS,
        "time_map": {"network_time": "controlled", "horizon": float(problem.horizon),
                     "controller": "pi(t, x) = net(t, x)"},
        "rollout": {"steps": s.steps, "dt": s.dt, "loss_steps": s.loss_steps, "loss_snapshots": s.loss_snap,
                    "loss_weights": s.weights.tolist(), "particles": opts.particles, "loss": opts.loss},
        "history": state.history, "best_epoch": state.best_epoch, "epochs_run": state.epoch,
        "validation": {"val_loss": state.best, "uncontrolled_loss": uncontrolled,
                       "ratio": state.best / uncontrolled if uncontrolled > 0 else None},
        "timing": {"fit_s": fit_s, "s_per_epoch": fit_s / max(state.epoch - start_epoch, 1)},
        "_complete": complete,
    }


# ------------------------------------------------------- gramian and kde (no network)
def train_gramian(problem, system, forward, out: Path, device: str, resume: Path | None) -> dict:
    if not problem.dynamics.is_lti:
        raise StageError("train.algorithm: gramian needs a linear system (dynamics given by A, B or "
                         "affine expressions); try train.algorithm=score")
    law = forward.lti_law() if hasattr(forward, "lti_law") else None
    if law is None:
        raise StageError("train.algorithm: gramian needs the forward stage's closed-form LTI law "
                         "(forward.process must give it); rerun `diffplan forward`")
    return {"time_map": {"horizon": float(problem.horizon),
                         "controller": "pi(t, x) = B^T grad log p^f_{T-t}(x) (closed form)"},
            "history": []}


def train_kde(problem, system, forward, out: Path, device: str, resume: Path | None) -> dict:
    return {"time_map": {"horizon": float(problem.horizon),
                         "controller": "pi(t, x) = G^T grad log phat_{T-t}(x) - grad_c log p_n(x), "
                                       "KDE of the forward snapshots, linear in time between them"},
            "noise_score": _subtracts_noise_score(problem), "history": []}


ALGORITHMS: dict[str, Callable[..., dict]] = {
    "score": train_score, "kl": train_kl, "gramian": train_gramian, "kde": train_kde,
}


def run_train(problem, system, forward, out: Path, *, device: str = "cpu", resume: Path | None = None) -> dict:
    """Stage `train`: writes the artifact into `out`, returns its JSON-able meta."""
    algo = resolve_algorithm(problem)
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
        if not (Path(resume) / CHECKPOINT).exists():
            resume = None
    t0 = time.perf_counter()
    meta = ALGORITHMS[algo](problem, system, forward, out, device, resume)
    wall = time.perf_counter() - t0 + prev_wall
    complete = bool(meta.pop("_complete", True))
    if (out / TRAIN_STATE).exists():  # the wall time carries over to a resumed run
        st = json.loads((out / TRAIN_STATE).read_text())
        st["wall_s"] = wall
        (out / TRAIN_STATE).write_text(json.dumps(st))
    meta.update({"format": FORMAT, "algorithm": algo, "settings": _jsonable(asdict(problem.train)),
                 "wall_s": wall, "complete": complete, "device": str(device)})
    return _jsonable(meta)


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(float(v)) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    return v


def load_controller(dir: Path, meta: dict, problem, system, forward, *, device: str = "cpu") -> Controller:
    """The feedback pi(t, x) an artifact describes (weights loaded with weights_only=True); with
    obstacles, the learned laws (score, kde, kl) come with an `ObstacleGuard` at rate 1 / (2 dt),
    dt the rollout step."""
    ctrl = _load_controller(dir, meta, problem, system, forward, device=device)
    if problem.obstacles and ctrl.algorithm in ("score", "kde", "kl"):
        steps = problem.rollout.steps or max(1, round(float(problem.horizon) / problem.dt))
        ctrl.guard = ObstacleGuard(problem, system, rate=0.5 * steps / float(problem.horizon))
    return ctrl


def _load_controller(dir: Path, meta: dict, problem, system, forward, *, device: str = "cpu") -> Controller:
    algo = meta.get("algorithm")
    dir = Path(dir)
    # grad log p_n vanishes inside the domain for a uniform p_n: nothing to subtract
    subtract = bool(meta.get("noise_score")) and problem.noise.kind != "uniform"
    geometry = _geometry(problem) if algo in ("score", "kde") and subtract else None
    if algo in ("score", "kl"):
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
        if algo == "kl":
            return PolicyNetController(net)
        ts = meta["target_scale"]
        noise = _NoiseScore(system, _noise(problem, geometry)) if subtract else None
        return ScoreNetController(net, _ScaleTable(ts["times"], ts["scale"], device), problem.horizon, noise)
    if algo == "gramian":
        law = forward.lti_law() if hasattr(forward, "lti_law") else None
        if law is None:
            raise StageError("the gramian controller needs the forward stage's closed-form LTI law")
        return GramianController(law, system.B, problem.horizon)
    if algo == "kde":
        noise = _NoiseScore(system, _noise(problem, geometry)) if subtract else None
        opts = problem.train
        return KDEController(system, forward.times, forward.particles, problem.horizon,
                             bandwidth=opts.bandwidth, periodic=problem.periods,
                             memory_mb=opts.kde_memory_mb, noise_score=noise, device=device)
    raise StageError(f"train artifact {dir}: unknown algorithm {algo!r}: expected one of {sorted(ALGORITHMS)}")
