"""Runs stages through the cache: a stage whose upstream is missing runs it first. What each
stage reads, runs and loads is its entry in `registry.STAGES`.

Keys are computed from the problem alone (a stage's key chains the keys of
its upstream stages), so `status` can say what is cached without running
anything.
"""
from __future__ import annotations

import hashlib
from functools import cached_property
from pathlib import Path
from typing import Any, Sequence

from ..errors import EXIT_INTERRUPTED, DiffplanError
from ..problem.model import Problem
from ..progress import log
from .cache import Artifact, Cache, explain_stale, stage_key
from .registry import STAGES
from .threads import cpu_threads  # noqa: F401  (re-exported: diffplan.pipeline.runner.cpu_threads)

__all__ = ["Interrupted", "problem_id", "Pipeline", "latest_problem_ref"]

class Interrupted(DiffplanError):
    exit_code = EXIT_INTERRUPTED


def problem_id(problem: Problem) -> str:
    src = str(problem.source.resolve()) if problem.source else "<string>"
    return f"{problem.name}-{hashlib.sha256(src.encode()).hexdigest()[:8]}"


class Pipeline:
    """Runs the stages of one problem through the cache, upstream first.

    `check()`, `forward()`, `train()`, `rollout()`, `report()` and `export(path)` run a stage
    (upstream first, from the cache where it can) and return what a script wants of it: the
    verdict, the forward data, the law `pi(t, x)`, the figures, the report's path, the export's
    sidecar. Underneath, `get(stage)` returns the stage's `Artifact`; `load(stage)` what
    downstream stages use of it (forward: `ForwardData`, train: the `Controller`); `key(stage)`
    its cache key; `status()` why each stage is cached, stale or missing.

    Args:
        problem: the loaded problem.
        cache: where artifacts live (default `Cache()`).
        device: the torch device the stages compute on.
        threads: CPU threads while a stage computes (0: torch's default); in no key.
        force: stages recomputed even when cached.
        resume: continue an interrupted `train` of the same key.
        overrides: the `--set` strings, recorded with the artifacts.
    """

    def __init__(self, problem: Problem, *, cache: Cache | None = None, device: str = "cpu",
                 threads: int = 0, force: Sequence[str] = (), resume: bool = False,
                 overrides: Sequence[str] = ()):
        if int(threads) < 0:
            raise DiffplanError(f"threads: expected 0 (torch's default) or a positive count, got {threads}")
        self.problem = problem
        self.cache = cache or Cache()
        self.device = device
        self.threads = int(threads)  # CPU threads while a stage computes (0: torch's default); not in any key
        self.force = set(force)
        self.resume = resume
        self.overrides = list(overrides)
        self._artifacts: dict[str, Artifact] = {}
        self._loaded: dict[str, Any] = {}
        self.ran: list[str] = []  # stages actually computed (not from the cache)

    # ---- keys -------------------------------------------------------------------
    @cached_property
    def system(self):
        from ..numerics.system import compile_system

        return compile_system(self.problem)

    def material(self, stage: str) -> dict[str, Any]:
        st = STAGES[stage]
        p = st.of(self.problem)
        if p is None:
            raise KeyError(f"stage {stage!r} does not apply to problem {self.problem.name!r}")
        return {**{name: p.fingerprint(name) for name in st.sections}, **st.resolved(p)}

    def stages(self) -> list[str]:
        """The stages that apply to this problem, in pipeline order (the first leg's only with a `start`)."""
        return [name for name, st in STAGES.items() if st.of(self.problem) is not None]

    def upstream_keys(self, stage: str) -> dict[str, str]:
        return {up: self.key(up) for up in STAGES[stage].upstream_of(self.problem)}

    def needed(self, stage: str) -> list[str]:
        """The stages `stage` reads, transitively, and itself, in pipeline order."""
        want = {stage}
        for name in reversed(list(STAGES)):
            if name in want:
                want.update(STAGES[name].upstream_of(self.problem))
        return [name for name in STAGES if name in want]

    def key(self, stage: str) -> str:
        return stage_key(stage, self.material(stage), self.upstream_keys(stage))

    # ---- running ----------------------------------------------------------------
    def get(self, stage: str) -> Artifact:
        """The stage's artifact, from the cache or computed (upstream first)."""
        if stage in self._artifacts:
            return self._artifacts[stage]
        key = self.key(stage)
        art = None if stage in self.force else self.cache.get(stage, key)
        if art is None:
            for up in STAGES[stage].upstream_of(self.problem):
                self.get(up)
            self.preflight(stage)
            log(f"diffplan: running {stage} ({self.problem.name})")
            art = self.cache.put(stage, key, self.material(stage), self.upstream_keys(stage),
                                 lambda out: self._produce(stage, out),
                                 extra={"problem": self._problem_ref()}, replace=stage in self.force)
            self.ran.append(stage)
            if not art.complete:
                self.cache.record_run(problem_id(self.problem), stage, art)
                raise Interrupted(f"{stage} interrupted; the best result so far is kept in {art.path} "
                                  f"(marked incomplete): rerun with --resume to continue")
        else:
            log(f"diffplan: {stage} cached ({art.path})")
            for warning in art.meta.get("warnings", ()):  # what the stage warned when it ran, again
                log(warning)
        self.cache.record_run(problem_id(self.problem), stage, art)
        self._artifacts[stage] = art
        return art

    def preflight(self, stage: str) -> None:
        """Refuse (exit 2) a stage whose arrays cannot fit in this machine's memory or the cache's disk."""
        from .sizes import preflight

        preflight(stage.removeprefix("start_"), STAGES[stage].of(self.problem), self.cache.root)

    def _problem_ref(self) -> dict[str, Any]:
        src = str(self.problem.source.resolve()) if self.problem.source else None
        return {"name": self.problem.name, "source": src, "overrides": self.overrides}

    def _produce(self, stage: str, out: Path) -> dict[str, Any]:
        with cpu_threads(self.threads):
            return STAGES[stage].run(self, out)

    def load(self, stage: str) -> Any:
        """What the stages downstream use of the stage's artifact (forward: `ForwardData`, train:
        the `Controller`, rollout: its data, check and report: the meta), loaded once."""
        if stage not in self._loaded:
            self._loaded[stage] = STAGES[stage].load(self, self.get(stage))
        return self._loaded[stage]

    # ---- the stages by name: each runs what it needs (from the cache where it can) ----
    def check(self) -> dict[str, Any]:
        """The `check` result: `controllability`, `boundary` and the `verdict` (its `status` and
        `sentence`), as `diffplan check --json` prints them."""
        return self.get("check").meta

    def forward(self):
        """The forward marginals, as `ForwardData` (times (K,), particles (K, N, d))."""
        return self.load("forward")

    def train(self):
        """The feedback law: a `Controller`, `pi(t, x)` with t a float in [0, T] and x (B, d) -> (B, m)."""
        return self.load("train")

    def rollout(self) -> dict[str, Any]:
        """The rollout's figures (`meta["metrics"]`: energy ratio, mean and covariance errors, ...);
        its arrays are `load("rollout")`."""
        return self.get("rollout").meta.get("metrics", {})

    def robustness(self) -> dict[str, Any]:
        """The robustness sweep (`rows`, `series`, `recommended_rate`; docs/theory.md#robustness)."""
        return self.get("robustness").meta

    def report(self) -> Path:
        """The path of the report's HTML page (built first if needed)."""
        art = self.get("report")
        return art.path / art.meta.get("path", "report.html")

    def export(self, path: str | Path, fmt: str = "onnx") -> dict[str, Any]:
        """The law to `path` (onnx, or torch: a torch.export .pt2) with its sidecar `path`.json,
        parity-checked as `diffplan export` does; returns the sidecar (docs/export.md)."""
        from ..stages.export.stage import export_law

        return export_law(self, Path(path), fmt=fmt)

    # ---- status -------------------------------------------------------------------
    def status(self) -> list[dict[str, Any]]:
        runs = self.cache.runs(problem_id(self.problem))
        rows = []
        for stage in self.stages():
            key = self.key(stage)
            leg = "first leg: " if stage.startswith("start_") else ""
            auto = [{"option": leg + k, "value": v, "reason": why}
                    for k, v, why in STAGES[stage].of(self.problem).resolved
                    if k.split(".")[0] == stage.removeprefix("start_")]
            if stage == "rollout" and self.problem.start_problem is not None:  # the first leg's own choices
                auto += [{"option": "first leg: " + k, "value": v, "reason": why}
                         for k, v, why in self.problem.start_problem.resolved if k.split(".")[0] == "rollout"]
            art = self.cache.get(stage, key, allow_incomplete=True)
            if art is not None:
                state = "cached" if art.complete else "incomplete"
                rows.append({"stage": stage, "state": state, "key": key, "path": str(art.path),
                             "reasons": [] if art.complete else ["interrupted: --resume continues"],
                             "auto": auto})
                continue
            prev = runs.get(stage)
            if prev and prev.get("key") != key:
                reasons = explain_stale(prev.get("material", {}), self.material(stage),
                                        prev.get("upstream", {}), self.upstream_keys(stage))
                rows.append({"stage": stage, "state": "stale", "key": key, "reasons": reasons, "auto": auto})
            else:
                rows.append({"stage": stage, "state": "missing", "key": key, "reasons": [], "auto": auto})
        return rows

    def clean(self) -> int:
        """Remove this problem's entries (current keys and the recorded latest ones)."""
        self.cache.require_owned("clean")
        n = 0
        runs = self.cache.runs(problem_id(self.problem))
        for stage in self.stages():
            keys = {self.key(stage)}
            if stage in runs:
                keys.add(runs[stage]["key"])
            n += sum(self.cache.remove(stage, k) for k in keys)
        path = self.cache.root / "runs" / f"{problem_id(self.problem)}.json"
        if path.exists():
            path.unlink()
        return n


def latest_problem_ref(cache: Cache) -> dict[str, Any] | None:
    """The problem (source file and overrides) of the most recent rollout in the cache."""
    art = cache.latest("rollout")
    return None if art is None else art.manifest.get("problem")
