"""How long `check` takes over the test corpus of textbook systems, on both routes.

    python benchmarks/check_corpus.py

The corpus is `tests/test_check_corpus.py`'s (each system a problem file, written to a
scratch folder); the symbolic route is check's default, the numerical one switches sympy
off (`check_lie.SYMBOLIC_SECONDS = 0`: brackets by automatic differentiation, determinant
zeros by Newton only), as the test's second fixture does. Printed: each route's total and
every system that took over 0.8 s, with the levels it built.
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def main() -> int:
    import test_check_corpus as corpus

    from diffplan.numerics.system import compile_system
    from diffplan.problem.loader import load_problem
    from diffplan.stages.check import lie
    from diffplan.stages.check.stage import run_check

    folder = Path(tempfile.mkdtemp(prefix="check_corpus_"))
    print(f"{len(corpus.CORPUS)} systems")
    for route in ("symbolic", "numerical"):
        if route == "numerical":
            lie.SYMBOLIC_SECONDS = 0.0
        total = 0.0
        for case in corpus.CORPUS:
            problem = load_problem(corpus._write(case, folder))
            t0 = time.perf_counter()
            r = run_check(problem, compile_system(problem))
            dt = time.perf_counter() - t0
            total += dt
            if dt > 0.8:
                res = r["controllability"]["lie"]
                print(f"  {route} {case.name}: {dt:.2f} s, {len(res['levels'])} levels, max_depth {res['max_depth']}")
        print(f"{route}: {total:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
