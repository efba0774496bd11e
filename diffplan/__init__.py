"""diffplan: score-matching diffusion feedback control and planning of nonlinear systems.

The public API, for use from Python (the CLI is a thin layer over it)::

    import diffplan

    problem = diffplan.load_problem("problems/unicycle.yaml", overrides=["train.epochs=200"])
    pipe = diffplan.Pipeline(problem, cache=diffplan.Cache(".diffplan"))
    metrics = pipe.get("rollout").meta["metrics"]      # runs check/forward/train/rollout as needed
    law = pipe.load("train")                           # the feedback law pi(t, x) -> (B, m)
    law = diffplan.controller(problem)                 # the same, trained first if needed
    diffplan.export(problem, "policy.onnx")            # the law as a file, checked (docs/export.md)
    sweep = pipe.robustness()                          # the law on perturbed plants (docs/theory.md#robustness)

Every name below is imported on first use, so `import diffplan` costs nothing
(no torch) and `diffplan --help` stays instant. The mathematics is in
`docs/theory.md`; the package layout in `docs/architecture.md`.
"""
from __future__ import annotations

from ._lazy import lazy_exports

__version__ = "0.1.0"

# module -> the public names it defines
_EXPORTS: dict[str, tuple[str, ...]] = {
    # the problem
    ".problem.loader": ("load_problem", "load_problem_text"),
    ".problem.model": ("Problem",),
    ".numerics.system": ("compile_system", "CompiledSystem"),
    # running stages through the cache
    ".pipeline.runner": ("Pipeline",),
    ".pipeline.cache": ("Cache", "CacheError"),
    ".pipeline.registry": ("STAGES",),
    ".pipeline.threads": ("cpu_threads",),
    # the stages, as functions from a problem and upstream artifacts to an artifact
    ".stages.check.stage": ("run_check",),
    ".stages.forward.stage": ("run_forward", "load_forward", "ForwardData"),
    ".stages.train.stage": ("run_train", "load_controller"),
    ".stages.train.controller": ("Controller",),
    ".stages.train.registry": ("ALGORITHMS",),
    ".stages.rollout.stage": ("run_rollout", "load_rollout", "reverse_rollout", "RolloutData"),
    ".stages.robustness.stage": ("run_robustness",),
    ".stages.robustness.perturb": ("Perturbation", "perturbed_rollout"),
    ".stages.report.stage": ("build_report",),
    ".stages.export.stage": ("export", "controller", "export_law"),
    ".solvers": ("INTEGRATORS",),
    # errors (each carries its exit code)
    ".errors": ("DiffplanError", "ProblemError", "StageError", "SizeError", "NumericalError"),
}

__getattr__, __dir__, _names = lazy_exports(__name__, _EXPORTS)
__all__ = ["__version__", *_names]
