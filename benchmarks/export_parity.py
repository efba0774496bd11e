"""Export parity at full size: `diffplan export` on the shipped problems, as shipped.

    python benchmarks/export_parity.py                                  # every file in problems/
    python benchmarks/export_parity.py problems/unicycle_obstacles.yaml --format torch --out F.json
    python benchmarks/export_parity.py --cache-dir DIR                  # reuse trained artifacts

Each problem runs `python -m diffplan export PROBLEM --format FMT -o FILE --json` in a child
process (this tree on PYTHONPATH; the forward, train and rollout stages run first unless the
cache holds them). Printed and written: per problem the law, the file's size, the export's
wall time (interpreter start included, training excluded when cached: the stage walls from the
manifests say which ran), and the sidecar's parity figures: the pointwise error against the
in-process law, the in-process law's own spread (the same points evaluated one at a time), the
fractions of points where the guard or the handover acts, and the closed-loop energy ratios of
the file's rollout and of `diffplan rollout`. Export exits 1 when a figure fails its limit; that
row is kept with its exit code.

With --full-spread (the default) the in-process law is also evaluated one row at a time on all
10^4 parity points (export itself does 10 per time): `single_vs_batch` is how far the law moves
from its own batch values, `file_vs_single` the file against those, both in units of max |u|.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the in-process law of this tree (--full-spread)
SUFFIX = {"onnx": ".onnx", "torch": ".pt2"}


def _manifests(cache: Path) -> dict[Path, float | None]:
    out = {}
    for m in cache.glob("*/*/manifest.json"):
        try:
            out[m] = json.loads(m.read_text()).get("wall_s")
        except (OSError, ValueError):
            continue
    return out


def full_spread(problem: Path, fmt: str, cache: Path, path: Path) -> dict:
    """The in-process law one row at a time on every parity point, against its batch values and the file."""
    import numpy as np
    import torch

    import diffplan
    from diffplan.pipeline.cache import Cache
    from diffplan.pipeline.runner import Pipeline
    from diffplan.stages.export.formats import FORMATS
    from diffplan.stages.export.parity import U_FLOOR, parity_points

    prob = diffplan.load_problem(problem)
    pipe = Pipeline(prob, cache=Cache(cache))
    ctrl, forward = pipe.load("train"), pipe.load("forward")
    pts = parity_points(prob, ctrl, forward)
    u_file = np.asarray(FORMATS[fmt].runner(path)(pts["t"], pts["x"]), np.float64)
    t0 = time.perf_counter()
    single = np.empty_like(pts["u"])
    with torch.no_grad():
        for i in range(len(single)):
            single[i] = ctrl(float(pts["t"][i]), torch.as_tensor(pts["x"][i:i + 1], dtype=torch.float64))[0].numpy()
    den = max(float(np.abs(pts["u"]).max()), U_FLOOR)
    return {"single_vs_batch": float(np.abs(single - pts["u"]).max() / den),
            "file_vs_single": float(np.abs(u_file - single).max() / den),
            "file_vs_batch": float(np.abs(u_file - pts["u"]).max() / den),
            "single_rows_s": round(time.perf_counter() - t0, 1)}


def export_one(problem: Path, fmt: str, cache: Path, out_dir: Path) -> dict:
    path = out_dir / (problem.stem + SUFFIX[fmt])
    env = dict(os.environ, PYTHONPATH=str(ROOT), DIFFPLAN_CACHE_DIR=str(cache))
    args = [sys.executable, "-m", "diffplan", "export", str(problem), "--format", fmt, "-o", str(path), "--json"]
    before = _manifests(cache)
    t0 = time.perf_counter()
    proc = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    side_path = Path(str(path) + ".json")
    if not side_path.exists():
        return {"problem": problem.name, "format": fmt, "exit": proc.returncode, "error": proc.stderr[-1500:]}
    side = json.loads(side_path.read_text())
    par = side["parity"]
    ran = {m.parent.parent.name: round(float(w), 1) for m, w in _manifests(cache).items()
           if m not in before and w is not None}  # the stages this export ran first
    return {
        "problem": problem.name, "format": fmt, "exit": proc.returncode, "algorithm": side["algorithm"],
        "handover": side.get("handover"), "bytes": path.stat().st_size, "wall_s": round(wall, 1),
        "stages_run_s": ran,
        "parity_error": par["error"], "in_process_spread": par.get("in_process_spread"),
        "guard_active_fraction": par.get("guard_active_fraction"),
        "handover_active_fraction": par.get("handover_active_fraction"),
        "energy_ratio_file": par["rollout"]["energy_ratio_file"],
        "energy_ratio_rollout": par["rollout"]["energy_ratio_rollout"],
        "relative_difference": par["rollout"]["relative_difference"],
        "rollout_particles": par["rollout"]["particles"], "rollout_steps": par["rollout"]["steps"],
        "file": str(path),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problems", nargs="*", type=Path, help="problem files (default: every file in problems/)")
    ap.add_argument("--format", default="onnx", choices=sorted(SUFFIX))
    ap.add_argument("--cache-dir", type=Path, help="the cache to use (default: a fresh temporary one)")
    ap.add_argument("--out", type=Path, help="write the rows here as JSON")
    ap.add_argument("--no-full-spread", dest="full_spread", action="store_false",
                    help="skip the in-process law's one-row-at-a-time pass over all parity points")
    args = ap.parse_args()
    problems = args.problems or sorted((ROOT / "problems").glob("*.yaml"))
    with tempfile.TemporaryDirectory(prefix="diffplan-export-") as tmp:
        cache = args.cache_dir or Path(tmp) / "cache"
        rows = []
        for problem in problems:
            print(f"export_parity: {problem.name} ...", file=sys.stderr, flush=True)
            row = export_one(problem.resolve(), args.format, cache, Path(tmp))
            if args.full_spread and "parity_error" in row:
                row.update(full_spread(problem.resolve(), args.format, cache, Path(row["file"])))
            row.pop("file", None)
            rows.append(row)
            if "parity_error" in row:
                print(f"{row['problem']:28s} {row['algorithm']:8s} exit {row['exit']}  "
                      f"parity {row['parity_error']:.2g} "
                      f"(in-process spread {row['in_process_spread']:.2g})  energy ratio file "
                      f"{row['energy_ratio_file']:.4g} / rollout {row['energy_ratio_rollout']:.4g}  "
                      f"{row['bytes'] / 1e6:.1f} MB  {row['wall_s']:.0f} s"
                      + (f"  all points one at a time: law vs itself {row['single_vs_batch']:.2g}, file vs that "
                         f"{row['file_vs_single']:.2g}" if "single_vs_batch" in row else ""), flush=True)
            else:
                print(f"{row['problem']:28s} exit {row['exit']}: {row['error'].strip().splitlines()[-1]}", flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip()
    result = {"commit": commit, "machine": {"cpu": platform.processor() or platform.machine(),
                                            "cores": os.cpu_count()}, "format": args.format, "rows": rows}
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
