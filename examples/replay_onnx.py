"""Replay an exported unicycle law with onnxruntime and numpy only (no diffplan import).

    diffplan export problems/unicycle.yaml -o policy.onnx
    python examples/replay_onnx.py policy.onnx
    diffplan export problems/unicycle_obstacles.yaml -o obstacles.onnx    # the discs and the handover
    python examples/replay_onnx.py obstacles.onnx

Reads policy.onnx and its sidecar policy.onnx.json, integrates the unicycle
xdot = v cos(theta), ydot = v sin(theta), thetadot = omega under u = pi(t, x) from uniform starts
on the domain box (minus the obstacles) with the sidecar's integrator and time grid, folding the
position back at the walls, mirroring a step that ends inside a disc back out across its surface
(along the radius: the mirror in the tangent plane at the nearest surface point) and wrapping the
heading (what the sidecar's `boundary` says the integrator does), and prints where the particles
end: mean, covariance, the energy distance to target samples (and its ratio to the start's), and
how many steps had to be mirrored out of an obstacle. --start / --target take .npy clouds instead of the draws, e.g. a
`diffplan rollout` artifact's start.npy and target_samples.npy, to compare with its energy ratio.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import onnxruntime


def unicycle(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """xdot = (v cos(theta), v sin(theta), omega) for x = (x, y, theta), u = (v, omega)."""
    return np.stack([u[:, 0] * np.cos(x[:, 2]), u[:, 0] * np.sin(x[:, 2]), u[:, 1]], 1)


def put_back(x: np.ndarray, lower: np.ndarray, upper: np.ndarray, periodic: np.ndarray) -> np.ndarray:
    """Mirror the non-periodic coordinates back into [lower, upper] (repeatedly), wrap the periodic ones."""
    span = upper - lower
    wrapped = lower + np.mod(x - lower, span)
    folded = lower + span - np.abs(np.mod(x - lower, 2 * span) - span)
    return np.where(periodic, wrapped, folded)


def balls_of(side: dict) -> list[tuple[list[int], np.ndarray, float]]:
    """The sidecar's obstacles as (coordinates, centre, radius); only discs/balls are replayed here."""
    out = []
    for ob in side["obstacles"] or ():
        if ob.get("kind") != "ball":
            raise SystemExit(f"this example mirrors particles out of balls only, not a {ob.get('kind')!r} obstacle")
        out.append(([int(i) for i in ob["dims"]], np.array(ob["center"], float), float(ob["radius"])))
    return out


def out_of_balls(x: np.ndarray, balls) -> tuple[np.ndarray, int]:
    """Points inside a ball mirrored back out across its surface along the radius; and how many."""
    moved = 0
    for dims, centre, radius in balls:
        p = x[:, dims] - centre
        dist = np.linalg.norm(p, axis=1)
        inside = dist < radius
        if inside.any():
            scale = np.where(inside, (2 * radius - dist) / np.maximum(dist, 1e-12), 1.0)
            x[:, dims] = centre + p * scale[:, None]
            moved += int(inside.sum())
    return x, moved


def free_uniform(rng, lower, upper, balls, n: int) -> np.ndarray:
    """n points uniform on the box minus the balls (by rejection)."""
    parts, have = [], 0
    while have < n:
        x = lower + (upper - lower) * rng.random((2 * n, len(lower)))
        keep = np.ones(len(x), bool)
        for dims, centre, radius in balls:
            keep &= np.linalg.norm(x[:, dims] - centre, axis=1) >= radius
        parts.append(x[keep][: n - have])
        have += len(parts[-1])
    return np.concatenate(parts)


STEPS = {  # one step of xdot = f(t, x) from t to t + h
    "euler": lambda f, t, x, h: x + h * f(t, x),
    "heun": lambda f, t, x, h: x + h / 2 * (f(t, x) + f(t + h, x + h * f(t, x))),
}


def _rk4(f, t, x, h):
    k1 = f(t, x)
    k2 = f(t + h / 2, x + h / 2 * k1)
    k3 = f(t + h / 2, x + h / 2 * k2)
    k4 = f(t + h, x + h * k3)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


STEPS["rk4"] = _rk4


def energy_distance(a: np.ndarray, b: np.ndarray, periods: np.ndarray) -> float:
    """2 E|A - B| - E|A - A'| - E|B - B'|, periodic differences wrapped (V-statistics)."""
    def mean_dist(p, q):
        diff = p[:, None, :] - q[None, :, :]
        diff = np.where(periods > 0, diff - periods * np.round(diff / np.where(periods > 0, periods, 1)), diff)
        return np.sqrt((diff ** 2).sum(-1)).mean()

    return 2 * mean_dist(a, b) - mean_dist(a, a) - mean_dist(b, b)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy", type=Path, help="the exported policy.onnx (its sidecar is policy.onnx.json)")
    ap.add_argument("--particles", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", type=Path, help="start particles (N, 3) .npy instead of uniform draws")
    ap.add_argument("--target", type=Path, help="target samples (M, 3) .npy instead of the sidecar's Gaussian")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args()

    side = json.loads(args.policy.with_name(args.policy.name + ".json").read_text())
    if side["states"] != ["x", "y", "theta"]:
        raise SystemExit("this example replays the unicycle (states x, y, theta)")
    balls = balls_of(side)
    session = onnxruntime.InferenceSession(str(args.policy), providers=["CPUExecutionProvider"])
    dom = side["domain"]
    lower, upper = np.array(dom["lower"]), np.array(dom["upper"])
    periodic = np.array([s in dom["periodic"] for s in side["states"]])
    periods = np.where(periodic, upper - lower, 0.0)
    rng = np.random.default_rng(args.seed)
    start = (np.load(args.start).astype(np.float64) if args.start
             else free_uniform(rng, lower, upper, balls, args.particles))
    target = side["target"]
    targets = (np.load(args.target).astype(np.float64) if args.target
               else rng.multivariate_normal(target["mean"], target["cov"], size=2000))

    def f(t: float, x: np.ndarray) -> np.ndarray:
        x = put_back(x, lower, upper, periodic)  # intermediate stages see wrapped headings
        u = session.run(["u"], {"t": np.full(len(x), t, np.float32), "x": x.astype(np.float32)})[0]
        return unicycle(x, u.astype(np.float64))

    step = STEPS[side["integrator"]]
    times = side["grid"]["times"]
    x = start.copy()
    mirrored = 0
    for t0, t1 in zip(times[:-1], times[1:]):
        x, moved = out_of_balls(put_back(step(f, t0, x, t1 - t0), lower, upper, periodic), balls)
        mirrored += moved

    # the heading's mean and covariance unrolled around the target's mean heading
    centre = np.array(target.get("mean", [0.0, 0.0, 0.0]))
    unrolled = np.where(periodic, centre + np.mod(x - centre + periods / 2, np.where(periodic, periods, 1))
                        - periods / 2, x)
    end, begin = energy_distance(x, targets, periods), energy_distance(start, targets, periods)
    out = {"particles": len(x), "mean": unrolled.mean(0).tolist(), "cov": np.cov(unrolled, rowvar=False).tolist(),
           "energy_distance": end, "energy_distance_start": begin, "energy_ratio": end / begin,
           "mirrored_out_of_obstacles": mirrored}
    if args.json:
        print(json.dumps(out))
        return
    print(f"{len(x)} particles after t = {times[-1]:g}")
    print("mean      ", np.round(out["mean"], 4))
    print("covariance\n", np.round(np.array(out["cov"]), 4))
    print(f"energy distance to the target {end:.4g} (start {begin:.4g}, ratio {end / begin:.4g})")
    if balls:
        print(f"steps mirrored out of an obstacle: {mirrored} (of {len(x)} particles x {len(times) - 1} steps)")


if __name__ == "__main__":
    main()
