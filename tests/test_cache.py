"""The artifact store: keys, atomic writes, corrupt entries, concurrent writers."""
from __future__ import annotations

import json
import multiprocessing as mp
from pathlib import Path

import numpy as np
import pytest

from diffplan.cache import MANIFEST, Cache, explain_stale, stage_key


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
