"""The stage cache: content addressing, atomic writes, corruption handling, locking, status, prune."""

from __future__ import annotations

import multiprocessing as mp
import os
import zipfile

import numpy as np
import pytest

from rpg_cli.cache import FORMAT_VERSION, WorkDir, cache_key, read_artifact
from rpg_cli.errors import CacheLockedError, InputError


def _save(wd: WorkDir, index, stage, params, inputs=None, value=1.0):
    key = cache_key(stage, params, inputs or {})
    art = wd.save(index, stage, key, {"x": np.full(4, value, np.float32)}, {"params": params, "inputs": inputs or {}})
    return key, art


def test_key_depends_on_every_part():
    base = cache_key("encode", {"a": 1}, {"select": "k1"}, {"vae": "w"})
    assert base == cache_key("encode", {"a": 1}, {"select": "k1"}, {"vae": "w"})
    assert base != cache_key("encode", {"a": 2}, {"select": "k1"}, {"vae": "w"})
    assert base != cache_key("encode", {"a": 1}, {"select": "k2"}, {"vae": "w"})
    assert base != cache_key("encode", {"a": 1}, {"select": "k1"}, {"vae": "w2"})
    assert base != cache_key("invert", {"a": 1}, {"select": "k1"}, {"vae": "w"})
    # parameter order does not matter
    assert cache_key("s", {"a": 1, "b": 2}, {}) == cache_key("s", {"b": 2, "a": 1}, {})


def test_save_load_roundtrip_and_name(tmp_path):
    wd = WorkDir(tmp_path).create()
    key, art = _save(wd, 3, "select", {"k": 15})
    assert art.path.name == f"03_select.{key[:12]}.npz"
    back = wd.load(3, "select", key)
    assert back is not None and back.header["params"] == {"k": 15}
    assert back.header["format_version"] == FORMAT_VERSION
    np.testing.assert_array_equal(back["x"], np.ones(4, np.float32))
    assert not list(tmp_path.glob(".*.tmp"))


def test_identical_content_gives_identical_bytes(tmp_path):
    a, b = WorkDir(tmp_path / "a").create(), WorkDir(tmp_path / "b").create()
    ka, pa = _save(a, 0, "segment", {"v": 1})
    kb, pb = _save(b, 0, "segment", {"v": 1})
    assert pa.path.read_bytes() == pb.path.read_bytes()


@pytest.mark.parametrize("damage", ["truncate", "garbage", "version", "stage", "directory"])
def test_damaged_artifact_is_reported_and_treated_as_missing(tmp_path, damage):
    warnings = []
    wd = WorkDir(tmp_path, warn=warnings.append).create()
    key, art = _save(wd, 1, "reconstruct", {"p": 1})
    path = art.path
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    elif damage == "garbage":
        path.write_bytes(b"not a zip")
    elif damage == "version":
        a = read_artifact(path)
        h = dict(a.header, format_version=FORMAT_VERSION + 1)
        from rpg_cli.cache import write_artifact

        write_artifact(path, a.arrays, h)
    elif damage == "stage":
        a = read_artifact(path)
        from rpg_cli.cache import write_artifact

        write_artifact(path, a.arrays, dict(a.header, stage="encode"))
    elif damage == "directory":
        path.unlink()
        path.mkdir()
    assert wd.load(1, "reconstruct", key) is None
    assert len(warnings) == 1 and path.name in warnings[0]
    # recompute works and then loads fine
    _save(wd, 1, "reconstruct", {"p": 1}, value=2.0)
    again = wd.load(1, "reconstruct", key)
    assert again is not None and again["x"][0] == 2.0


def _hold_lock(path, ready, release):
    wd = WorkDir(path).create()
    wd.lock()
    ready.set()
    release.wait(10)
    wd.unlock()


def test_second_run_refuses_while_first_holds_lock(tmp_path):
    ctx = mp.get_context("fork")
    ready, release = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_hold_lock, args=(tmp_path, ready, release))
    p.start()
    try:
        assert ready.wait(10)
        with pytest.raises(CacheLockedError, match="another rpg run"):
            WorkDir(tmp_path).create().lock()
    finally:
        release.set()
        p.join(10)
    wd = WorkDir(tmp_path).create()
    wd.lock()  # free again once the holder exits
    wd.unlock()


def test_lock_dies_with_a_killed_process(tmp_path):
    ctx = mp.get_context("fork")
    ready, release = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_hold_lock, args=(tmp_path, ready, release))
    p.start()
    assert ready.wait(10)
    os.kill(p.pid, 9)
    p.join(10)
    wd = WorkDir(tmp_path).create()
    wd.lock()
    wd.unlock()


def test_status_done_stale_missing_and_prune(tmp_path):
    wd = WorkDir(tmp_path).create()
    k0, _ = _save(wd, 0, "segment", {"a": 1})
    k1, _ = _save(wd, 1, "reconstruct", {"b": 1}, {"segment": k0})
    k2, a2 = _save(wd, 2, "select", {"c": 1}, {"reconstruct": k1})
    chain = [
        {"stage": "segment", "index": 0, "key": k0, "inputs": {}},
        {"stage": "reconstruct", "index": 1, "key": k1, "inputs": {"segment": k0}},
        {"stage": "select", "index": 2, "key": k2, "inputs": {"reconstruct": k1}},
    ]
    wd.record_chain(chain)
    assert [r["state"] for r in wd.status()] == ["done", "done", "done"]
    # an artifact recorded against different inputs is stale
    from rpg_cli.cache import write_artifact

    write_artifact(a2.path, a2.arrays, dict(a2.header, inputs={"reconstruct": "0" * 64}))
    assert [r["state"] for r in wd.status()] == ["done", "done", "stale"]
    a2.path.unlink()
    assert wd.status()[2]["state"] == "missing"
    # an orphan artifact (no chain uses it) is pruned; used ones stay
    korph, orphan = _save(wd, 2, "select", {"c": 2}, {"reconstruct": k1})
    removed = wd.prune()
    assert orphan.path in removed and not orphan.path.exists()
    assert wd.artifact_path(0, "segment", k0).exists()


def test_status_of_a_non_workdir_is_input_error(tmp_path):
    with pytest.raises(InputError, match="not an rpg work directory"):
        WorkDir(tmp_path).status()


def test_write_error_leaves_no_partial_file(tmp_path, monkeypatch):
    wd = WorkDir(tmp_path).create()

    def boom(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(InputError, match="No space left"):
        _save(wd, 0, "segment", {"a": 1})
    assert list(tmp_path.iterdir()) == []
