"""The MLP on (scaled state, time embedding) -> R^m used by Algorithms 1 and 2.

    cfg = NetConfig.for_problem(problem, out=m, hidden=(128, 128), activation="silu",
                                time_features=16, time_scale=T)
    net = MLP(cfg, seed=0)
    net(t, x)          # t: float or (B,) tensor, x: (B, d) -> (B, m)

Everything needed to rebuild the network (widths, state scaling, periodic
coordinates, time scale, output scaling) is in `NetConfig`, which is plain
JSON (`to_json` / `from_json`); the weights are a `state_dict` of tensors
only. Periodic coordinates enter as (sin, cos), so the net is periodic in them.

The first layer is split into a state part and a time part, so a rollout in
which every particle shares t pays for the time embedding once per step
(`time_bias`), not once per particle.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

__all__ = ["ACTIVATIONS", "NetConfig", "MLP"]

ACTIVATIONS = {"relu": nn.ReLU, "silu": nn.SiLU, "tanh": nn.Tanh, "gelu": nn.GELU}


@dataclass(frozen=True)
class NetConfig:
    d: int
    out: int
    hidden: tuple[int, ...]
    activation: str
    time_features: int
    time_scale: float                 # network time input is t / time_scale
    center: tuple[float, ...]         # state scaling: (x - center) / scale
    scale: tuple[float, ...]
    periodic: tuple[tuple[int, float], ...] = ()   # (dim, period): enters as sin/cos
    out_scale: tuple[float, ...] = field(default=())  # output multiplier (m,); () = ones

    def to_json(self) -> dict:
        return {k: (list(map(list, v)) if k == "periodic" else list(v) if isinstance(v, tuple) else v)
                for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, data: dict) -> "NetConfig":
        return cls(d=int(data["d"]), out=int(data["out"]), hidden=tuple(int(h) for h in data["hidden"]),
                   activation=str(data["activation"]), time_features=int(data["time_features"]),
                   time_scale=float(data["time_scale"]), center=tuple(map(float, data["center"])),
                   scale=tuple(map(float, data["scale"])),
                   periodic=tuple((int(i), float(p)) for i, p in data.get("periodic", ())),
                   out_scale=tuple(map(float, data.get("out_scale", ()))))

    @classmethod
    def for_problem(cls, problem, *, out: int, hidden, activation: str, time_features: int,
                    time_scale: float, particles=None, out_scale=()) -> "NetConfig":
        """State scaling from the domain box (or, for R^d, the particles' mean and spread)."""
        dom = problem.domain
        if dom.bounded:
            lo, hi = dom.lower, dom.upper
            center = tuple(0.5 * (a + b) for a, b in zip(lo, hi))
            scale = tuple(max(0.5 * (b - a), 1e-12) for a, b in zip(lo, hi))
            periodic = tuple((i, float(hi[i] - lo[i])) for i in dom.periodic)
        else:
            if particles is None:
                center, scale = (0.0,) * problem.d, (1.0,) * problem.d
            else:
                flat = torch.as_tensor(particles, dtype=torch.float64).reshape(-1, problem.d)
                center = tuple(float(v) for v in flat.mean(0))
                scale = tuple(float(v) for v in (2 * flat.std(0)).clamp_min(1e-6))
            periodic = ()
        return cls(d=problem.d, out=out, hidden=tuple(hidden), activation=activation,
                   time_features=time_features, time_scale=float(time_scale), center=center,
                   scale=scale, periodic=periodic, out_scale=tuple(out_scale))


class MLP(nn.Module):
    def __init__(self, cfg: NetConfig, seed: int = 0):
        super().__init__()
        if cfg.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {cfg.activation!r}: expected one of {sorted(ACTIVATIONS)}")
        self.cfg = cfg
        per = dict(cfg.periodic)
        self._lin_idx = [i for i in range(cfg.d) if i not in per]
        self._per_idx = sorted(per)
        # non-persistent: the state_dict holds weights only, the config rebuilds these
        self.register_buffer("center", torch.tensor([cfg.center[i] for i in self._lin_idx]), persistent=False)
        self.register_buffer("scale", torch.tensor([cfg.scale[i] for i in self._lin_idx]), persistent=False)
        self.register_buffer("omega", torch.tensor([2 * math.pi / per[i] for i in self._per_idx]),
                             persistent=False)
        n_freq = cfg.time_features // 2
        # geometric frequencies: t/T in [0, 1] resolved from a half period down to ~1/64
        freqs = math.pi * torch.logspace(0, 6, n_freq, base=2.0) if n_freq else torch.zeros(0)
        self.register_buffer("freqs", freqs, persistent=False)
        self.register_buffer("out_mult", torch.tensor(cfg.out_scale if cfg.out_scale else (1.0,) * cfg.out),
                             persistent=False)
        self._scaled_out = bool(cfg.out_scale) and any(v != 1.0 for v in cfg.out_scale)
        n_state = len(self._lin_idx) + 2 * len(self._per_idx)
        widths = list(cfg.hidden)
        self.state_in = nn.Linear(n_state, widths[0])
        self.time_in = nn.Linear(cfg.time_features, widths[0], bias=False)
        self.act = ACTIVATIONS[cfg.activation]()
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.head = nn.Linear(widths[-1], cfg.out)
        self._init(seed)

    def _init(self, seed: int) -> None:
        """Seeded PyTorch-default (Kaiming-uniform) initialisation; a small head."""
        gen = torch.Generator().manual_seed(int(seed))
        for lin in [self.state_in, self.time_in, *self.layers, self.head]:
            fan_in = lin.weight.shape[1]
            bound = 1.0 / math.sqrt(max(fan_in, 1))
            with torch.no_grad():
                lin.weight.uniform_(-bound, bound, generator=gen)
                if lin.bias is not None:
                    lin.bias.uniform_(-bound, bound, generator=gen)
        with torch.no_grad():
            self.head.weight.mul_(0.1)
            self.head.bias.zero_()

    def time_embedding(self, t: torch.Tensor) -> torch.Tensor:
        """(K,) times -> (K, time_features): [t/T, sin(f t/T), cos(f t/T)]."""
        s = (t / self.cfg.time_scale).unsqueeze(-1)
        ang = s * self.freqs
        parts = [torch.sin(ang), torch.cos(ang)]
        if self.cfg.time_features % 2:
            parts.insert(0, s)
        return torch.cat(parts, -1)

    def time_bias(self, t: torch.Tensor) -> torch.Tensor:
        """First-layer bias for times t (K,): (K, hidden[0]); one row per rollout step."""
        return self.time_in(self.time_embedding(t.to(self.freqs.dtype)))

    def state_features(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(self.center.dtype)
        feats = (x[:, self._lin_idx] - self.center) / self.scale
        if self._per_idx:
            ang = x[:, self._per_idx] * self.omega
            feats = torch.cat([feats, torch.sin(ang), torch.cos(ang)], -1)
        return feats

    def forward_with_bias(self, bias: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The net at states x (B, d) with a precomputed time bias ((hidden0,) or (B, hidden0))."""
        h = self.act(torch.nn.functional.linear(self.state_features(x), self.state_in.weight,
                                                self.state_in.bias) + bias)
        return self._tail(h)

    def stepper(self, times: torch.Tensor):
        """f(k, x) = net(times[k], x) for a rollout over the grid `times` (K,).

        Precomputes, differentiably, what all particles share: the time embedding's first-layer
        bias per step and (without periodic coordinates) the state scaling folded into the
        first-layer weights, so a step costs the matmuls and activations alone.
        """
        bias = self.time_bias(times) + self.state_in.bias  # (K, hidden0)
        if self._per_idx:
            W = self.state_in.weight
            return lambda k, x: self._tail(self.act(torch.nn.functional.linear(self.state_features(x), W)
                                                    + bias[k]))
        W = self.state_in.weight / self.scale  # (x - c) / s folded into W and the bias
        bias = bias - W @ self.center
        return lambda k, x: self._tail(self.act(torch.addmm(bias[k], x.to(W.dtype), W.T)))

    def _tail(self, h: torch.Tensor) -> torch.Tensor:
        for lin in self.layers:
            h = self.act(lin(h))
        out = self.head(h)
        return out * self.out_mult if self._scaled_out else out

    def forward(self, t, x: torch.Tensor) -> torch.Tensor:
        t = torch.as_tensor(t, dtype=self.freqs.dtype, device=x.device)
        if t.ndim == 0:
            return self.forward_with_bias(self.time_bias(t[None])[0], x)
        return self.forward_with_bias(self.time_bias(t), x)
