"""The artifact store: keys, atomic writes, corrupt entries, concurrent writers."""
from __future__ import annotations

import json
import multiprocessing as mp
from pathlib import Path

import numpy as np
import pytest

from diffplan.pipeline.cache import MANIFEST, Cache, explain_stale, stage_key


def _write_array(out: Path, value: float = 1.0) -> dict:
    np.save(out / "a.npy", np.full((100, 3), value, dtype=np.float32))
    return {"value": value}


def test_key_is_canonical_and_chained():
    a = stage_key("forward", {"horizon": 5.0, "dt": 0.05}, {})
    b = stage_key("forward", {"dt": 0.05, "horizon": 5.0}, {})
    assert a == b  # key order does not matter
    assert a != stage_key("forward", {"horizon": 6.0, "dt": 0.05}, {})
    assert stage_key("train", {}, {"forward": a}) != stage_key("train", {}, {"forward": "0" * 64})
    assert a != stage_key("train", {"horizon": 5.0, "dt": 0.05}, {})  # the stage name counts


def test_put_then_get(tmp_path):
    cache = Cache(tmp_path)
    art = cache.put("forward", "k1", {"x": 1}, {}, _write_array)
    assert art.meta == {"value": 1.0}
    got = cache.get("forward", "k1")
    assert got is not None and got.meta == {"value": 1.0}
    assert np.load(got.path / "a.npy").shape == (100, 3)
    assert json.loads((got.path / MANIFEST).read_text())["files"]["a.npy"] > 0


def test_failed_stage_leaves_nothing(tmp_path):
    cache = Cache(tmp_path)

    def boom(out: Path) -> dict:
        _write_array(out)
        raise RuntimeError("killed half way")

    with pytest.raises(RuntimeError):
        cache.put("forward", "k1", {}, {}, boom)
    assert cache.get("forward", "k1") is None
    assert list((tmp_path / "forward").iterdir()) == []  # no temporary folder left behind


def test_corrupt_entries_are_misses(tmp_path, capsys):
    cache = Cache(tmp_path)
    art = cache.put("forward", "k1", {}, {}, _write_array)
    # truncated data file
    (art.path / "a.npy").write_bytes(b"\x93NUMPY")
    assert cache.get("forward", "k1") is None
    assert "corrupt cache entry" in capsys.readouterr().err
    # unreadable manifest
    art = cache.put("forward", "k2", {}, {}, _write_array)
    (art.path / MANIFEST).write_text("{not json")
    assert cache.get("forward", "k2") is None
    # no manifest at all (a killed writer's folder renamed by hand)
    (tmp_path / "forward" / "k3").mkdir()
    assert cache.get("forward", "k3") is None
    # and the corrupt entry is replaced by a fresh put
    assert cache.put("forward", "k1", {}, {}, _write_array).meta == {"value": 1.0}
    assert cache.get("forward", "k1") is not None


def test_incomplete_artifact_is_a_miss_unless_asked(tmp_path):
    cache = Cache(tmp_path)
    cache.put("train", "k", {}, {}, lambda out: {"complete": False, "epoch": 3})
    assert cache.get("train", "k") is None
    art = cache.get("train", "k", allow_incomplete=True)
    assert art is not None and not art.complete and art.meta["epoch"] == 3


def _racer(root: str, value: float) -> None:
    Cache(root).put("forward", "same", {}, {}, lambda out: _write_array(out, value))


def test_concurrent_writers_do_not_corrupt(tmp_path):
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_racer, args=(str(tmp_path), float(i))) for i in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    art = Cache(tmp_path).get("forward", "same")
    assert art is not None
    arr = np.load(art.path / "a.npy")
    assert np.all(arr == art.meta["value"])  # one writer's files and manifest, never a mix
    assert [p.name for p in (tmp_path / "forward").iterdir()] == ["same"]


def test_explain_stale_names_the_changed_section():
    old = {"horizon": 5.0, "forward": {"particles": 100, "seed": 0}}
    new = {"horizon": 6.0, "forward": {"particles": 100, "seed": 1}}
    assert explain_stale(old, new, {}, {}) == ["`forward.seed` changed", "`horizon` changed"]
    assert explain_stale(old, old, {"forward": "a"}, {"forward": "b"}) == ["upstream `forward` changed"]


def test_forced_put_replaces_a_valid_entry(tmp_path):
    cache = Cache(tmp_path)
    cache.put("report", "k", {}, {}, lambda out: _write_array(out, 1.0))
    cache.put("report", "k", {}, {}, lambda out: _write_array(out, 2.0))  # concurrent-writer rule: keep first
    assert cache.get("report", "k").meta == {"value": 1.0}
    cache.put("report", "k", {}, {}, lambda out: _write_array(out, 3.0), replace=True)
    art = cache.get("report", "k")
    assert art.meta == {"value": 3.0} and np.all(np.load(art.path / "a.npy") == 3.0)


# ---------------------------------------------------------------- ownership: the cache owns only what it wrote
from diffplan.pipeline.cache import MARKER_FILE, TAG_FILE, CacheError  # noqa: E402

KEY = "ab" * 32  # a key of the pipeline's shape (64 hex digits)


def _user_folder(root: Path) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / "my_problem.yaml").write_text("horizon: 5\n")
    (root / "notes").mkdir()
    (root / "notes" / "ideas.txt").write_text("keep me\n")
    return root


def _tree(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): (p.read_bytes() if p.is_file() else None)
            for p in sorted(root.rglob("*"))}


def test_a_new_cache_is_tagged(tmp_path):
    cache = Cache(tmp_path / "c")
    cache.put("forward", KEY, {}, {}, _write_array)
    tag = (tmp_path / "c" / TAG_FILE).read_text()
    assert tag.startswith("Signature: 8a477f597d28d172789f06886806bc55")  # the CACHEDIR.TAG convention
    assert json.loads((tmp_path / "c" / MARKER_FILE).read_text())["tool"] == "diffplan"
    assert cache.is_tagged()


def test_a_folder_with_user_files_is_refused_and_left_alone(tmp_path):
    root = _user_folder(tmp_path / "home")
    before = _tree(root)
    cache = Cache(root)
    with pytest.raises(CacheError, match="my_problem.yaml"):
        cache.clear()
    with pytest.raises(CacheError, match="diffplan did not write"):
        cache.put("forward", KEY, {}, {}, _write_array)
    assert _tree(root) == before  # not one file added or removed


def test_clean_removes_only_diffplan_entries_and_never_follows_links(tmp_path):
    outside = _user_folder(tmp_path / "outside")
    before_outside = _tree(outside)
    cache = Cache(tmp_path / "c")
    cache.put("forward", KEY, {}, {}, _write_array)
    cache.put("train", "cd" * 32, {}, {}, _write_array)
    # things diffplan did not write, inside its tagged folder
    (tmp_path / "c" / "README.txt").write_text("mine\n")
    (tmp_path / "c" / "forward" / "link").symlink_to(outside, target_is_directory=True)
    (tmp_path / "c" / "train" / ("cd" * 32) / "extra").write_text("x")
    (tmp_path / "c" / "runs").mkdir()
    (tmp_path / "c" / "runs" / "other.txt").write_text("mine too\n")
    assert cache.clear() == 2
    left = _tree(tmp_path / "c")
    assert "README.txt" in left and "runs/other.txt" in left and "forward/link" in left
    assert not (tmp_path / "c" / "forward" / KEY).exists() and not (tmp_path / "c" / "train").exists()
    assert _tree(outside) == before_outside


def test_an_untagged_cache_of_diffplan_layout_is_adopted(tmp_path):
    # a cache written before the tag existed: only stage folders of keys and runs/*.json
    root = tmp_path / "old"
    Cache(root).put("forward", KEY, {}, {}, _write_array)
    (root / TAG_FILE).unlink()
    (root / MARKER_FILE).unlink()
    (root / "runs").mkdir()
    (root / "runs" / "p-1234abcd.json").write_text("{}")
    cache = Cache(root)
    assert not cache.is_tagged() and cache.foreign_content() is None
    assert cache.get("forward", KEY) is not None  # still readable
    cache.put("check", "ef" * 32, {}, {}, _write_array)
    assert cache.is_tagged()  # tagged on first use
    assert cache.clear() == 2


def test_a_folder_another_process_is_tagging_this_instant_is_not_refused(tmp_path):
    # a concurrent writer's tag, written but not yet renamed into place, is diffplan's own (the
    # race test_concurrent_writers_do_not_corrupt once lost); a file of that name pattern with
    # another tag's name, or another suffix, is still the user's
    root = tmp_path / "c"
    root.mkdir()
    (root / f".{TAG_FILE}.0123abcd.tmp").write_text("Signature: ...")
    cache = Cache(root)
    assert cache.foreign_content() is None
    cache.put("forward", KEY, {}, {}, _write_array)
    assert cache.is_tagged()
    other = tmp_path / "d"
    other.mkdir()
    (other / ".OTHER.TAG.0123abcd.tmp").write_text("x")
    assert Cache(other).foreign_content() == ".OTHER.TAG.0123abcd.tmp"


def test_a_tag_renamed_into_place_between_the_listing_and_the_look_is_not_refused(tmp_path, monkeypatch):
    """The listing shows another process's tag temp file, which it renames before this one looks at
    it (a sweep's runs tagging one fresh cache at once: 1 of 5 failed so): still diffplan's own."""
    import diffplan.pipeline.cache as cache_mod

    root = tmp_path / "c"
    root.mkdir()
    gone = f".{MARKER_FILE}.0123abcd.tmp"
    real = os.listdir
    monkeypatch.setattr(cache_mod.os, "listdir", lambda p: [*real(p), gone] if Path(p) == root else real(p))
    assert Cache(root).foreign_content() is None
    Cache(root).claim()
    assert Cache(root).is_tagged()


def test_a_cache_root_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(CacheError, match="is a file"):
        Cache(tmp_path / "f").put("forward", KEY, {}, {}, _write_array)
    assert (tmp_path / "f").read_text() == "x"


# ---------------------------------------------------------------- concurrency
def test_losing_the_rename_race_keeps_the_winners_entry(tmp_path, monkeypatch):
    """Writer B finishes between writer A's `final.exists()` check and A's rename: A must not
    raise (before: OSError ENOTEMPTY), must discard its copy and return B's entry."""
    import diffplan.pipeline.cache as cache_mod

    real_replace = os.replace
    state = {"raced": False}

    def replace_after_b(src, dst):
        if not state["raced"] and Path(dst).name == "same":
            state["raced"] = True  # B wins the race here, inside A's check-then-rename window
            Cache(tmp_path).put("forward", "same", {}, {}, lambda out: _write_array(out, 2.0))
        return real_replace(src, dst)

    monkeypatch.setattr(cache_mod.os, "replace", replace_after_b)
    art = Cache(tmp_path).put("forward", "same", {}, {}, lambda out: _write_array(out, 1.0))
    assert state["raced"]
    assert art.meta == {"value": 2.0}  # B's entry, returned to A
    got = Cache(tmp_path).get("forward", "same")
    assert got is not None and np.all(np.load(got.path / "a.npy") == 2.0)
    assert [p.name for p in (tmp_path / "forward").iterdir()] == ["same"]  # A's copy discarded


def _overlapping_racer(root: str, value: float, barrier) -> None:
    def produce(out: Path) -> dict:
        meta = _write_array(out, value)
        barrier.wait(30)  # both writers have computed: their renames overlap
        return meta

    Cache(root).put("forward", "same", {}, {}, produce)


def test_two_real_writers_that_overlap_both_succeed(tmp_path):
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(2)
    procs = [ctx.Process(target=_overlapping_racer, args=(str(tmp_path), float(i), barrier)) for i in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert [p.exitcode for p in procs] == [0, 0]
    art = Cache(tmp_path).get("forward", "same")
    assert art is not None and np.all(np.load(art.path / "a.npy") == art.meta["value"])
    assert [p.name for p in (tmp_path / "forward").iterdir()] == ["same"]


def test_scratch_folders_of_dead_writers_are_reclaimed(tmp_path):
    import diffplan.pipeline.cache as cache_mod

    cache = Cache(tmp_path)
    cache.put("forward", KEY, {}, {}, _write_array)
    dead = subprocess_dead_pid()
    stage = tmp_path / "forward"
    stale = stage / f".tmp-{KEY[:16]}-{cache_mod._HOST}-{dead}-0123abcd"
    live = stage / f".tmp-{KEY[:16]}-{cache_mod._HOST}-{os.getpid()}-0123abcd"
    foreign_old = stage / f".tmp-{KEY[:16]}-ffffffff-{dead}-0123abcd"
    foreign_new = stage / f".tmp-{KEY[:16]}-eeeeeeee-{dead}-0123abcd"
    for p in (stale, live, foreign_old, foreign_new):
        p.mkdir()
        (p / "a.npy").write_bytes(b"partial")
    os.utime(foreign_old, (0, 0))  # another machine's, a day old: reclaimed by age
    cache.put("forward", "cd" * 32, {}, {}, _write_array)
    names = {p.name for p in stage.iterdir()}
    assert stale.name not in names and foreign_old.name not in names
    assert live.name in names and foreign_new.name in names  # a running writer's folder is never touched


def subprocess_dead_pid() -> int:
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


# ---------------------------------------------------------------- faults: full disk, read-only folder, garbage
import errno  # noqa: E402
import os  # noqa: E402


class _FullDisk:
    """A file that takes `budget` bytes and then fails as a full disk does (ENOSPC)."""

    def __init__(self, path, budget: list):
        self._f = open(path, "wb")
        self._budget = budget

    def write(self, data) -> int:
        n = len(data)
        if n > self._budget[0]:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self._f.name))
        self._budget[0] -= n
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()


@pytest.mark.parametrize("budget", [0, 200, 2000, 2700])  # in a.npy, in b.npy, in the manifest
def test_a_full_disk_leaves_no_entry_and_says_so(tmp_path, monkeypatch, budget):
    import diffplan.pipeline.fileio as fileio

    Cache(tmp_path).claim()  # the tag is written before the disk fills
    left = [budget]
    monkeypatch.setattr(fileio, "_open", lambda path: _FullDisk(path, left))

    def produce(out: Path) -> dict:
        fileio.save_npy(out / "a.npy", np.ones((100, 3), np.float32))  # 1328 bytes
        fileio.save_npy(out / "b.npy", np.ones((100, 3), np.float32))
        return {}

    with pytest.raises(CacheError, match="No space left on device"):
        Cache(tmp_path).put("forward", KEY, {}, {}, produce)
    assert Cache(tmp_path).get("forward", KEY) is None
    assert list((tmp_path / "forward").iterdir()) == []
    monkeypatch.undo()
    assert Cache(tmp_path).put("forward", KEY, {}, {}, produce).complete  # the next run recovers


def test_a_file_replaced_on_a_full_disk_keeps_its_old_text_and_no_scratch(tmp_path, monkeypatch):
    """fileio.replace_text (reports, sidecars, `init`): written whole or not at all."""
    import diffplan.pipeline.fileio as fileio

    path = tmp_path / "report.html"
    path.write_text("old")
    monkeypatch.setattr(fileio, "_open", lambda p: _FullDisk(p, [10]))
    with pytest.raises(OSError, match="No space left on device"):
        fileio.replace_text(path, "new text longer than ten bytes")
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["report.html"]
    monkeypatch.undo()
    fileio.replace_text(path, "new")
    assert path.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["report.html"]


def test_a_read_only_cache_folder_is_one_clear_error(tmp_path, monkeypatch):
    import diffplan.pipeline.fileio as fileio

    def read_only(path):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))

    monkeypatch.setattr(fileio, "_open", read_only)
    with pytest.raises(CacheError, match="Read-only file system"):
        Cache(tmp_path / "c").put("forward", KEY, {}, {}, _write_array)
    assert not any(p.name.startswith(".tmp-") for p in (tmp_path / "c").rglob("*"))


def test_the_disk_is_reserved_before_a_large_array_is_written(tmp_path, monkeypatch):
    import diffplan.pipeline.fileio as fileio

    calls = []

    def no_room(f, nbytes):
        calls.append(nbytes)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(fileio, "_reserve", no_room)
    with pytest.raises(OSError, match="No space"):
        fileio.NpyWriter(tmp_path / "p.npy", (4, 10, 3), np.float32)
    assert calls and calls[0] > 4 * 10 * 3 * 4  # the whole file, header included
    monkeypatch.undo()
    with fileio.NpyWriter(tmp_path / "p.npy", (4, 10, 3), np.float32) as w:
        for k in range(4):
            w.write(k, np.full((10, 3), k, np.float32))
    arr = np.load(tmp_path / "p.npy", allow_pickle=False)
    assert arr.shape == (4, 10, 3) and np.all(arr[:, 0, 0] == np.arange(4))


@pytest.mark.parametrize("name,garbage", [("a.npy", "same-size"), ("manifest.json", "truncated")])
def test_garbage_of_the_same_size_is_a_miss(tmp_path, capsys, name, garbage):
    cache = Cache(tmp_path)
    art = cache.put("forward", KEY, {}, {}, _write_array)
    f = art.path / name
    data = f.read_bytes()
    f.write_bytes(bytes(len(data)) if garbage == "same-size" else data[: len(data) // 2])
    assert cache.get("forward", KEY) is None
    assert "corrupt cache entry" in capsys.readouterr().err


# ---------------------------------------------------------------- sizes beyond the machine
def test_sizes_are_refused_before_allocating_naming_the_option_and_the_estimate(tmp_path):
    from diffplan.errors import SizeError
    from diffplan.pipeline.sizes import estimate, preflight
    from diffplan.problem.loader import load_problem

    root = Path(__file__).resolve().parent / "problems" / "integrator2d.yaml"
    p = load_problem(root, ["forward.particles=1000", "forward.snapshots=11"])
    est = estimate("forward", p)
    assert est.disk == 11 * 1000 * 2 * 4  # K x N x d float32: particles.npy without its header
    assert est.memory == 1000 * 2 * 32
    preflight("forward", p, tmp_path, memory=est.memory, disk=est.disk)  # exactly enough: accepted
    with pytest.raises(SizeError, match=r"forward.particles.*64 kB|forward.particles.*0.064 MB"):
        preflight("forward", p, tmp_path, memory=est.memory - 1, disk=10**12)
    with pytest.raises(SizeError, match=r"on disk.*--cache-dir"):
        preflight("forward", p, tmp_path, memory=10**12, disk=est.disk - 1)
    big = load_problem(root, ["rollout.particles=100000000"])
    with pytest.raises(SizeError, match="rollout.particles"):
        preflight("rollout", big, tmp_path, memory=10**9, disk=10**12)
    kl = load_problem(root, ["train.algorithm=kl", "train.particles=100000000"])
    with pytest.raises(SizeError, match="train.particles"):
        preflight("train", kl, tmp_path, memory=10**9, disk=10**12)


def test_latest_is_the_newest_valid_entry_and_skips_a_damaged_one(tmp_path, capsys):
    cache = Cache(tmp_path)
    old = cache.put("rollout", "aa" * 32, {}, {}, lambda out: _write_array(out, 1.0))
    new = cache.put("rollout", "bb" * 32, {}, {}, lambda out: _write_array(out, 2.0))
    assert new.manifest["created"] > old.manifest["created"]
    assert cache.latest("rollout").key == new.key
    (new.path / "a.npy").write_bytes(bytes((new.path / "a.npy").stat().st_size))  # damaged, same size
    assert cache.latest("rollout").key == old.key
    assert "corrupt cache entry" in capsys.readouterr().err
