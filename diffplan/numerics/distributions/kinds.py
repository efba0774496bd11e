"""The target and noise kinds: each spec class owns its whole contract.

    kind, body = builder.one_of(node, "target", tuple(TARGETS))
    target = TARGETS[kind].read(builder, body, "target." + kind, obstacles)  # its YAML block
    target.law(support)                # its `laws.Distribution` (torch is imported then)
    target.smoothness(domain)          # check: (smooth on the closed domain?, in words)
    target.lti_components(n_max)       # forward: the closed-form LTI law's mixture, or None
    target.target_set(x, member, r)    # metrics: the fraction of a cloud in the target set
    target.describe(fmt, vec), target.outline()   # report: words, and what to draw
    target.init_value(states)          # `diffplan init`: the YAML value that reads back to it

`builder` is the loader's `problem.sections.ProblemReader` (its `mapping`, `mean`, `cov`, `join`, ... give every
error its place). A spec is a frozen dataclass whose fields (with `kind` last)
are what `Problem.fingerprint` canonicalises for cache keys. The spec classes
live here, not in problem/model.py, so that a kind's data and behaviour are one
class; this module imports nothing of diffplan.problem (model.py imports it)
and no torch (docs/theory.md#notation).
"""
from __future__ import annotations

import hashlib
import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Union

import numpy as np
import sympy

from ...errors import StageError

__all__ = [
    "Membership", "GaussianTarget", "MixtureTarget", "UniformTarget", "SamplesTarget", "Target", "TARGETS",
    "UniformNoise", "GaussianNoise", "ForwardNoise", "Noise", "NOISES", "default_noise",
]

# (mean, cov) -> (inside the component's set (N,) bool, distance to its mean (N,)): metrics' test
Membership = Callable[[Any, Any], tuple[np.ndarray, np.ndarray]]


def _cov_init(cov) -> Any:
    """A covariance as `diffplan init` writes it: a number, a diagonal, or the full matrix."""
    c = np.array(cov)
    if np.allclose(c, np.diag(np.diag(c))):
        diag = np.diag(c)
        return float(diag[0]) if np.all(diag == diag[0]) else [float(v) for v in diag]
    return [[float(v) for v in row] for row in c]


def _singular(cov) -> bool:
    """A covariance with a zero (or negative round-off) eigenvalue: no density."""
    return bool(np.linalg.eigvalsh(np.array(cov, dtype=float)).min() <= 0)


def _widened(cov, sigma: float) -> tuple[tuple[float, ...], ...]:
    """cov + sigma^2 I: a degenerate component smoothed into a density."""
    c = np.array(cov, dtype=float) + float(sigma) ** 2 * np.eye(len(cov))
    return tuple(tuple(float(v) for v in row) for row in c)


def _describe_cov(cov, fmt: Callable) -> str:
    c = np.array(cov)
    return (f"covariance diag {fmt(list(np.diag(c)))}" if np.count_nonzero(c - np.diag(np.diag(c))) == 0
            else "covariance [" + "; ".join(fmt(row) for row in c.tolist()) + "]")


# ---------------------------------------------------------------------- targets
class _TargetKind:
    """What every target kind answers; the defaults are those of a law without a closed form."""

    def cache_content(self) -> Any:
        """What cache keys see of the target: the spec itself."""
        return self

    def lti_components(self, max_diracs: int):
        """(weights, means, covs) of p_target as a Gaussian mixture for the LTI closed form, or None."""
        return None

    def outline(self) -> tuple[list, tuple | None]:
        """What the report draws: [(mean, cov)] components (a zero cov is a Dirac), a (lower, upper) box."""
        return [], None

    def separate_modes(self):
        """(weights, means, covs) of a mixture of two or more Gaussian components each with a
        density, whose points the metrics and the score targets' kernel count by component
        (docs/theory.md#kde-score-estimates), or None for any other law."""
        return None

    def atoms(self) -> tuple[tuple[float, ...], ...]:
        """The points where p_target has a Dirac (or degenerate: singular covariance) component."""
        return ()

    def spread(self) -> tuple[float, tuple[tuple[float, ...], ...]]:
        """(its smallest variance along any direction, the points it is centred on): a `start`'s
        first leg begins where the forward law has barely changed it (problem.sections)."""
        raise NotImplementedError

    def smoothed(self, sigma: float):
        """The law convolved with N(0, sigma^2 I) where it has no density (a `start`: its first leg's
        flow needs a score at s = 0; docs/theory.md#start-distributions); a law with a density as it is."""
        return self


@dataclass(frozen=True)
class GaussianTarget(_TargetKind):
    mean: tuple[float, ...]
    cov: tuple[tuple[float, ...], ...]  # full (d, d), symmetric PSD
    kind: str = "gaussian"

    @classmethod
    def read(cls, r, body, path: str, obstacles: Sequence) -> GaussianTarget:
        e = r.mapping(body, path, ("mean", "cov"), ("mean", "cov"))
        return cls(r.mean(e["mean"], r.join(path, "mean"), obstacles),
                   r.cov(e["cov"], r.join(path, "cov"), definite=False))

    def law(self, support):
        from .laws import GaussianMixture  # torch only once a law is built

        return GaussianMixture.gaussian(self.mean, self.cov, support, "target (gaussian)")

    def scale(self) -> float:
        return float(np.max(np.abs(self.mean)))

    def smoothness(self, domain) -> tuple[bool, str]:
        return True, "Gaussian"

    def lti_components(self, max_diracs: int):
        return [1.0], [self.mean], [self.cov]

    def atoms(self) -> tuple[tuple[float, ...], ...]:
        return (self.mean,) if _singular(self.cov) else ()

    def spread(self):
        return float(np.linalg.eigvalsh(np.array(self.cov)).min()), (self.mean,)

    def smoothed(self, sigma: float) -> GaussianTarget:
        return self if not _singular(self.cov) else GaussianTarget(self.mean, _widened(self.cov, sigma))

    def target_set(self, x, member: Membership, dirac_radius: float) -> dict[str, Any]:
        inside, _ = member(self.mean, self.cov)
        return {"in_target": float(inside.mean())}

    def describe(self, fmt: Callable, vec: Callable) -> str:
        return f"Gaussian, mean {vec(self.mean)}, {_describe_cov(self.cov, fmt)}"

    def outline(self):
        return [(self.mean, self.cov)], None

    def init_value(self, states) -> Any:
        return {"gaussian": {"mean": list(self.mean), "cov": _cov_init(self.cov)}}


@dataclass(frozen=True)
class MixtureTarget(_TargetKind):
    """sum_k weights[k] N(means[k], covs[k]); a zero covariance is a Dirac."""

    weights: tuple[float, ...]  # normalised to sum 1
    means: tuple[tuple[float, ...], ...]
    covs: tuple[tuple[tuple[float, ...], ...], ...]
    kind: str = "mixture"

    @classmethod
    def read(cls, r, body, path: str, obstacles: Sequence) -> MixtureTarget:
        items = r.seq(body, path, what="components {weight, mean, cov}")
        if not items:
            raise body.error(path, "expected at least one component")
        weights, means, covs = [], [], []
        for k, item in enumerate(items):
            q = f"{path}[{k}]"
            e = r.mapping(item, q, ("weight", "mean", "cov"), ("mean", "cov"))
            weights.append(r.number(e["weight"], r.join(q, "weight"), gt=0.0) if "weight" in e else 1.0)
            means.append(r.mean(e["mean"], r.join(q, "mean"), obstacles))
            covs.append(r.cov(e["cov"], r.join(q, "cov"), definite=False))
        total = sum(weights)
        return cls(tuple(w / total for w in weights), tuple(means), tuple(covs))

    def law(self, support):
        from .laws import GaussianMixture  # torch only once a law is built

        return GaussianMixture(self.weights, self.means, self.covs, support, "target (mixture)")

    def scale(self) -> float:
        return float(np.max(np.abs(np.array(self.means))))

    def smoothness(self, domain) -> tuple[bool, str]:
        dirac = [k for k, c in enumerate(self.covs) if _singular(c)]
        return not dirac, "Gaussian mixture" if not dirac else "mixture with Dirac (or degenerate) components"

    def lti_components(self, max_diracs: int):
        return self.weights, self.means, self.covs

    def atoms(self) -> tuple[tuple[float, ...], ...]:
        return tuple(m for m, c in zip(self.means, self.covs) if _singular(c))

    def spread(self):
        return min(float(np.linalg.eigvalsh(np.array(c)).min()) for c in self.covs), tuple(self.means)

    def smoothed(self, sigma: float) -> MixtureTarget:
        if not self.atoms():
            return self
        covs = tuple(_widened(c, sigma) if _singular(c) else c for c in self.covs)
        return MixtureTarget(self.weights, self.means, covs)

    def target_set(self, x, member: Membership, dirac_radius: float) -> dict[str, Any]:
        """Inside some component's set; with Diracs also the fraction on each and the median
        distance to the nearest."""
        ins, dists, diracs = [], [], []
        for mean, cov in zip(self.means, self.covs):
            inside, dist = member(mean, cov)
            ins.append(inside)
            dists.append(dist)
            diracs.append(not np.any(np.array(cov)))
        out: dict[str, Any] = {"in_target": float(np.any(ins, axis=0).mean())}
        if any(diracs):
            dd = np.array([d for d, is_d in zip(dists, diracs) if is_d])
            out["dirac_fraction"] = [float((d <= dirac_radius).mean()) for d in dd]
            out["dirac_weight"] = [float(w) for w, is_d in zip(self.weights, diracs) if is_d]
            out["dirac_distance_median"] = float(np.median(dd.min(0)))
        return out

    def describe(self, fmt: Callable, vec: Callable) -> str:
        parts = []
        for w, m, c in zip(self.weights, self.means, self.covs):
            kind = "Dirac at" if not np.any(np.array(c)) else "Gaussian at"
            parts.append(f"{fmt(float(w))} × {kind} {vec(m)}")
        return "mixture: " + " + ".join(parts)

    def outline(self):
        return list(zip(self.means, self.covs)), None

    def separate_modes(self):
        if len(self.means) < 2 or any(_singular(c) for c in self.covs):
            return None
        return self.weights, self.means, self.covs

    def init_value(self, states) -> Any:
        return {"mixture": [{"weight": w, "mean": list(m), "cov": _cov_init(c)}
                            for w, m, c in zip(self.weights, self.means, self.covs)]}


@dataclass(frozen=True)
class UniformTarget(_TargetKind):
    """Uniform on the box lower < x < upper (full d-vectors; unnamed coordinates span the domain)."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    kind: str = "uniform"

    @classmethod
    def read(cls, r, body, path: str, obstacles: Sequence) -> UniformTarget:
        e = r.mapping(body, path, ("box",), ("box",))
        bpath = r.join(path, "box")
        box = r.named(e["box"], bpath)
        lower, upper = [], []
        for i, s in enumerate(r.states):
            if i in box:
                n, q = box[i]
                lo, hi = r.interval(n, q)
                why = r.outside((lo, hi), (i, i))
                if why and i in r.domain.periodic:
                    dlo, dhi = r.domain.lower[i], r.domain.upper[i]
                    raise n.error(q, f"[{r.fmt(lo)}, {r.fmt(hi)}] reaches outside the domain: {why}; `{s}` "
                                     f"wraps, but a uniform interval must lie inside its window "
                                     f"[{r.fmt(dlo)}, {r.fmt(dhi)}]: to straddle the seam at {r.fmt(dlo)}, "
                                     f"shift the window in domain.box (for example {s}: "
                                     f"[{r.fmt(dlo - (dhi - dlo) / 2)}, {r.fmt(dhi - (dhi - dlo) / 2)}])")
                if why:
                    raise n.error(q, f"[{r.fmt(lo)}, {r.fmt(hi)}] reaches outside the domain: {why}")
            elif r.domain.bounded:
                lo, hi = r.domain.lower[i], r.domain.upper[i]
            else:
                raise e["box"].error(bpath, f"state `{s}` has no interval; on an unbounded domain "
                                            "a uniform target needs one for every state")
            lower.append(lo)
            upper.append(hi)
        return cls(tuple(lower), tuple(upper))

    def law(self, support):
        from .laws import UniformBox  # torch only once a law is built

        return UniformBox(self.lower, self.upper, support, "target (uniform)")

    def scale(self) -> float:
        return float(np.max(np.abs(np.concatenate([self.lower, self.upper]))))

    def smoothness(self, domain) -> tuple[bool, str]:
        whole = domain.bounded and np.allclose(self.lower, domain.lower) and np.allclose(self.upper, domain.upper)
        return bool(whole), "uniform on the domain" if whole else "uniform on a sub-box (discontinuous)"

    def spread(self):
        lo, hi = np.array(self.lower), np.array(self.upper)
        return float(((hi - lo) ** 2 / 12).min()), (tuple(float(v) for v in (lo + hi) / 2),)

    def target_set(self, x, member: Membership, dirac_radius: float) -> dict[str, Any]:
        lo, hi = np.array(self.lower), np.array(self.upper)
        return {"in_target": float(np.all((x >= lo) & (x <= hi), axis=1).mean())}

    def describe(self, fmt: Callable, vec: Callable) -> str:
        return f"uniform on the box {vec(self.lower)} to {vec(self.upper)}"

    def outline(self):
        return [], (self.lower, self.upper)

    def init_value(self, states) -> Any:
        return {"uniform": {"box": {s: [lo, hi] for s, lo, hi in zip(states, self.lower, self.upper)}}}


@dataclass(frozen=True, eq=False)
class SamplesTarget(_TargetKind):
    """An empirical law: the rows of an (n, d) `.npy` file, or of a `.csv` file (one state per
    column, an optional header row of the state names). With `jitter` > 0 (a smoothed `start`),
    each draw is a row plus N(0, jitter^2 I)."""

    path: str  # absolute path of the file
    sha256: str  # of the file's bytes; this is what cache keys use
    samples: np.ndarray = field(repr=False)  # (n, d) float64, read-only
    jitter: float = 0.0
    kind: str = "samples"

    @classmethod
    def read(cls, r, body, path: str, obstacles: Sequence) -> SamplesTarget:
        rel = r.string(body, path)
        file = (r.base_dir / rel).resolve()
        if file.suffix not in (".npy", ".csv"):
            raise body.error(path, f"expected a .npy or .csv file, got {rel!r}")
        try:
            raw = file.read_bytes()
        except OSError:
            raise body.error(path, f"cannot read {rel!r} (looked for {file})") from None
        if file.suffix == ".csv":
            try:
                arr = _read_csv(raw, r.states)
            except ValueError as exc:
                raise body.error(path, f"{rel!r}: {exc}") from None
        else:
            try:
                arr = np.load(io.BytesIO(raw), allow_pickle=False)
            except (ValueError, OSError) as exc:
                raise body.error(path, f"{rel!r} is not a readable .npy array: {exc}") from None
        d = len(r.states)
        if arr.ndim != 2 or arr.shape[1] != d or arr.shape[0] < 1:
            raise body.error(path, f"{rel!r} must hold an array of shape (n, {d}), "
                                   f"got {tuple(arr.shape)}")
        if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
            raise body.error(path, f"{rel!r} must hold real numbers, got dtype {arr.dtype}")
        arr = np.array(arr, dtype=np.float64)
        if not np.isfinite(arr).all():
            raise body.error(path, f"{rel!r} contains non-finite values")
        if r.domain.bounded:
            bad = ~((arr >= r.domain.lower) & (arr <= r.domain.upper)).all(axis=1)
            if bad.any():
                row = int(np.argmax(bad))
                raise body.error(path, f"{int(bad.sum())} of {arr.shape[0]} samples lie outside the "
                                       f"domain (first: row {row}: "
                                       f"{r.outside(arr[row], range(d))})")
        arr.setflags(write=False)
        return cls(str(file), hashlib.sha256(raw).hexdigest(), arr)

    def spread(self):
        return self.jitter ** 2, (tuple(float(v) for v in self.samples.mean(0)),)

    def smoothed(self, sigma: float) -> SamplesTarget:
        return SamplesTarget(self.path, self.sha256, self.samples, float(sigma))

    def cache_content(self) -> Any:
        """The file's hash, not its path: moving the file invalidates nothing."""
        return {"kind": self.kind, "sha256": self.sha256, **({"jitter": self.jitter} if self.jitter else {})}

    def law(self, support):
        from .laws import Empirical  # torch only once a law is built

        return Empirical(self.samples, support, f"target (samples {self.path})", jitter=self.jitter)

    def scale(self) -> float:
        return float(np.max(np.abs(self.samples)))

    def smoothness(self, domain) -> tuple[bool, str]:
        if self.jitter:
            return True, f"empirical samples smoothed by N(0, {self.jitter:g}^2 I)"
        return False, "empirical samples (no density)"

    def lti_components(self, max_diracs: int):
        """Up to max_diracs samples: an exact mixture of equal-weight Diracs."""
        n = len(self.samples)
        if n > max_diracs:
            return None
        d = self.samples.shape[1]
        return np.full(n, 1.0 / n), self.samples, np.tile(self.jitter ** 2 * np.eye(d), (n, 1, 1))

    def target_set(self, x, member: Membership, dirac_radius: float) -> dict[str, Any]:
        return {"in_target": None}

    def describe(self, fmt: Callable, vec: Callable) -> str:
        return f"samples from {self.path} (sha256 {self.sha256[:12]}…)"

    def init_value(self, states) -> Any:
        return {"samples": self.path}


def _read_csv(raw: bytes, states: Sequence[str]) -> np.ndarray:
    """The rows of a CSV file of states (parsed as numbers, never evaluated); a first row of the
    state names, in any order, is a header, and the columns are taken in the states' order."""
    import csv

    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8 text (byte {exc.start})") from None
    rows = [row for row in csv.reader(io.StringIO(text)) if row and any(c.strip() for c in row)]
    order = None
    if rows:
        head = [c.strip() for c in rows[0]]
        if sorted(head) == sorted(states) and len(set(head)) == len(head):
            order = [head.index(name) for name in states]
            rows = rows[1:]
        elif any(c in states for c in head) and not _numbers(head):
            unknown = [c for c in head if c not in states]
            missing = [c for c in states if c not in head]
            raise ValueError(f"the header {','.join(head)!r} does not name each state once: "
                             + "; ".join([*([f"not a state: {', '.join(unknown)}"] if unknown else []),
                                          *([f"missing: {', '.join(missing)}"] if missing else []),
                                          *(["a name twice"] if not unknown and not missing else [])])
                             + f" (the states: {', '.join(states)})")
    out = []
    for i, row in enumerate(rows, 1):
        if len(row) != len(states):
            raise ValueError(f"row {i} has {len(row)} columns; expected {len(states)} (the states "
                             f"{', '.join(states)})")
        try:
            out.append([float(c) for c in row])
        except ValueError:
            raise ValueError(f"row {i} is not numbers: {','.join(row)!r} (a header must name the states, "
                             f"{','.join(states)}, in any order)") from None
    arr = np.array(out, dtype=np.float64).reshape(len(out), len(states))
    return arr[:, order] if order is not None else arr


def _numbers(cells: Sequence[str]) -> bool:
    """Whether every cell parses as a number (a data row, not a header)."""
    try:
        [float(c) for c in cells]
    except ValueError:
        return False
    return True


Target = Union[GaussianTarget, MixtureTarget, UniformTarget, SamplesTarget]
# `target: {<kind>: ...}`, in the order the loader's messages list them
TARGETS: dict[str, type] = {c.kind: c for c in (GaussianTarget, MixtureTarget, UniformTarget, SamplesTarget)}


# ------------------------------------------------------------------------ noise
class _NoiseKind:
    """What every noise kind answers; the defaults are those of a chosen law p_n."""

    has_density = True  # p_n is a chosen law with a density (not `noise: forward`)
    score_vanishes = False  # grad log p_n is zero inside the domain: nothing to subtract
    bare_word = False  # may be written `noise: <kind>` without a body

    def symbolic_score(self, x: Sequence[sympy.Symbol]) -> sympy.Matrix:
        """grad log p_n (d, 1) in sympy, the forward processes' shaping drift."""
        return sympy.zeros(len(x), 1)


@dataclass(frozen=True)
class UniformNoise(_NoiseKind):
    """Uniform on the domain minus the obstacles (bounded domains only)."""

    kind: str = "uniform"
    score_vanishes = True
    bare_word = True

    @classmethod
    def read(cls, r, node, path: str, body) -> UniformNoise:
        if body is not None:
            r.mapping(body, r.join(path, cls.kind), ())
        if not r.domain.bounded:
            raise node.error(path, "uniform noise needs a bounded domain, and the domain is "
                                   "unbounded; use `noise: forward` or `noise: {gaussian: ...}`")
        return cls()

    def law(self, domain, support):
        from .laws import UniformBox  # torch only once a law is built

        if not domain.bounded:
            raise StageError("noise: uniform needs a bounded domain; use noise: gaussian or noise: forward")
        return UniformBox(domain.lower, domain.upper, support, "noise (uniform)")

    def smoothness(self) -> tuple[bool, str]:
        return True, "uniform"

    def describe(self, fmt: Callable, vec: Callable) -> str:
        return "uniform on the domain minus the obstacles"

    def init_value(self) -> Any:
        return {"uniform": {}}


@dataclass(frozen=True)
class GaussianNoise(_NoiseKind):
    mean: tuple[float, ...]
    cov: tuple[tuple[float, ...], ...]
    kind: str = "gaussian"

    @classmethod
    def read(cls, r, node, path: str, body) -> GaussianNoise:
        p = r.join(path, cls.kind)
        e = r.mapping(body, p, ("mean", "cov"), ("mean", "cov"))
        return cls(r.mean(e["mean"], r.join(p, "mean")), r.cov(e["cov"], r.join(p, "cov"), definite=True))

    def law(self, domain, support):
        from .laws import GaussianMixture  # torch only once a law is built

        return GaussianMixture.gaussian(self.mean, self.cov, support, "noise (gaussian)")

    def symbolic_score(self, x: Sequence[sympy.Symbol]) -> sympy.Matrix:
        """-P (x - mu), P the precision."""
        P = sympy.Matrix(np.linalg.inv(np.array(self.cov, dtype=float)).tolist())
        return -P * (sympy.Matrix(x) - sympy.Matrix(self.mean))

    def smoothness(self) -> tuple[bool, str]:
        return True, "Gaussian"

    def describe(self, fmt: Callable, vec: Callable) -> str:
        return f"Gaussian, mean {vec(self.mean)}"

    def init_value(self) -> Any:
        return {"gaussian": {"mean": list(self.mean), "cov": _cov_init(self.cov)}}


@dataclass(frozen=True)
class ForwardNoise(_NoiseKind):
    """The reverse starts from the forward process's own terminal particles."""

    kind: str = "forward"
    has_density = False
    bare_word = True

    @classmethod
    def read(cls, r, node, path: str, body) -> ForwardNoise:
        if body is not None:
            r.mapping(body, r.join(path, cls.kind), ())
        return cls()

    def law(self, domain, support):
        return None

    def smoothness(self) -> tuple[bool, str]:
        return False, "the forward terminal law (no chosen p_n)"

    def describe(self, fmt: Callable, vec: Callable) -> str:
        return "the forward process's own terminal law (noise: forward)"

    def init_value(self) -> Any:
        return self.kind


Noise = Union[UniformNoise, GaussianNoise, ForwardNoise]
# `noise: {<kind>: ...}`, in the order the loader's messages list them
NOISES: dict[str, type] = {c.kind: c for c in (UniformNoise, GaussianNoise, ForwardNoise)}


def default_noise(bounded: bool, driftless: bool) -> Noise:
    """p_n when `noise` is not given: uniform for a driftless system on a box, else forward."""
    return UniformNoise() if bounded and driftless else ForwardNoise()
