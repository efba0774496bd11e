"""Content-addressed artifact store.

An artifact lives in `<root>/<stage>/<key>/`, where `key` is the sha256 of
canonical JSON of exactly what the stage reads (its problem sections after
overrides, extra settings, the keys of its upstream artifacts, and
`FORMAT_VERSION`). A stage writes into a temporary folder; the manifest is
written last and the folder is renamed into place, so a run killed at any
point leaves nothing that looks complete. Two writers of the same entry both
compute; the one that loses the rename discards its copy and uses the
winner's (no lock, so a cache on a network filesystem works too). A corrupt
or incomplete entry is a miss, with a warning, never a crash. Temporary
folders left by killed writers are reclaimed by later writers.

The cache owns only what it wrote. Its folder is tagged when diffplan first
writes there (`CACHEDIR.TAG`, the Cache Directory Tagging convention, and
`diffplan-cache.json`); an untagged folder is used only if it is empty or
holds nothing but diffplan's own layout (caches made before the tag), and is
then tagged. Any other folder is refused, and `clean` removes only diffplan's
entries inside a tagged folder, never following a symbolic link.
"""
from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import socket
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

from ..errors import DiffplanError
from ..jsonutil import canonical_json
from ..progress import log
from .fileio import DISK_ERRNOS, write_text
from .registry import STAGES  # each stage has a folder of entries in the cache

__all__ = [
    "FORMAT_VERSION", "ENV_VAR", "MANIFEST", "RUNS_DIR", "TAG_FILE", "MARKER_FILE", "TAG_TEXT",
    "STALE_AFTER_S", "CacheError", "default_root", "stage_key", "Artifact", "Cache", "explain_stale",
]

#: Bump when the layout or meaning of any artifact changes: every key changes.
FORMAT_VERSION = 1
ENV_VAR = "DIFFPLAN_CACHE_DIR"
MANIFEST = "manifest.json"

RUNS_DIR = "runs"
TAG_FILE = "CACHEDIR.TAG"
MARKER_FILE = "diffplan-cache.json"
TAG_TEXT = ("Signature: 8a477f597d28d172789f06886806bc55\n"
            "# This file is a cache directory tag created by diffplan.\n"
            "# For information about cache directory tags, see https://bford.info/cachedir/\n")
#: A temporary or discarded entry: `.tmp-<key16>-<host>-<pid>-<rand>` / `.trash-...`.
_SCRATCH = re.compile(r"^\.(tmp|trash)-[0-9A-Za-z_-]*?-(?P<host>[0-9a-f]{8})-(?P<pid>\d+)-[0-9a-f]{8}$")
_KEY = re.compile(r"^[0-9a-f]{64}$")  # a stage key, as the pipeline makes them
# the temporary file `_write_tag` writes a tag through before renaming it into place
_TAG_TMP = re.compile(r"^\.(%s|%s)\.[0-9a-f]{8}\.tmp$" % (re.escape(TAG_FILE), re.escape(MARKER_FILE)))
#: A scratch folder of another machine (or an unparsable one) is reclaimed after this long.
STALE_AFTER_S = 24 * 3600
_HOST = hashlib.sha256(socket.gethostname().encode()).hexdigest()[:8]


class CacheError(DiffplanError):
    """The cache folder cannot be used: not diffplan's, full, read-only."""


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextmanager
def _disk_errors(where: Path) -> Iterator[None]:
    """A full disk or a read-only folder under `where` becomes a one-line `CacheError`."""
    try:
        yield
    except OSError as exc:
        if exc.errno not in DISK_ERRNOS:
            raise
        full = exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
        what = "free some space, or pass" if full else "pass"
        raise CacheError(f"cannot write the cache at {where}: {exc.strerror or exc} "
                         f"(errno {exc.errno}); {what} --cache-dir (or set ${ENV_VAR}) to a "
                         f"{'folder on a larger disk' if full else 'writable folder'}") from exc


def default_root() -> Path:
    return Path(os.environ.get(ENV_VAR) or ".diffplan")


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
    """The content-addressed artifact store: one folder per stage, one entry per key.

    An entry is written into a scratch folder and renamed into place, so a killed run never
    leaves a half artifact; a corrupt entry is a miss. diffplan only writes, cleans and
    adopts folders it tagged (CACHEDIR.TAG), never a folder of user files.

    Args:
        root: the cache folder (default `./.diffplan`, or `$DIFFPLAN_CACHE_DIR`).
    """

    def __init__(self, root: Path | str | None = None):
        # absolute, so printed artifact paths work from anywhere in a pipeline
        self.root = (Path(root) if root is not None else default_root()).absolute()
        self._claimed = False

    # ---- ownership --------------------------------------------------------------
    def is_tagged(self) -> bool:
        """The folder carries diffplan's marker (written when diffplan first wrote there)."""
        try:
            doc = json.loads((self.root / MARKER_FILE).read_text())
        except (OSError, ValueError):
            return False
        return isinstance(doc, dict) and doc.get("tool") == "diffplan"

    def foreign_content(self) -> str | None:
        """The first thing in the (untagged) folder that diffplan did not write, or None."""
        try:
            names = sorted(os.listdir(self.root))
        except FileNotFoundError:
            return None
        for name in names:
            path = self.root / name
            if name in (TAG_FILE, MARKER_FILE) and path.is_file() and not path.is_symlink():
                if name == TAG_FILE and not self._is_our_tag(path):
                    return f"{name} (another program's cache tag)"
                continue
            if _TAG_TMP.match(name) and not path.is_symlink() and (path.is_file() or not path.exists()):
                # another diffplan process tagging the folder this instant (`_write_tag`), or one that
                # has just renamed it into place since the listing
                continue
            if name not in (*STAGES, RUNS_DIR) or path.is_symlink() or not path.is_dir():
                return name
            for child in sorted(os.listdir(path)):
                cpath = path / child
                if cpath.is_symlink():
                    return f"{name}/{child}"
                if name == RUNS_DIR:
                    if not (cpath.is_file() and (child.endswith(".json") or child.endswith(".tmp"))):
                        return f"{name}/{child}"
                elif not cpath.is_dir() or not (_KEY.match(child) or child.startswith((".tmp-", ".trash-"))):
                    return f"{name}/{child}"
        return None

    @staticmethod
    def _is_our_tag(path: Path) -> bool:
        try:
            return "diffplan" in path.read_text(errors="replace")
        except OSError:
            return False

    def require_owned(self, action: str) -> None:
        """Refuse (`CacheError`) to `action` in a folder that is neither tagged nor diffplan's layout."""
        if self.root.exists() and not self.is_tagged():
            foreign = self.foreign_content()
            if foreign is not None:
                raise CacheError(f"refusing to {action} {self.root}: it is not a diffplan cache (no "
                                 f"{MARKER_FILE}, and it holds {foreign!r}, which diffplan did not write)")

    def claim(self) -> None:
        """Make sure the folder is diffplan's before writing into it (tag it if it is new)."""
        if self._claimed:
            return
        with _disk_errors(self.root):
            if not self.is_tagged():
                if self.root.exists() and not self.root.is_dir():
                    raise CacheError(f"cache folder {self.root} is a file, not a folder; pass --cache-dir "
                                     f"a folder diffplan may own")
                foreign = self.foreign_content()
                if foreign is not None:
                    raise CacheError(
                        f"refusing to use {self.root} as the cache: it holds {foreign!r}, which diffplan did "
                        f"not write, and no {MARKER_FILE}; pass --cache-dir (or set ${ENV_VAR}) to a new or "
                        f"empty folder, which diffplan then tags as its own")
                self.root.mkdir(parents=True, exist_ok=True)
                self._write_tag()
        self._claimed = True

    def _write_tag(self) -> None:
        for name, text in ((TAG_FILE, TAG_TEXT),
                           (MARKER_FILE, json.dumps({"tool": "diffplan", "format": FORMAT_VERSION}) + "\n")):
            tmp = self.root / f".{name}.{uuid.uuid4().hex[:8]}.tmp"
            write_text(tmp, text)
            os.replace(tmp, self.root / name)

    # ---- lookup ---------------------------------------------------------------
    def entry_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def get(self, stage: str, key: str, *, allow_incomplete: bool = False) -> Artifact | None:
        """The artifact, or None on a miss (absent, corrupt, or incomplete)."""
        path = self.entry_dir(stage, key)
        if not path.exists():
            return None
        manifest, problem = self._validate(path)
        if problem:
            log(f"warning: ignoring corrupt cache entry {path} ({problem}); it will be recomputed")
            return None
        art = Artifact(stage, key, path, manifest)
        if not art.complete and not allow_incomplete:
            return None
        return art

    @staticmethod
    def _validate(path: Path) -> tuple[dict[str, Any], str | None]:
        """(the manifest, None) for a sound entry, or (whatever was read, what is wrong)."""
        try:
            manifest = json.loads((path / MANIFEST).read_text())
        except FileNotFoundError:
            return {}, "no manifest"
        except (OSError, ValueError) as exc:
            return {}, f"unreadable manifest: {exc}"
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_VERSION:
            return {}, "unknown manifest format"
        files = manifest.get("files", {})
        if not isinstance(files, dict):
            return manifest, "unknown manifest format"
        for name, size in files.items():
            f = path / name
            if not f.is_file() or f.stat().st_size != size:
                return manifest, f"file {name} missing or truncated"
        digests = manifest.get("sha256", {})  # entries written before the digests have sizes only
        for name, digest in (digests.items() if isinstance(digests, dict) else ()):
            try:
                if _sha256(path / name) != digest:
                    return manifest, f"file {name} does not match its checksum"
            except OSError as exc:
                return manifest, f"file {name} unreadable: {exc}"
        return manifest, None

    # ---- writing --------------------------------------------------------------
    def put(self, stage: str, key: str, material: dict[str, Any], upstream: dict[str, str],
            produce: Callable[[Path], dict[str, Any]], *, extra: dict[str, Any] | None = None,
            replace: bool = False) -> Artifact:
        """Run `produce(tmpdir) -> meta` and move the result into place atomically.

        If a complete entry appeared meanwhile (a concurrent writer), it is kept
        and ours discarded, unless `replace` (a forced recomputation). A full disk
        or a read-only folder raises `CacheError` and leaves no entry.
        """
        self.claim()
        stage_dir = self.root / stage
        with _disk_errors(stage_dir):
            stage_dir.mkdir(parents=True, exist_ok=True)
            self.reclaim(stage_dir)
            tmp = stage_dir / f".tmp-{key[:16]}-{_HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
            tmp.mkdir()
            try:  # the stage's own writes fail here too: they all go through fileio
                t0 = time.perf_counter()
                meta = produce(tmp)
                wall = time.perf_counter() - t0
                complete = bool(meta.pop("complete", True)) if isinstance(meta, dict) else True
                paths = [p for p in sorted(tmp.rglob("*")) if p.is_file()]
                files = {p.relative_to(tmp).as_posix(): p.stat().st_size for p in paths}
                digests = {p.relative_to(tmp).as_posix(): _sha256(p) for p in paths}
                manifest = {
                    "format": FORMAT_VERSION, "stage": stage, "key": key, "complete": complete,
                    "created": time.time(), "wall_s": wall, "material": material, "upstream": upstream,
                    "files": files, "sha256": digests, "meta": meta, **(extra or {}),
                }
                # Manifest last: until it exists the folder is not an artifact.
                write_text(tmp / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True, allow_nan=True))
                theirs = self._move_into_place(tmp, stage, key, replace)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        return theirs or Artifact(stage, key, self.entry_dir(stage, key), manifest)

    def _move_into_place(self, tmp: Path, stage: str, key: str, replace: bool) -> Artifact | None:
        """Rename `tmp` to the entry; return the winner's artifact if another writer got there first."""
        final = self.entry_dir(stage, key)
        for _ in range(8):
            if final.exists():
                theirs = None if replace else self.get(stage, key)
                if theirs is not None:
                    # Another process finished the same stage first: keep theirs.
                    shutil.rmtree(tmp, ignore_errors=True)
                    return theirs
                self._discard(final)
            try:
                os.replace(tmp, final)
                return None
            except OSError as exc:
                # The other writer renamed its entry into place between our check and our rename
                # (a non-empty folder cannot be replaced): look again.
                if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                    raise
        raise CacheError(f"could not move the {stage} entry {key[:12]} into place: other writers kept "
                         f"replacing it; try again")

    def reclaim(self, stage_dir: Path) -> int:
        """Remove scratch folders of writers that are gone (killed): this machine's dead pids, and
        anything older than a day. Returns how many were removed."""
        n = 0
        try:
            names = os.listdir(stage_dir)
        except OSError:
            return 0
        now = time.time()
        for name in names:
            if not name.startswith((".tmp-", ".trash-")):
                continue
            path = stage_dir / name
            if path.is_symlink() or not path.is_dir():
                continue
            m = _SCRATCH.match(name)
            try:
                old = now - path.stat().st_mtime > STALE_AFTER_S
            except OSError:
                continue
            if m and m["host"] == _HOST:
                dead = not _pid_alive(int(m["pid"]))
            else:
                dead = old
            if dead:
                shutil.rmtree(path, ignore_errors=True)
                n += 1
        return n

    def _discard(self, path: Path) -> None:
        trash = path.with_name(f".trash-{path.name[:16]}-{_HOST}-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        try:
            os.replace(path, trash)
        except OSError:
            return
        shutil.rmtree(trash, ignore_errors=True)

    # ---- bookkeeping ------------------------------------------------------------
    def record_run(self, problem_id: str, stage: str, art: Artifact) -> None:
        """Remember the latest key of a stage for a problem (for `status` and `report`)."""
        self.claim()
        runs = self.root / RUNS_DIR
        path = runs / f"{problem_id}.json"
        data = self.runs(problem_id)
        data[stage] = {"key": art.key, "material": art.manifest.get("material", {}),
                       "upstream": art.manifest.get("upstream", {}), "time": time.time()}
        tmp = path.with_suffix(f".{uuid.uuid4().hex[:8]}.tmp")
        with _disk_errors(runs):
            try:
                runs.mkdir(parents=True, exist_ok=True)
                write_text(tmp, json.dumps(data, indent=1, sort_keys=True))
                os.replace(tmp, path)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise

    def runs(self, problem_id: str) -> dict[str, Any]:
        path = self.root / RUNS_DIR / f"{problem_id}.json"
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) else {}

    def latest(self, stage: str) -> Artifact | None:
        """The most recently created complete artifact of a stage.

        Candidates are ordered by their manifests' creation time, and only the newest ones are
        validated (checksums) until one holds: not every entry's files are read.
        """
        stage_dir = self.root / stage
        if not stage_dir.is_dir():
            return None
        created = []
        for p in stage_dir.iterdir():
            if p.name.startswith(".") or p.is_symlink():
                continue
            try:
                created.append((float(json.loads((p / MANIFEST).read_text())["created"]), p.name))
            except (OSError, ValueError, KeyError, TypeError):
                continue  # no readable manifest: not an artifact
        for _, key in sorted(created, reverse=True):
            art = self.get(stage, key)
            if art is not None:
                return art
        return None

    def remove(self, stage: str, key: str) -> bool:
        path = self.entry_dir(stage, key)
        if path.is_symlink():
            return False
        if path.exists():
            self._discard(path)
            return True
        return False

    def clear(self) -> int:
        """Remove every diffplan entry (and scratch folder) in the cache; return how many.

        Only in a tagged folder, or an untagged one that holds diffplan's layout and nothing
        else; anything else is refused with `CacheError`. Symbolic links are never followed,
        and files diffplan did not write are left where they are.
        """
        if not self.root.exists():
            return 0
        self.require_owned("clean")
        n = 0
        for name in (*STAGES, RUNS_DIR):
            folder = self.root / name
            if folder.is_symlink() or not folder.is_dir():
                continue
            for child in sorted(folder.iterdir()):
                if child.is_symlink():
                    continue
                if name == RUNS_DIR:
                    if child.is_file() and child.name.endswith((".json", ".tmp")):
                        child.unlink()
                    continue
                scratch = child.name.startswith((".tmp-", ".trash-"))
                if child.is_dir() and (scratch or (child / MANIFEST).is_file()):
                    shutil.rmtree(child)  # never follows a link inside it
                    n += 0 if scratch else 1
            try:
                folder.rmdir()  # only if nothing else is left in it
            except OSError:
                pass
        return n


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
