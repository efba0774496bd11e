"""Runs stages through the cache: a stage whose upstream is missing runs it first.

Keys are computed from the problem alone (a stage's key chains the keys of
its upstream stages), so `status` can say what is cached without running
anything.
"""
from __future__ import annotations

import hashlib
from functools import cached_property
from pathlib import Path
from typing import Any, Sequence

from .cache import STAGES, Artifact, Cache, explain_stale, stage_key
from ..errors import EXIT_INTERRUPTED, DiffplanError, StageError
from ..problem.model import Problem
from ..progress import log
from .threads import cpu_threads  # noqa: F401  (re-exported: diffplan.pipeline.runner.cpu_threads)

UPSTREAM: dict[str, tuple[str, ...]] = {
    "check": (),
    "forward": (),
    "train": ("forward",),
    "rollout": ("forward", "train"),
    "report": ("check", "forward", "train", "rollout"),
}

_SYSTEM = ("states", "controls", "dynamics", "domain", "obstacles")
#: Exactly the problem sections each stage reads (its cache key material).
SECTIONS: dict[str, tuple[str, ...]] = {
    "check": _SYSTEM + ("horizon", "check"),
    "forward": _SYSTEM + ("target", "noise", "horizon", "dt", "forward"),
    "train": _SYSTEM + ("target", "noise", "horizon", "dt", "train"),
    "rollout": _SYSTEM + ("target", "noise", "horizon", "dt", "rollout"),
    "report": ("report",),
}


class Interrupted(DiffplanError):
    exit_code = EXIT_INTERRUPTED


def problem_id(problem: Problem) -> str:
    src = str(problem.source.resolve()) if problem.source else "<string>"
    return f"{problem.name}-{hashlib.sha256(src.encode()).hexdigest()[:8]}"


class Pipeline:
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
        self.ran: list[str] = []  # stages actually computed (not from the cache)

    # ---- keys -------------------------------------------------------------------
    @cached_property
    def system(self):
        from ..numerics.system import compile_system

        return compile_system(self.problem)

    def material(self, stage: str) -> dict[str, Any]:
        p = self.problem
        mat = {name: p.fingerprint(name) for name in SECTIONS[stage]}
        if stage == "forward":
            from ..stages.forward.stage import resolve_process

            mat["process"] = resolve_process(p)
        if stage in ("train", "rollout"):
            from ..stages.train import resolve_algorithm

            mat["algorithm"] = resolve_algorithm(p)
        if stage == "rollout":
            mat["plot"] = list(p.plot_coords())
        return mat

    def upstream_keys(self, stage: str) -> dict[str, str]:
        return {up: self.key(up) for up in UPSTREAM[stage]}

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
            for up in UPSTREAM[stage]:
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
        self.cache.record_run(problem_id(self.problem), stage, art)
        self._artifacts[stage] = art
        return art

    def preflight(self, stage: str) -> None:
        """Refuse (exit 2) a stage whose arrays cannot fit in this machine's memory or the cache's disk."""
        from .sizes import preflight

        algorithm = self.material("train")["algorithm"] if stage == "train" else ""
        preflight(stage, self.problem, self.cache.root, algorithm)

    def _problem_ref(self) -> dict[str, Any]:
        src = str(self.problem.source.resolve()) if self.problem.source else None
        return {"name": self.problem.name, "source": src, "overrides": self.overrides}

    def _produce(self, stage: str, out: Path) -> dict[str, Any]:
        with cpu_threads(self.threads):
            return self._compute(stage, out)

    def _compute(self, stage: str, out: Path) -> dict[str, Any]:
        p, dev = self.problem, self.device
        if stage == "check":
            from ..stages.check.stage import run_check

            return run_check(p, self.system)
        if stage == "forward":
            from ..stages.forward.stage import run_forward

            return run_forward(p, self.system, out, device=dev)
        if stage == "train":
            from ..stages.train import run_train

            resume = None
            if self.resume:
                prev = self.cache.get("train", self.key("train"), allow_incomplete=True)
                resume = prev.path if prev is not None else None
                if resume is None:
                    log("diffplan: --resume: no interrupted training for these settings; starting afresh")
            return run_train(p, self.system, self.forward_data, out, device=dev, resume=resume)
        if stage == "rollout":
            from ..stages.rollout.stage import run_rollout

            return run_rollout(p, self.system, self.controller, self.forward_data, out, device=dev)
        if stage == "report":
            from ..stages.report.stage import ReportInputs, build_report

            inputs = ReportInputs(
                check=self.get("check").meta,
                forward=self.forward_data,
                train=self.get("train").meta,
                rollout=self.rollout_data,
                wall_times={s: self.get(s).manifest.get("wall_s") for s in STAGES if s != "report"},
                cache_keys={s: self.key(s) for s in STAGES},
                settings={name: p.fingerprint(name) for name, _ in p.sections},
            )
            return build_report(p, inputs, out, fmt=p.report.format)
        raise StageError(f"unknown stage {stage!r}")

    # ---- loaded upstream objects --------------------------------------------------
    @cached_property
    def forward_data(self):
        from ..stages.forward.stage import load_forward

        art = self.get("forward")
        return load_forward(art.path, art.meta)

    @cached_property
    def controller(self):
        from ..stages.train import load_controller

        art = self.get("train")
        return load_controller(art.path, art.meta, self.problem, self.system, self.forward_data,
                               device=self.device)

    @cached_property
    def rollout_data(self):
        from ..stages.rollout.stage import load_rollout

        art = self.get("rollout")
        return load_rollout(art.path, art.meta)

    # ---- status -------------------------------------------------------------------
    def status(self) -> list[dict[str, Any]]:
        runs = self.cache.runs(problem_id(self.problem))
        rows = []
        for stage in STAGES:
            key = self.key(stage)
            art = self.cache.get(stage, key, allow_incomplete=True)
            if art is not None:
                state = "cached" if art.complete else "incomplete"
                rows.append({"stage": stage, "state": state, "key": key, "path": str(art.path),
                             "reasons": [] if art.complete else ["interrupted: --resume continues"]})
                continue
            prev = runs.get(stage)
            if prev and prev.get("key") != key:
                reasons = explain_stale(prev.get("material", {}), self.material(stage),
                                        prev.get("upstream", {}), self.upstream_keys(stage))
                rows.append({"stage": stage, "state": "stale", "key": key, "reasons": reasons})
            else:
                rows.append({"stage": stage, "state": "missing", "key": key, "reasons": []})
        return rows

    def clean(self) -> int:
        """Remove this problem's entries (current keys and the recorded latest ones)."""
        self.cache.require_owned("clean")
        n = 0
        runs = self.cache.runs(problem_id(self.problem))
        for stage in STAGES:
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
