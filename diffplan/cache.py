"""Content-addressed artifact store.

An artifact lives in `<root>/<stage>/<key>/`, where `key` is the sha256 of
canonical JSON of exactly what the stage reads (its problem sections after
overrides, extra settings, the keys of its upstream artifacts, and
`FORMAT_VERSION`). A stage writes into a temporary folder; the manifest is
written last and the folder is renamed into place, so a run killed at any
point leaves nothing that looks complete. A concurrent writer that loses the
rename discards its copy. A corrupt or incomplete entry is a miss, with a
warning, never a crash.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from .progress import log

#: Bump when the layout or meaning of any artifact changes: every key changes.
FORMAT_VERSION = 1
ENV_VAR = "DIFFPLAN_CACHE_DIR"
MANIFEST = "manifest.json"


def default_root() -> Path:
    return Path(os.environ.get(ENV_VAR) or ".diffplan")


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=True)


def stage_key(stage: str, material: dict[str, Any], upstream: dict[str, str]) -> str:
    doc = {"format": FORMAT_VERSION, "stage": stage, "material": material, "upstream": upstream}
    return hashlib.sha256(canonical_json(doc).encode()).hexdigest()


@dataclass(frozen=True)
class Artifact:
    stage: str
    key: str
    path: Path
    manifest: dict[str, Any]

    @property
    def meta(self) -> dict[str, Any]:
        return self.manifest.get("meta", {})

    @property
    def complete(self) -> bool:
        return bool(self.manifest.get("complete", True))


class Cache:
    def __init__(self, root: Path | str | None = None):
        # absolute, so printed artifact paths work from anywhere in a pipeline
        self.root = (Path(root) if root is not None else default_root()).absolute()

    # ---- lookup ---------------------------------------------------------------
    def entry_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def get(self, stage: str, key: str, *, allow_incomplete: bool = False) -> Artifact | None:
        """The artifact, or None on a miss (absent, corrupt, or incomplete)."""
        path = self.entry_dir(stage, key)
        if not path.exists():
            return None
        problem = self._validate(path)
        if problem:
            log(f"warning: ignoring corrupt cache entry {path} ({problem}); it will be recomputed")
            return None
        manifest = json.loads((path / MANIFEST).read_text())
        art = Artifact(stage, key, path, manifest)
        if not art.complete and not allow_incomplete:
            return None
        return art

    @staticmethod
    def _validate(path: Path) -> str | None:
        mpath = path / MANIFEST
        if not mpath.is_file():
            return "no manifest"
        try:
            manifest = json.loads(mpath.read_text())
        except (OSError, ValueError) as exc:
            return f"unreadable manifest: {exc}"
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_VERSION:
            return "unknown manifest format"
        for name, size in manifest.get("files", {}).items():
            f = path / name
            if not f.is_file() or f.stat().st_size != size:
                return f"file {name} missing or truncated"
        return None

    # ---- writing --------------------------------------------------------------
    def put(self, stage: str, key: str, material: dict[str, Any], upstream: dict[str, str],
            produce: Callable[[Path], dict[str, Any]], *, extra: dict[str, Any] | None = None,
            replace: bool = False) -> Artifact:
        """Run `produce(tmpdir) -> meta` and move the result into place atomically.

        If a complete entry appeared meanwhile (a concurrent writer), it is kept
        and ours discarded, unless `replace` (a forced recomputation).
        """
        stage_dir = self.root / stage
        stage_dir.mkdir(parents=True, exist_ok=True)
        tmp = stage_dir / f".tmp-{key[:16]}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            t0 = time.perf_counter()
            meta = produce(tmp)
            wall = time.perf_counter() - t0
            complete = bool(meta.pop("complete", True)) if isinstance(meta, dict) else True
            files = {p.relative_to(tmp).as_posix(): p.stat().st_size
                     for p in sorted(tmp.rglob("*")) if p.is_file()}
            manifest = {
                "format": FORMAT_VERSION, "stage": stage, "key": key, "complete": complete,
                "created": time.time(), "wall_s": wall, "material": material, "upstream": upstream,
                "files": files, "meta": meta, **(extra or {}),
            }
            # Manifest last: until it exists the folder is not an artifact.
            (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True, allow_nan=True))
            final = self.entry_dir(stage, key)
            if final.exists():
                if not replace and self.get(stage, key) is not None:
                    # Another process finished the same stage first: keep theirs.
                    shutil.rmtree(tmp, ignore_errors=True)
                    return self.get(stage, key)  # type: ignore[return-value]
                self._discard(final)
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return Artifact(stage, key, final, manifest)

    def _discard(self, path: Path) -> None:
        trash = path.with_name(f".trash-{path.name[:16]}-{uuid.uuid4().hex[:8]}")
        try:
            os.replace(path, trash)
        except OSError:
            return
        shutil.rmtree(trash, ignore_errors=True)

    # ---- bookkeeping ------------------------------------------------------------
    def record_run(self, problem_id: str, stage: str, art: Artifact) -> None:
        """Remember the latest key of a stage for a problem (for `status` and `report`)."""
        runs = self.root / "runs"
        runs.mkdir(parents=True, exist_ok=True)
        path = runs / f"{problem_id}.json"
        data = self.runs(problem_id)
        data[stage] = {"key": art.key, "material": art.manifest.get("material", {}),
                       "upstream": art.manifest.get("upstream", {}), "time": time.time()}
        tmp = path.with_suffix(f".{uuid.uuid4().hex[:8]}.tmp")
        tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
        os.replace(tmp, path)

    def runs(self, problem_id: str) -> dict[str, Any]:
        path = self.root / "runs" / f"{problem_id}.json"
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return {}

    def latest(self, stage: str) -> Artifact | None:
        """The most recently created complete artifact of a stage."""
        best: Artifact | None = None
        stage_dir = self.root / stage
        if not stage_dir.is_dir():
            return None
        for p in stage_dir.iterdir():
            if p.name.startswith("."):
                continue
            art = self.get(stage, p.name)
            if art and (best is None or art.manifest["created"] > best.manifest["created"]):
                best = art
        return best

    def remove(self, stage: str, key: str) -> bool:
        path = self.entry_dir(stage, key)
        if path.exists():
            self._discard(path)
            return True
        return False

    def clear(self) -> None:
        if self.root.exists():
            shutil.rmtree(self.root)


def explain_stale(old_material: dict[str, Any], new_material: dict[str, Any],
                  old_upstream: dict[str, str], new_upstream: dict[str, str]) -> list[str]:
    """Human reasons why a stage's key changed: "`horizon` changed", "upstream `forward` changed"."""
    reasons = []
    for name in sorted(set(old_material) | set(new_material)):
        if old_material.get(name) != new_material.get(name):
            old, new = old_material.get(name), new_material.get(name)
            if isinstance(old, dict) and isinstance(new, dict):
                keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
                reasons.extend(f"`{name}.{k}` changed" for k in keys)
            else:
                reasons.append(f"`{name}` changed")
    for name in sorted(set(old_upstream) | set(new_upstream)):
        if old_upstream.get(name) != new_upstream.get(name) and not reasons:
            reasons.append(f"upstream `{name}` changed")
    return reasons or ["format version changed"]
