"""Algorithm 2 (`score`): KDE nonholonomic-score targets at every forward snapshot and a
network s_theta(t, x) fitted to them; pi(t, x) = s_theta(T - t, x) - grad_c log p_n(x)."""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from ...numerics.kde import GaussianKDE
from ...numerics.nets import MLP
from ...pipeline.distributed import world as distributed_world
from ...pipeline.fileio import save_npy, save_torch
from ...pipeline.threads import compute_threads, intra_op_threads
from ...progress import log, progress
from .common import TARGETS, WEIGHTS, _generator, _geometry, _kde_walls, _net_config, _noise, _subtracts_noise_score
from .controller import Controller
from .fit_quality import measure_score_fit, normalised_noise, score_fit_warning
from .loop import fit

__all__ = ["ScoreNetController", "score_targets", "extra_queries", "train_score", "kde_groups", "first_snapshot"]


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


def kde_groups(problem, forward):
    """(N,) the component of a mixture target of Gaussians each forward particle starts at (the
    largest weighted density at its first snapshot, the target sample), or None with no such target."""
    from ...numerics.metrics import component_labels

    if float(np.asarray(forward.times)[0]) != 0.0:
        return None
    return component_labels(problem, np.asarray(forward.particles[0]))


def first_snapshot(problem, times) -> int:
    """The first forward snapshot the score fit and the KDE fields use: 1 where the target has Dirac
    components and snapshot 0 is tau = 0 (the Diracs themselves: no density, and a KDE of a few
    distinct points whose targets are unbounded; docs/theory.md#kde-score-estimates), else 0."""
    times = np.asarray(times, dtype=np.float64)
    return int(bool(problem.target.atoms()) and len(times) > 1 and float(times[0]) == 0.0)


def score_targets(system, times, particles, *, bandwidth, periodic, memory_mb, device="cpu",
                  label="train: KDE targets", deconvolve: bool = False, queries=None,
                  bandwidth_scale: float = 1.0, fit: int = 0, workers: int = 1, walls=None,
                  groups=None) -> np.ndarray:
    """s_i(t_k, X_j) = Y_i log phat_{t_k}(X_j), leave-one-out, every snapshot: (K, N, m) float32;
    with queries (K, M, d), also at those points (no point left out), after the particles':
    (K, N + M, m). fit > 0: the targets only at the first `fit` particles of each snapshot (still
    leave-one-out), the KDE of all of them, (K, fit + M, m): a KDE of many particles costs its
    size times the points where it is evaluated, not its size squared.

    workers > 1 (a CPU): that many snapshots at a time, each on one torch thread in a thread of
    its own (torch releases the GIL inside its kernels). Each snapshot's arithmetic is then the
    one-thread arithmetic whatever the count, so the targets are bit for bit those of
    workers = 1, which several intra-op threads would not give (their reductions split
    differently); and on 2 cores it is a little faster too (`benchmarks/threads.py`).

    walls: (lower, upper, obstacles) of the domain (`common._kde_walls`), or None: the targets are
    those of the KDE divided by its kernel's mass inside the box and outside the obstacles, C(x)
    (docs/theory.md#kde-near-the-walls): the score minus
    grad log C. Near a wall the plain KDE misses the mass its kernels put outside the box, and
    its score points inwards even where the density is flat.

    groups: (N,) labels of the particles' modes (`metrics.component_labels` of a mixture target's
    samples, the particles keeping their order over the snapshots), or None: each snapshot's
    kernel is then h^2 times the covariance within the modes, not the whole cloud's, which on
    separate modes is mostly the distance between them (docs/theory.md#kde-score-estimates).

    deconvolve: for a rule bandwidth (kernel h^2 Sigma on whitened coordinates) multiply the
    score, renormalised first where there are walls, by the Gaussian deconvolution factor
    1 + h^2: the KDE of N(mu, Sigma) is N(mu, (1 + h^2) Sigma), whose score is the true one
    divided by 1 + h^2. Left in, that shrinkage under-contracts the reverse
    flow at every step (unicycle, 5000 particles, h = 0.30: terminal energy ratio 0.020 -> 0.012);
    where the density is flat the score, and the change, vanish. (Mirror images across the walls
    and obstacles were tried too: they impose d p / d n = 0, not the conormal zero-flux condition
    of the forward SDE, and made the obstacle unicycle worse; the renormalisation of `walls`
    imposes no boundary condition.)
    """
    K, N_all, d = particles.shape
    N = min(fit, N_all) if fit else N_all  # targets at the first N particles, KDE of all of them
    M = 0 if queries is None else queries.shape[1]
    out = np.empty((K, N + M, system.m), dtype=np.float32)
    groups = None if groups is None else torch.as_tensor(np.asarray(groups))

    def one(k: int) -> None:
        pts = torch.as_tensor(np.array(particles[k]), dtype=torch.float32, device=device)
        kde = GaussianKDE(pts, bandwidth=bandwidth, periodic=periodic, memory_mb=memory_mb,
                          scale=bandwidth_scale, groups=groups)
        at = pts[:N]
        s = kde.score(at, leave_one_out=True).double()
        if M:
            q = torch.as_tensor(np.asarray(queries[k]), dtype=torch.float32, device=device)
            at, s = torch.cat([at, q]), torch.cat([s, kde.score(q).double()])
        if walls is not None:  # renormalised first: the deconvolution is of the corrected KDE's score
            s = s - kde.wall_correction(at, *walls)[1].double()
        if deconvolve and isinstance(bandwidth, str):
            s = s * (1.0 + kde.h ** 2)
        G = system.inputs(at.double())
        out[k] = torch.einsum("bdm,bd->bm", G, s).cpu().numpy()

    workers = max(1, min(int(workers), K)) if str(device).startswith("cpu") else 1
    with progress(label, total=K) as bar:
        if workers == 1:
            for k in range(K):
                one(k)
                bar.advance(1)
        else:
            with intra_op_threads(1), ThreadPoolExecutor(workers) as pool:
                futures = [pool.submit(one, k) for k in range(K)]
                try:
                    for f in as_completed(futures):
                        f.result()
                        bar.advance(1)
                finally:  # an error or Ctrl-C: the snapshots not yet started are dropped
                    for f in futures:
                        f.cancel()
    return out


VALIDATIONS = 100  # the fit validates every epochs // VALIDATIONS steps (the budget's cost model counts them)
VALIDATION_ROWS = 50_000  # on at most this many held-out points


def _gathered_targets(targets_of, K: int, world: int, rank: int, device: str) -> np.ndarray:
    """Data-parallel: snapshots rank, rank + world, ... on this rank, then every rank's, gathered:
    the (K, n, m) targets of one process (each snapshot's arithmetic is the same)."""
    import torch.distributed as dist

    ks = list(range(rank, K, world))
    mine = targets_of(ks)
    per = -(-K // world)
    pad = torch.zeros((per, *mine.shape[1:]), dtype=torch.float32, device=device)
    pad[:len(ks)] = torch.as_tensor(mine, device=device)
    parts = [torch.empty_like(pad) for _ in range(world)]
    dist.all_gather(parts, pad)
    out = np.empty((K, *mine.shape[1:]), dtype=np.float32)
    for k in range(K):
        out[k] = parts[k % world][k // world].cpu().numpy()
    return out


def extra_queries(problem, particles: np.ndarray, M: int, seed: int) -> np.ndarray:
    """(K, M, d) float32: M points per snapshot where the KDE score is a target too, drawn from
    the noise distribution p_n (uniform on the free set, or the Gaussian on R^d); with
    `noise: forward` (no p_n), resampled from all snapshots' particles. Seeded by train.seed."""
    K, N, d = particles.shape
    gen = _generator(seed, 3)
    noise = _noise(problem, _geometry(problem))
    if noise is not None:
        q = noise.sample(K * M, gen, dtype=torch.float64).numpy()
    else:
        idx = torch.randint(K * N, (K * M,), generator=gen).numpy()
        q = particles.reshape(K * N, d)[idx]
    return q.reshape(K, M, d).astype(np.float32)


EXTRA_QUANTILE = 0.99


def _bounded_extra(targets: np.ndarray, n_fit: int, scale: np.ndarray) -> np.ndarray:
    """The extra queries' targets, each no longer (in the per-snapshot scale) than the
    EXTRA_QUANTILE of the particles' own: far from every forward particle a KDE's score grows
    as the distance over h^2, not over the cloud's variance, which at small forward times is
    tens of times the marginal's score there (docs/theory.md#algorithm-2-score-regression)."""
    norm = np.linalg.norm(targets / scale[:, None, :], axis=2)  # (K, n)
    cap = np.quantile(norm[:, :n_fit], EXTRA_QUANTILE, axis=1)  # (K,)
    over = np.maximum(norm[:, n_fit:] / np.maximum(cap[:, None], 1e-30), 1.0)
    out = targets.copy()
    out[:, n_fit:] /= over[:, :, None]
    return out


def train_score(problem, system, forward, out: Path, device: str, resume: Path | None,
                label: str = "train", keys: str = "train") -> dict:
    """Algorithm 2's artifact; the fit's quality in meta["fit"], a warning on stderr when it is
    poor (docs/theory.md#is-the-score-fit-good). label: what the warning names; keys: the block
    whose options it names (`train.score` for a kl warm start, whose `train.epochs` is the
    fine-tune's too). On a CPU the targets run one snapshot per core and the fit on the count
    `compute_threads` measures (both `--threads` when given)."""
    with compute_threads(device) as threads:
        meta = _train_score(problem, system, forward, out, device, resume, label, threads["workers"], keys)
    meta["timing"]["threads"] = threads
    return meta


def _train_score(problem, system, forward, out: Path, device: str, resume: Path | None, label: str,
                 workers: int, keys: str = "train") -> dict:
    opts = problem.train
    times = np.asarray(forward.times, dtype=np.float64)
    K, N, d = np.shape(forward.particles)
    n_fit = min(opts.fit_particles or N, N)  # the training inputs; the KDE uses all N
    # a private copy of those (the forward artifact is memory-mapped)
    parts = np.array(forward.particles[:, :n_fit])
    m = system.m
    M = int(opts.extra_queries)
    periodic = problem.periods
    cached = Path(resume) / TARGETS if resume is not None else None
    t0 = time.perf_counter()
    if cached is not None and cached.exists():
        targets = np.load(cached, allow_pickle=False)
        if targets.shape != (K, n_fit + M, m):
            targets = None
    else:
        targets = None
    queries = extra_queries(problem, parts, M, opts.seed) if M else None
    groups = kde_groups(problem, forward)
    world, rank = distributed_world()
    if targets is None:
        def targets_of(ks):
            return score_targets(system, times[ks], np.asarray(forward.particles)[ks], fit=n_fit,
                                 bandwidth=opts.bandwidth, periodic=periodic,
                                 memory_mb=opts.kde_memory_mb, device=device, deconvolve=True,
                                 queries=None if queries is None else queries[ks],
                                 bandwidth_scale=opts.bandwidth_scale, workers=workers,
                                 walls=_kde_walls(problem), groups=groups)

        targets = targets_of(slice(None)) if world == 1 else _gathered_targets(targets_of, K, world, rank, device)
    save_npy(out / TARGETS, targets)
    N = n_fit
    if M:
        parts = np.concatenate([parts, queries], axis=1)  # the training inputs: particles, then extra
        N = N + M
    targets_s = time.perf_counter() - t0

    # per-snapshot, per-output RMS: every time gets equal weight in the loss, so the small
    # forward times, where the score is large and changes fast, are not drowned out (or vice versa)
    scale = np.sqrt(np.mean(targets[:, :n_fit].astype(np.float64) ** 2, axis=1))  # (K, m)
    skipped = first_snapshot(problem, times)  # a Dirac target's tau = 0 snapshot: not fitted, nor in the floor
    floor = 1e-3 * max(float(scale[skipped:].max()), 1e-12)
    scale = np.maximum(scale, floor)
    if M:
        targets = _bounded_extra(targets, n_fit, scale)

    gen = _generator(opts.seed, 1)
    n_all = K * N
    perm = torch.randperm(n_all, generator=gen)
    if skipped:  # rows are snapshot-major: snapshot 0's are the first N
        perm = perm[perm >= N]
    n_val = int(round(opts.val_fraction * len(perm)))
    val_idx, train_idx = perm[:n_val], perm[n_val:]
    X = torch.as_tensor(parts.reshape(n_all, d), dtype=torch.float32, device=device)
    Tm = torch.as_tensor(np.repeat(times, N), dtype=torch.float32, device=device)
    Y = torch.as_tensor((targets / scale[:, None, :]).reshape(n_all, m), dtype=torch.float32, device=device)
    train_idx = train_idx.to(device)
    val_idx = val_idx[:VALIDATION_ROWS].to(device)  # the reported held-out loss needs no more

    cfg = _net_config(problem, opts, m, float(times[-1]) if times[-1] > 0 else 1.0, parts)
    net = MLP(cfg, seed=opts.seed).to(device)
    bs = min(opts.batch_size, len(train_idx))

    # data-parallel: what this rank computed (its snapshots of targets, its share of a minibatch)
    shared = {"ranks": world, "snapshots": len(range(rank, K, world))}

    def step(epoch: int) -> float:
        g = _generator(opts.seed, 2, epoch)
        b = train_idx[torch.randint(len(train_idx), (bs,), generator=g).to(device)]
        if world > 1:  # this rank's share of the same global minibatch: its part of the mean, summed by the loop
            b = b[rank::world]
            shared["batch"] = int(b.numel())
        sq = (net(Tm[b], X[b]) - Y[b]).square().sum(-1)
        loss = sq.mean() if world == 1 else sq.sum() / bs
        loss.backward()
        return float(loss.detach())

    def validate() -> float:
        idx = val_idx if len(val_idx) else train_idx[:VALIDATION_ROWS]
        return float((net(Tm[idx], X[idx]) - Y[idx]).square().sum(-1).mean())

    eval_every = max(1, opts.epochs // VALIDATIONS)
    t1 = time.perf_counter()
    state, best, complete = fit(net, step, validate, opts, out, eval_every=eval_every,
                                label="train: score network", resume=resume)
    fit_s = time.perf_counter() - t1
    net.load_state_dict(best)
    save_torch(best, out / WEIGHTS)

    # held-out relative error in the targets' own units: |s_theta - s| / |s| over the held-out set
    idx = val_idx if len(val_idx) else train_idx[:VALIDATION_ROWS]
    with torch.no_grad():
        sc = torch.as_tensor(scale, dtype=torch.float32, device=device)
        k_of = (idx // N)
        pred = net(Tm[idx], X[idx]) * sc[k_of]
        true = Y[idx] * sc[k_of]
        rel = float((pred - true).norm() / true.norm().clamp_min(1e-30))
        rel_norm = float((net(Tm[idx], X[idx]) - Y[idx]).norm() / Y[idx].norm().clamp_min(1e-30))
    t2 = time.perf_counter()
    noise = normalised_noise(system, np.asarray(forward.particles), queries, N, n_fit, scale, opts, periodic, device,
                             modes=groups)
    quality = measure_score_fit(lambda i: net(Tm[i], X[i]), Y, times, N, val_idx, train_idx, noise)
    quality["elapsed_s"] = time.perf_counter() - t2
    warning = score_fit_warning(quality, asdict(opts), label, keys)
    if warning:
        log(warning)
    return {
        "net": cfg.to_json(),
        "weights": WEIGHTS,
        "targets": TARGETS,
        "time_map": {"network_time": "forward", "horizon": float(problem.horizon),
                     "controller": "pi(t, x) = sigma(T - t) * net(T - t, x) - grad_c log p_n(x)"},
        "target_scale": {"times": times.tolist(), "scale": scale.tolist()},
        "first_snapshot": skipped,  # the snapshots before it are not fitted (`first_snapshot`)
        "noise_score": _subtracts_noise_score(problem),
        "history": state.history, "best_epoch": state.best_epoch, "epochs_run": state.epoch,
        "validation": {"relative_error": rel, "relative_error_normalised": rel_norm,
                       "points": int(len(idx)), "val_loss": state.best},
        "fit": quality,
        "warnings": [warning] if warning else [],
        "timing": {"targets_s": targets_s, "fit_s": fit_s, "eval_s": state.eval_s, "step_marks": state.step_marks},
        "data": {"snapshots": K, "particles": N - M, "extra_queries": M, "samples": n_all},
        **({"data_parallel": shared} if world > 1 else {}),
        "_complete": complete,
    }
