"""How long the report's swarm animation takes (`report.animate`): the GIF (and MP4 with ffmpeg)
drawn from a cached rollout, against the rest of the report's figures, in one process.

    python benchmarks/animation.py PROBLEM [--cache-dir DIR] [--set KEY=VALUE ...]

Runs the problem's stages through the cache first if needed (that time is not counted).
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from diffplan.pipeline.cache import Cache
from diffplan.pipeline.runner import Pipeline
from diffplan.problem.loader import load_problem
from diffplan.stages.report.figures import make_figures
from diffplan.stages.report.stage import ReportInputs, animation


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problem")
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    problem = load_problem(args.problem, args.overrides)
    pipe = Pipeline(problem, cache=Cache(args.cache_dir))
    rollout = pipe.load("rollout")
    inputs = ReportInputs(rollout=rollout, forward=pipe.load("forward"), train=pipe.get("train").meta)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        tic = time.perf_counter()
        files = animation(problem, rollout, out)
        movie_s = time.perf_counter() - tic
        tic = time.perf_counter()
        make_figures(problem, inputs, out)
        figures_s = time.perf_counter() - tic
        sizes = {f.name: f.stat().st_size for f in files}
    frames = None if rollout.frames is None else tuple(rollout.frames.shape)
    print(f"problem {problem.name}: frames {frames}")
    print(f"animation: {movie_s:.2f} s, files {sizes}")
    print(f"the other figures: {figures_s:.2f} s")


if __name__ == "__main__":
    main()
