"""Per coordinate, the rollout's spread along the path against the forward law's at T - t.

    python benchmarks/spread.py benchmarks/untuned/car.yaml --cache-dir D [--set K=V ...] [--out F.json]

Runs the pipeline up to the rollout (from the cache when it is there), then prints, at each of the
rollout's time-resolved snapshots, every coordinate's standard deviation in the rollout and in the
forward snapshot nearest T - t (a periodic coordinate's circular one, sqrt(-2 log R), R the mean
resultant length), and the largest relative gap. Where the miss warning says "the end is wider in
x" (docs/theory.md#rollout-diagnostics), this says from when. The figures go to stdout (and, with
--out, to a JSON file), progress to stderr.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def spreads(x: np.ndarray, periodic: dict[int, float]) -> np.ndarray:
    """(d,) standard deviations of the cloud x (N, d); circular ones on the periodic coordinates."""
    out = x.std(0).astype(float)
    for i, period in periodic.items():
        r = float(np.abs(np.exp(2j * np.pi * x[:, i] / period).mean()))
        out[i] = period / (2 * np.pi) * np.sqrt(-2.0 * np.log(max(r, 1e-300)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problem")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--cache-dir", default=None,
                    help="cache folder, as diffplan's (default ./.diffplan or $DIFFPLAN_CACHE_DIR)")
    ap.add_argument("--out", default=None, help="also write the table as JSON")
    args = ap.parse_args(argv)

    from diffplan.errors import DiffplanError
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem

    try:
        prob = load_problem(args.problem, args.overrides)
        pipe = Pipeline(prob, cache=Cache(args.cache_dir), overrides=args.overrides)
        ro = pipe.get("rollout")
        fw = pipe.get("forward")
    except DiffplanError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    periodic = dict(prob.domain.periods())
    times = np.load(ro.path / "snapshot_times.npy")
    clouds = np.load(ro.path / "snapshots.npy", mmap_mode="r")
    ftimes = np.load(fw.path / "times.npy")
    fclouds = np.load(fw.path / "particles.npy", mmap_mode="r")
    horizon = float(prob.horizon)
    rows = []
    print("| t | T - t (forward) | " + " | ".join(f"{n} rollout / forward" for n in prob.states) + " | largest gap |")
    print("|---|---|" + "---|" * len(prob.states) + "---|")
    for k, t in enumerate(times):
        j = int(np.argmin(np.abs(ftimes - (horizon - t))))
        c, f = spreads(np.asarray(clouds[k]), periodic), spreads(np.asarray(fclouds[j]), periodic)
        gap = float(np.max(np.abs(c - f) / np.maximum(f, 1e-12)))
        rows.append({"t": float(t), "forward_t": float(ftimes[j]), "rollout": c.tolist(), "forward": f.tolist(),
                     "largest_gap": gap})
        cells = " | ".join(f"{a:.3g} / {b:.3g}" for a, b in zip(c, f))
        print(f"| {t:.3g} | {ftimes[j]:.3g} | {cells} | {gap:.2f} |")
    if args.out:
        doc = {"problem": args.problem, "overrides": args.overrides, "states": list(prob.states),
               "rollout_key": ro.key, "forward_key": fw.key, "rows": rows}
        Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
