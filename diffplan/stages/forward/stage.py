"""Stage `forward`: the forward SDE that carries p_target to the noise, recorded as marginals p^f_t.

Processes (docs/theory.md#the-forward-processes):
  isotropic  Algorithm 1:  dX = grad log p_n(X) dt + sqrt(2) dW                       (reflected)
  system     Algorithm 2:  dX = [-g0 + sum_i v_i g_i + sum_i (Dg_i) g_i] dt + sqrt(2) sum_i g_i dW_i,
             v_i = div g_i + Y_i log p_n: the Ito form of the Stratonovich SDE   (reflected)
  lti        dX = -A X dt + sqrt(2) B dW, sampled exactly: X_{t+h} = e^{-Ah} X_t + N(0, Sigma_h)

Steps (`diffplan.solvers`): isotropic and system by Euler-Maruyama on the Ito form
(`solvers.sde`, weak order 1); lti by its exact transition law (`solvers.lti`).

The SDE drift and noise are assembled symbolically (sympy) into one increment
per state, b_j(x) dt + sqrt(2 dt) sum_i G_ji(x) w_i, its coefficients lambdified
to torch once: a step is a handful of column kernels, one `normal_` and the reflection.

Artifact: particles.npy (K, N, d) float32, its whole size reserved on disk
first and then written snapshot by snapshot (`fileio.NpyWriter`: plain writes,
no memory map, so a full disk is an error and not a SIGBUS); times.npy (K,).
The meta holds the times, the SDE
in words, per-snapshot mean / covariance / explored fraction, for LTI the
closed-form law (`lti.LTIForwardLaw.to_json`), and whether p^f_T reached p_n
(`mixing.measure_mixing`; absent from older artifacts: unknown).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import sympy
import torch

from ...errors import NumericalError, StageError
from ...geometry.free_set import Geometry
from ...numerics.distributions.laws import target_distribution
from ...numerics.lti import LTIForwardLaw
from ...numerics.system import CompiledSystem, lambdify_torch  # the compiled system's function table (elementwise sign)
from ...pipeline.fileio import NpyWriter, save_npy
from ...problem.model import Problem
from ...progress import log, progress
from ...solvers.grids import dense_start_levels
from ...solvers.lti import lti_exact_step
from ...solvers.sde import euler_maruyama
from .mixing import measure_mixing, mixing_warning, target_noise_warning
from .processes import PROCESSES, resolve_process

__all__ = [
    "EXPLORED_CELLS", "EXPLORED_THRESHOLD", "MAX_DIRAC_COMPONENTS", "resolve_process", "ForwardSDE",
    "forward_sde", "snapshot_steps", "run_forward", "ForwardData", "load_forward", "ESCAPE_NORM", "drift_escape_time",
]

EXPLORED_CELLS = 20  # per plot axis
EXPLORED_THRESHOLD = 0.1  # a cell is occupied with >= 10% of a uniform spread's count (and >= 1)
MAX_DIRAC_COMPONENTS = 4096  # a samples target becomes an exact Dirac mixture up to this size


# ------------------------------------------------------------------------ the SDE
@dataclass(eq=False)
class ForwardSDE:
    """dX = drift(X) dt + sqrt(2) diffusion(X) dW (Ito), drift (d,) and diffusion (d, m) symbolic."""

    process: str
    states: tuple[sympy.Symbol, ...]
    drift: sympy.Matrix
    diffusion: sympy.Matrix
    description: str
    # G(x) (B, d, m): reflect along the noise's conormal G G^T n (geometry.reflect.mirror); None: mirror
    conormal: Callable | None = None

    def __post_init__(self):
        self.d, self.m = self.diffusion.shape
        self._build_plan()

    def _build_plan(self) -> None:
        """`plan` for `solvers.sde.euler_maruyama_step`: per state j, its drift and noise
        coefficients (None: zero, ("const", value) or ("var", k): the k-th of `coefficients`,
        the outputs of one lambdified (cse) function)."""
        exprs: list = []

        def slot(e):
            e = sympy.sympify(e)
            if e == 0:
                return None
            if not e.free_symbols:
                return ("const", float(e))
            exprs.append(e.evalf())
            return ("var", len(exprs) - 1)

        plan = []
        for j in range(self.d):
            b = slot(self.drift[j])
            gs = [(i, slot(self.diffusion[j, i])) for i in range(self.m)]
            plan.append((b, [(i, s) for i, s in gs if s is not None]))
        self.plan = plan
        self._coef_fn = (lambdify_torch(list(self.states), exprs, cse=True)
                         if exprs else None)

    def coefficients(self, rows: Sequence[torch.Tensor]) -> tuple:
        """The "var" coefficients at the state rows (d of them, (B,) each)."""
        return self._coef_fn(*rows) if self._coef_fn is not None else ()


class _Conormal:
    """G(x) for the conormal reflection: G(x (B, d)) -> (B, d, m), and columns(p (d, r)) -> (d, m, r)."""

    def __init__(self, system, states):
        self._inputs = system.inputs
        G = system.G
        self.d, self.m = G.shape
        flat = [sympy.sympify(G[j, i]).evalf() for j in range(self.d) for i in range(self.m)]
        self._fn = lambdify_torch(list(states), flat)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self._inputs(x)

    def columns(self, p: torch.Tensor) -> torch.Tensor:
        out = torch.empty(self.d, self.m, p.shape[1], dtype=p.dtype, device=p.device)
        for k, v in enumerate(self._fn(*p.unbind(0))):
            out[k // self.m, k % self.m] = v  # tensors and python numbers both broadcast
        return out


def forward_sde(problem: Problem, system, process: str | None = None, *, correction: bool = True,
                shaping: bool = True, conormal: bool = True) -> ForwardSDE:
    """The forward SDE of `process` (default resolve_process). correction / shaping / conormal
    False drop the Stratonovich correction sum_i (Dg_i) g_i / the noise-shaping drift
    sum_i v_i g_i / the conormal reflection of the system process (tests only)."""
    process = process or resolve_process(problem)
    x = system.x
    d = problem.d
    gradlog = problem.noise.symbolic_score(x)
    refl = "reflected at the domain boundary and obstacles; " if (problem.domain.bounded or problem.obstacles) else ""
    per = "periodic coordinates wrapped; " if problem.domain.periodic else ""
    if process == "isotropic":
        drift = gradlog if shaping else sympy.zeros(d, 1)
        text = (f"isotropic (Algorithm 1): dX = grad log p_n(X) dt + sqrt(2) dW, {refl}{per}"
                f"p_n = {problem.noise.kind}; Euler-Maruyama")
        return ForwardSDE(process, x, drift, sympy.eye(d), text)
    if process == "system":
        drift = sympy.zeros(d, 1)
        if not system.is_driftless:
            drift -= system.g0
        if shaping:
            for gi, div in zip(system.g, system.divergences):
                v = div + (gi.T * gradlog)[0, 0]
                drift += v * gi
        if correction:
            drift += system.correction
        drift = sympy.Matrix([sympy.simplify(e) for e in drift])
        text = ("system (Algorithm 2): dX = [-g0 + sum_i v_i g_i + sum_i (Dg_i) g_i] dt + sqrt(2) sum_i g_i dW_i, "
                f"v_i = div g_i + Y_i log p_n (Ito form of the Stratonovich SDE), {refl}{per}"
                f"p_n = {problem.noise.kind}; Euler-Maruyama")
        return ForwardSDE(process, x, drift, system.G, text,
                          _Conormal(system, x) if conormal else None)
    if process == "lti":
        A, B = np.array(problem.dynamics.A, dtype=float), np.array(problem.dynamics.B, dtype=float)
        drift = -sympy.Matrix(A.tolist()) * sympy.Matrix(x)
        text = ("lti (closed form): dX = -A X dt + sqrt(2) B dW, sampled exactly: "
                "X_{t+h} = e^{-Ah} X_t + N(0, Sigma_h), Sigma_h = 2 int_0^h e^{-As} B B^T e^{-A^T s} ds")
        return ForwardSDE(process, x, drift, sympy.Matrix(B.tolist()), text)
    raise StageError(f"forward.process: unknown process {process!r}; expected one of {', '.join(PROCESSES)}")


# --------------------------------------------------------------------- the stage
def snapshot_steps(problem: Problem) -> tuple[int, float, np.ndarray]:
    """(steps, dt on the grid, snapshot step indices): steps = round(T/dt) * forward.substeps, K
    indices spread over them, evenly (`forward.spacing: uniform`) or refined towards t = 0
    (`dense_start`, `dense_start_levels`, on the dt grid; `fine_start`, on the substeps)."""
    T, K = problem.horizon, problem.forward.snapshots
    sub = problem.forward.substeps
    base = max(1, int(round(T / problem.dt)))
    steps = base * sub
    if K > steps + 1:
        raise StageError(f"forward.snapshots = {K} needs at least {K - 1} steps, but horizon / dt "
                         f"* forward.substeps gives {steps}; lower forward.snapshots, or raise forward.substeps")
    # on the dt grid, which Algorithm 1's rollout compares against, whenever K fits on it; fine_start:
    # on the SDE's own steps, so the first snapshot after t = 0 is one substep away
    fine = problem.forward.spacing == "fine_start"
    unit, n = (sub, base) if K <= base + 1 and not fine else (1, steps)
    if problem.forward.spacing in ("dense_start", "fine_start"):
        idx = unit * _distinct(dense_start_levels(n, K))
    else:
        idx = unit * np.floor(np.linspace(0, n, K) + 0.5).astype(int)
    return steps, T / steps, idx


def _distinct(levels: np.ndarray) -> np.ndarray:
    """Round to integers, then make them strictly increasing, first and last kept (needs
    len(levels) <= round(levels[-1]) + 1, which `snapshot_steps` checks)."""
    idx = np.floor(levels + 0.5).astype(int)
    for k in range(1, len(idx)):
        idx[k] = max(idx[k], idx[k - 1] + 1)
    for k in range(len(idx) - 2, -1, -1):
        idx[k] = min(idx[k], idx[k + 1] - 1)
    return idx


ESCAPE_NORM = 1e8  # a state this large (or not finite) under the drift alone has escaped


def drift_escape_time(system: CompiledSystem, x0: np.ndarray, span: float, h: float,
                      centre: np.ndarray | None = None) -> float | None:
    """The first time within `span` at which the flow xdot = -g0(x) of the forward process's drift
    alone (no noise, no shaping) carries one of the states x0 (n, d) to infinity (non-finite or
    beyond ESCAPE_NORM), by RK4 at steps h and h / 8 in float64; None when either step keeps them
    all finite (then the divergence is the SDE's steps, not the drift), or when -g0 points inwards
    (towards `centre`, the other particles' mean) at most of x0: a stiff drift that pulls states in
    also blows up an explicit step, and that is not an escape. The later of the two times."""
    if len(x0) == 0 or span <= 0:
        return None
    x = torch.as_tensor(np.asarray(x0, dtype=np.float64))
    with np.errstate(all="ignore"):
        out = -system.drift(x).numpy()
        c = np.zeros(x.shape[1]) if centre is None or not np.isfinite(centre).all() else centre
        radial = np.einsum("nd,nd->n", np.asarray(x0, dtype=np.float64) - c, out)
    if not (np.nan_to_num(radial, nan=-1.0) > 0).mean() > 0.5:
        return None
    def f(y):
        return -system.drift(y)

    found = []
    for step in (h, h / 8):
        x = torch.as_tensor(np.asarray(x0, dtype=np.float64))
        n = int(np.ceil(span / step))
        hit = None
        with torch.no_grad(), np.errstate(all="ignore"):
            for i in range(n):
                k1 = f(x)
                k2 = f(x + 0.5 * step * k1)
                k3 = f(x + 0.5 * step * k2)
                k4 = f(x + step * k3)
                x = x + step / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                if not bool(torch.isfinite(x).all()) or float(x.abs().max()) > ESCAPE_NORM:
                    hit = (i + 1) * step
                    break
        if hit is None:
            return None
        found.append(hit)
    return max(found)


def _divergence_message(problem: Problem, opts, bad: int, N: int, t: float, t_prev: float,
                        escape: float | None) -> str:
    head = f"forward: {bad} of {N} particles are not finite at t = {t:.4g}: "
    if escape is None:
        return head + (f"the forward SDE diverged; try a smaller dt or more forward.substeps "
                       f"(now {opts.substeps})")
    suggest = float(f"{0.5 * t_prev:.2g}")
    if problem.noise.has_density:
        tail = ("with `noise: forward` the reverse would start from the forward law at T, which need not "
                "have reached p_n")
    else:
        tail = ("with `noise: forward` the reverse starts from the forward law at T, which need not have "
                "reached a stationary law")
    return head + (f"the forward process runs the system's drift backwards (-g0), and that flow alone, "
                   f"without the noise, carries them from where they were at t = {t_prev:.4g} to "
                   f"infinity within {escape:.2g} (a finite escape time; a step 8 times finer gives the "
                   f"same): the forward law has no limit, and smaller steps will not help. Use a "
                   f"horizon of about {suggest:g} or less (half the last time at which every particle "
                   f"was finite; {tail}), or a domain whose walls the inputs cross "
                   f"(docs/theory.md#the-forward-processes)")


def run_forward(problem: Problem, system: CompiledSystem, out: Path, *, device: str = "cpu",
                dtype: torch.dtype = torch.float32) -> dict[str, Any]:
    """Stage `forward`: simulate the forward diffusion from p_target (docs/theory.md#the-forward-processes).

    Args:
        problem: the problem (options from `problem.forward`).
        system: its compiled system.
        out: the empty folder the artifact is written into (particles.npy, times.npy).
        device: the torch device.
        dtype: the simulation's float type (the particles are stored as float32).

    Returns:
        The JSON-able meta (process, times, statistics, wall time).

    Raises:
        NumericalError: the simulation produced non-finite values.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    process = resolve_process(problem)
    geo = Geometry.from_problem(problem)
    if process == "lti":
        if not problem.dynamics.is_lti:
            raise StageError("forward.process lti needs an LTI system")
        if problem.domain.bounded or problem.obstacles:
            raise StageError("the closed-form LTI forward law holds on R^d only, but this problem has a "
                             "bounded domain or obstacles; use domain: {unbounded: true}, or "
                             "forward.process: system with train.algorithm: score")
    opts = problem.forward
    steps, dt, idx = snapshot_steps(problem)
    times = idx * dt
    N, d, K = opts.particles, problem.d, len(idx)
    # initial draws on the CPU (rejection sampling), the SDE's noise on the device
    gen_init = torch.Generator().manual_seed(opts.seed)
    gen = gen_init if torch.device(device).type == "cpu" else torch.Generator(device=device).manual_seed(opts.seed + 1)
    sde = forward_sde(problem, system, process)

    path = out / "particles.npy"
    writer = NpyWriter(path, (K, N, d), np.float32)  # reserves the file's size: a full disk fails here
    stats = _Stats(problem, geo)

    last: list[np.ndarray] = []  # the previous snapshot's particles, for the escape diagnosis

    def record(k: int, x: torch.Tensor) -> None:
        arr = x.detach().to("cpu", torch.float32).numpy()
        if not np.isfinite(arr).all():
            rows = ~np.isfinite(arr).all(1)
            bad = int(rows.sum())
            escape = None
            if last and not system.is_driftless:
                escape = drift_escape_time(system, last[0][rows], float(problem.horizon - times[k - 1]),
                                           float(dt / opts.substeps), centre=last[0][~rows].mean(0))
            raise NumericalError(_divergence_message(problem, opts, bad, N, float(times[k]),
                                                     float(times[k - 1]) if k else 0.0, escape))
        writer.write(k, arr)
        stats.add(k, arr)
        if not system.is_driftless:  # arr may share the simulation's memory, which the next steps change
            last[:] = [arr.copy()]

    tic = time.perf_counter()
    x = target_distribution(problem, geo).sample(N, gen_init, device="cpu", dtype=torch.float64)
    x = x.to(device=device, dtype=dtype)
    record(0, x)
    hits = 0
    law = None
    with progress(f"forward ({process})", total=steps if process != "lti" else K - 1) as bar:
        if process == "lti":
            law = _lti_law(problem)
            A, B = np.array(problem.dynamics.A, dtype=float), np.array(problem.dynamics.B, dtype=float)
            for k in range(1, K):
                lti_exact_step(A, B, x, float(times[k] - times[k - 1]), gen, batch=opts.batch)
                record(k, x)
                bar.advance(1)
        else:
            where = {int(s): k for k, s in enumerate(idx)}

            def on_step(j: int, xx: torch.Tensor) -> None:
                if j in where:
                    record(where[j], xx)
                bar.advance(1)

            x, hits = euler_maruyama(sde, x, steps, dt, gen, geometry=geo, batch=opts.batch, on_step=on_step)
    elapsed = time.perf_counter() - tic
    writer.close()
    save_npy(out / "times.npy", times.astype(np.float64))
    recorded = np.load(path, mmap_mode="r")
    mixing = measure_mixing(problem, geo, times, recorded.__getitem__)
    del recorded
    for warning in (target_noise_warning(mixing, problem.leg),
                    mixing_warning(mixing, problem.horizon, problem.leg, seconds=elapsed)):
        if warning:
            log(warning)
    meta: dict[str, Any] = {
        "process": process,
        "sde": sde.description,
        "drift": [str(e) for e in sde.drift],
        "diffusion": [[str(sde.diffusion[i, j]) for j in range(sde.diffusion.shape[1])]
                      for i in range(sde.diffusion.shape[0])],
        "times": times.tolist(),
        "snapshot_steps": idx.tolist(),
        "steps": steps, "dt": dt, "particles": N, "dim": d, "states": list(problem.states),
        "seed": opts.seed, "dtype": str(dtype).replace("torch.", ""), "device": str(device),
        "obstacle_hits": hits,
        "stats": stats.finish(path),
        "elapsed_s": elapsed,
        "particle_steps_per_s": N * (steps if process != "lti" else K - 1) / max(elapsed, 1e-9),
        "lti": law.to_json() if law is not None else None,
        "mixing": mixing,
        "warnings": [warning] if warning else [],
    }
    return meta


def _lti_law(problem: Problem) -> LTIForwardLaw | None:
    """The closed-form law when p_target is a Gaussian mixture (or a small sample set, as Diracs)."""
    mixture = problem.target.lti_components(MAX_DIRAC_COMPONENTS)
    return LTIForwardLaw(problem.dynamics.A, problem.dynamics.B, *mixture) if mixture is not None else None


class _Stats:
    """Per-snapshot mean, covariance and explored fraction (float64)."""

    def __init__(self, problem: Problem, geo: Geometry):
        names = problem.plot_coords()
        self.dims = [problem.state_index(s) for s in names]
        self.names = list(names)
        self.problem, self.geo = problem, geo
        self.mean: dict[int, list] = {}
        self.cov: dict[int, list] = {}
        self.explored: dict[int, float] = {}
        self.box = None
        if problem.domain.bounded:
            self.box = (np.array(problem.domain.lower)[self.dims], np.array(problem.domain.upper)[self.dims])
            self.free = self._free_cells()

    def _free_cells(self) -> np.ndarray:
        """Cells whose centre is outside every obstacle that lives in the plot coordinates."""
        lo, hi = self.box
        c = [lo[i] + (np.arange(EXPLORED_CELLS) + 0.5) * (hi[i] - lo[i]) / EXPLORED_CELLS for i in range(len(lo))]
        grid = np.stack(np.meshgrid(*c, indexing="ij"), -1).reshape(-1, len(lo))
        free = np.ones(len(grid), dtype=bool)
        obs = [ob for ob in self.problem.obstacles if set(ob.dims) <= set(self.dims)]
        if obs:
            full = np.zeros((len(grid), self.problem.d))
            full[:, self.dims] = grid
            sub = Geometry(self.problem.d, None, None, (), obs)
            free = ~sub.in_obstacle(torch.as_tensor(full)).numpy()
        return free.reshape((EXPLORED_CELLS,) * len(lo))

    def _explored(self, pts: np.ndarray, box, free) -> float:
        lo, hi = box
        ij = np.floor((pts - lo) / (hi - lo) * EXPLORED_CELLS).astype(np.int64)
        ok = np.all((ij >= 0) & (ij < EXPLORED_CELLS), 1)
        flat = np.ravel_multi_index(tuple(ij[ok].T), free.shape)
        counts = np.bincount(flat, minlength=free.size).reshape(free.shape)
        need = max(1.0, EXPLORED_THRESHOLD * len(pts) / max(int(free.sum()), 1))
        return float(((counts >= need) & free).sum() / max(int(free.sum()), 1))

    def add(self, k: int, arr: np.ndarray) -> None:
        x = arr.astype(np.float64)
        mu = x.mean(0)
        xc = x - mu
        self.mean[k] = mu.tolist()
        self.cov[k] = (xc.T @ xc / max(len(x) - 1, 1)).tolist()
        if self.box is not None and self.dims:
            self.explored[k] = self._explored(x[:, self.dims], self.box, self.free)

    def finish(self, path: Path) -> dict[str, Any]:
        K = len(self.mean)
        grid = "domain box" if self.box is not None else "union of the 0.5-99.5% ranges at t = 0 and t = T"
        if self.box is None and self.dims:
            mm = np.load(path, mmap_mode="r")
            q = [np.quantile(np.asarray(mm[k][:, self.dims], dtype=np.float64), [0.005, 0.995], axis=0)
                 for k in (0, K - 1)]
            lo, hi = np.minimum(q[0][0], q[1][0]), np.maximum(q[0][1], q[1][1])
            hi = np.where(hi > lo, hi, lo + 1.0)
            free = np.ones((EXPLORED_CELLS,) * len(self.dims), dtype=bool)
            for k in range(K):
                self.explored[k] = self._explored(np.asarray(mm[k][:, self.dims], dtype=np.float64), (lo, hi), free)
            self.box = (lo, hi)
            del mm
        return {
            "mean": [self.mean[k] for k in range(K)],
            "cov": [self.cov[k] for k in range(K)],
            "explored": [self.explored.get(k) for k in range(K)],
            "explored_definition": (f"fraction of the free cells of a {EXPLORED_CELLS}-per-axis grid over "
                                    f"({', '.join(self.names)}) on the {grid} holding at least "
                                    f"{EXPLORED_THRESHOLD:.0%} of the count a uniform spread would put there "
                                    "(and at least one particle)"),
            "explored_box": [np.asarray(self.box[0]).tolist(), np.asarray(self.box[1]).tolist()] if self.dims else None,
        }


# -------------------------------------------------------------------- the artifact
@dataclass(frozen=True, eq=False)
class ForwardData:
    """The forward artifact, loaded: the recorded marginals p^f_{t_k} as particle clouds."""

    times: np.ndarray  # (K,)
    particles: np.ndarray  # (K, N, d) float32, memory-mapped
    process: str
    meta: dict[str, Any]

    @property
    def horizon(self) -> float:
        return float(self.times[-1])

    def lti_law(self) -> LTIForwardLaw:
        """The closed-form p^f_t of an LTI forward stage."""
        if self.process != "lti" or not self.meta.get("lti"):
            raise StageError("this forward artifact has no closed-form law: it needs an LTI system with "
                             f"process lti and a Gaussian-mixture target (process: {self.process})")
        return LTIForwardLaw.from_json(self.meta["lti"])

    def snapshot(self, k: int, *, device="cpu", dtype=torch.float32) -> torch.Tensor:
        return torch.as_tensor(np.array(self.particles[k]), dtype=dtype, device=device)


def load_forward(dir: Path, meta: dict[str, Any]) -> ForwardData:
    """The forward artifact in `dir` (its manifest's `meta`), memory-mapped.

    Args:
        dir: the artifact folder.
        meta: its meta, as `run_forward` returned it.

    Returns:
        `ForwardData`: times (K,), particles (K, N, d) float32, the process, the meta.

    Raises:
        StageError: a file is missing, unreadable or of the wrong shape.
    """
    dir = Path(dir)
    try:
        times = np.load(dir / "times.npy", allow_pickle=False)
        particles = np.load(dir / "particles.npy", mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as e:
        raise StageError(f"forward artifact {dir} is unreadable ({e}); run `forward` again") from e
    K = len(meta.get("times", times))
    if particles.ndim != 3 or particles.shape[0] != K or times.shape != (K,) or particles.dtype != np.float32:
        raise StageError(f"forward artifact {dir}: particles {particles.shape} {particles.dtype} and times "
                         f"{times.shape} do not match the manifest ({K} snapshots); run `forward` again")
    return ForwardData(times, particles, meta.get("process", "?"), meta)
