"""Where the particles that miss the target started, and what they cost the covariance.

    python benchmarks/stragglers.py problems/unicycle_obstacles.yaml --cache-dir D [--set K=V ...]
    python benchmarks/stragglers.py problems/unicycle_obstacles.yaml --radius 1.5 \
        --region x=-0.6:0.6 y=2.4:3 --region x=-0.6:0.6 y=-3:-2.4

Runs the pipeline up to the rollout (from the cache when it is there), then, on
the plot coordinates (report.plot): a straggler is a terminal particle farther
than --radius from the target mean there (periodic coordinates unrolled
around the target's circular mean; default radius: 3 standard deviations of
the target, the largest, or rollout.dirac_radius for a Dirac). Prints how many there are, the covariance error with
and without them (against the target samples of the rollout), ASCII maps of
where they started and where they ended, and, per --region (a box on named
states), how many of the particles that started in it are stragglers.
Progress goes to stderr, the figures to stdout.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def parse_region(words: list[str], states: tuple[str, ...]) -> dict[int, tuple[float, float]]:
    box = {}
    for w in words:
        name, _, rng = w.partition("=")
        lo, _, hi = rng.partition(":")
        try:
            if name not in states:
                raise ValueError
            box[states.index(name)] = (float(lo), float(hi))
        except ValueError:
            raise SystemExit(f"--region: expected STATE=LO:HI with STATE one of {', '.join(states)} "
                             f"and LO, HI numbers, got {w!r}") from None
    return box


def ascii_map(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray, cols: int = 24, rows: int = 12) -> list[str]:
    """Counts on a rows x cols grid over [lo, hi] (first coordinate across, second up)."""
    grid = np.zeros((rows, cols), dtype=int)
    if len(pts):
        i = np.clip(((pts[:, 0] - lo[0]) / (hi[0] - lo[0]) * cols).astype(int), 0, cols - 1)
        j = np.clip(((pts[:, 1] - lo[1]) / (hi[1] - lo[1]) * rows).astype(int), 0, rows - 1)
        np.add.at(grid, (rows - 1 - j, i), 1)
    sym = lambda c: "." if c == 0 else str(c) if c < 10 else "#"  # noqa: E731
    return ["".join(sym(c) for c in row) for row in grid]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problem")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--cache-dir", default=None,
                    help="cache folder, as diffplan's (default ./.diffplan or $DIFFPLAN_CACHE_DIR)")
    ap.add_argument("--radius", type=float, default=None)
    ap.add_argument("--region", nargs="+", action="append", default=[], metavar="STATE=LO:HI")
    args = ap.parse_args(argv)

    from diffplan.errors import DiffplanError
    from diffplan.numerics.metrics import circular_mean, cov_error, problem_periodic, restrict_periodic, unroll
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.problem.loader import load_problem

    try:
        prob = load_problem(args.problem, args.overrides)
        regions = [(words, parse_region(words, tuple(prob.states))) for words in args.region]
        dims = prob.plot_dims()
        if len(dims) != 2:  # refused before anything runs
            print(f"error: {args.problem}: the maps need two plot coordinates (report.plot), "
                  f"got {len(dims)}", file=sys.stderr)
            return 2
        pipe = Pipeline(prob, cache=Cache(args.cache_dir), overrides=args.overrides)
        art = pipe.get("rollout")
    except DiffplanError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    load = lambda name: np.load(art.path / f"{name}.npy", allow_pickle=False)  # noqa: E731
    start, end, target = load("start"), load("terminal"), load("target_samples")
    names = [prob.states[i] for i in dims]
    s, e, t = start[:, dims], end[:, dims], target[:, dims]
    periodic = restrict_periodic(problem_periodic(prob), dims)
    # periodic coordinates unrolled around the target's circular mean, as the metrics do
    centres = {k: circular_mean(t[:, [k]], p) for k, p in periodic}
    tu = unroll(t, periodic, centres)
    centre = tu.mean(0)
    spread = float(np.sqrt(np.atleast_2d(np.cov(tu.T)).diagonal().max()))
    # default: 3 target standard deviations (a Dirac target: the rollout's dirac_radius)
    radius = args.radius if args.radius is not None else (3.0 * spread or prob.rollout.dirac_radius)
    far = np.linalg.norm(unroll(e, periodic, centres) - centre, axis=1) > radius
    n = len(e)
    print(f"{prob.name}: {int(far.sum())} of {n} particles ({far.mean():.2%}) end more than {radius:.3g} "
          f"from the target mean in ({', '.join(names)})")

    def cov_text(x):
        c = cov_error(x, t, periodic=periodic) if len(x) >= 2 else None
        return "n/a" if c is None else f"{c:.3f}"

    print(f"cov error ({', '.join(names)}): {cov_text(e)} all, {cov_text(e[~far])} without them")
    dom = prob.domain
    if dom.bounded:
        lo, hi = np.array(dom.lower)[dims], np.array(dom.upper)[dims]
    else:
        both = np.concatenate([s, e])
        lo, hi = both.min(0), both.max(0)
    left, right = ascii_map(s[far], lo, hi), ascii_map(e[far], lo, hi)
    print(f"{'started':<26}{'ended':<26}  ({names[0]} across, {names[1]} up, over the box)")
    for a, b in zip(left, right):
        print(f"{a}  {b}")
    for words, reg in regions:
        inside = np.all([(start[:, i] >= a) & (start[:, i] <= b) for i, (a, b) in reg.items()], axis=0)
        print(f"started in {' '.join(words)}: {int(inside.sum())}, of which {int((inside & far).sum())} "
              f"stragglers; elsewhere: {int((~inside & far).sum())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
