"""How much of the KDE score targets' work a cutoff could save: the share of (query, point) pairs
within R kernel widths, and the error of dropping the rest, on a problem's own forward snapshots.

    python benchmarks/kde_reach.py problems/unicycle.yaml
    python benchmarks/kde_reach.py problems/unicycle.yaml --out benchmarks/results/FILE.json

The targets sum a Gaussian kernel over every forward particle at every query (the first
train.fit_particles particles, leave-one-out, and train.extra_queries draws of p_n). A kernel at
distance r weighs exp(-r^2 / (2 h^2)) (whitened coordinates, the chord on a periodic one), so a
spatial cutoff at R h (a cell list, a tree) could skip the pairs past it. Printed per snapshot and
R: the share of pairs kept by the ideal ball, and the largest relative error of a query's kernel
sum when the rest is dropped (1.0: a query with no particle within R h, which a cutoff would have
to sum densely). Any real cell structure keeps more than the ball: this is the bound on the gain.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problem")
    ap.add_argument("--cache-dir", default=".diffplan")
    ap.add_argument("--queries", type=int, default=300, help="queries of each kind per snapshot (seeded)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    import torch

    from diffplan.numerics.distributions.laws import noise_distribution
    from diffplan.numerics.kde import GaussianKDE
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem

    prob = load_problem(args.problem)
    pipe = Pipeline(prob, cache=Cache(args.cache_dir))
    fwd = pipe.get("forward")
    parts = np.load(fwd.path / "particles.npy", mmap_mode="r")
    times = np.load(fwd.path / "times.npy")
    K, N, d = parts.shape
    opts = prob.train
    periodic = prob.periods
    per = dict(periodic)
    rng = np.random.default_rng(0)
    gen = torch.Generator().manual_seed(0)
    noise = noise_distribution(prob)
    rows = []
    for k in sorted({0, K // 10, K // 4, K // 2, K - 1}):
        pts = torch.as_tensor(np.array(parts[k]), dtype=torch.float64)
        kde = GaussianKDE(pts, bandwidth=opts.bandwidth, periodic=periodic, scale=opts.bandwidth_scale)
        z = (pts @ kde.W.T).numpy()
        kinds = {"particles": pts[rng.choice(min(opts.fit_particles or N, N), args.queries, replace=False)]}
        if noise is not None:
            kinds["extra"] = torch.as_tensor(noise.sample(args.queries, gen, dtype=torch.float64))
        for kind, q in kinds.items():
            zq = (q @ kde.W.T).numpy()
            diff = zq[:, None, :] - z[None, :, :]
            for i, P in per.items():
                Pz = P * float(kde.W[i, i])
                diff[..., i] = Pz / math.pi * np.sin(math.pi * diff[..., i] / Pz)
            r = np.sqrt((diff ** 2).sum(-1)) / kde.h
            if kind == "particles":
                r[r == 0] = np.inf  # leave-one-out: a query's own particle is not in its sum
            kern = np.exp(-0.5 * r ** 2)
            total = kern.sum(1)
            row = {"snapshot": k, "t": float(times[k]), "queries": kind, "h": float(kde.h)}
            for R in (4, 5, 6, 7):
                inside = r < R
                with np.errstate(invalid="ignore", divide="ignore"):
                    err = np.where(total > 0, (kern * ~inside).sum(1) / total, 1.0)
                row[f"kept_R{R}"] = float(inside.mean())
                row[f"max_error_R{R}"] = float(np.max(np.nan_to_num(err, nan=1.0)))
            rows.append(row)
    print(f"{args.problem}: {K} snapshots x {N} particles, h = {rows[0]['h']:.3g} (whitened)")
    print("| t | queries | " + " | ".join(f"kept / max error at {R} h" for R in (4, 5, 6, 7)) + " |")
    print("|---|---|" + "---|" * 4)
    for r in rows:
        cells = " | ".join(f"{r[f'kept_R{R}']:.3f} / {r[f'max_error_R{R}']:.1e}" for R in (4, 5, 6, 7))
        print(f"| {r['t']:.3g} | {r['queries']} | {cells} |")
    if args.out:
        args.out.write_text(json.dumps({"problem": args.problem, "particles": N, "snapshots": K, "rows": rows},
                                       indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
