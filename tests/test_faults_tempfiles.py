"""Temporary files of killed writes: removed at the next start of that run or cache, live ones kept."""

from __future__ import annotations

import os
import shutil
import time

import pytest

from imatcher_core.experiments.datasets import resolve as datasets
from imatcher_core.experiments.io.folders import STALE_UNLOCKED_S, remove_stale, try_lock
from imatcher_core.experiments.testing import tiny_train_config as tiny


def test_remove_stale_only_touches_its_own_pattern(tmp_path):
    for name in (".last.pt.abc123.tmp", ".last.pt.x.tmp", ".model.pt.q.tmp", "last.pt", ".other.tmp", "keep.tmp"):
        (tmp_path / name).write_bytes(b"x" * 10)
    with pytest.warns(UserWarning, match="removed 2 temporary file"):
        removed = remove_stale(tmp_path, ["last.pt"], "killed writes")
    assert sorted(p.name for p in removed) == [".last.pt.abc123.tmp", ".last.pt.x.tmp"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".model.pt.q.tmp", ".other.tmp", "keep.tmp", "last.pt"]
    assert remove_stale(tmp_path, ["absent/last.pt"], "killed writes") == []


def test_a_run_removes_the_temporaries_of_killed_checkpoint_writes(tmp_path):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.train.loop import train

    out, cache = tmp_path / "run", tmp_path / "cache"
    train(tiny(cache, out, stop_after_epochs=1))
    ckpts = out / "checkpoints"
    for i in range(7):  # what a series of kills during torch.save leaves
        (ckpts / f".last.pt.kill{i}.tmp").write_bytes(b"\0" * 1000)
    (out / ".model.pt.kill.tmp").write_bytes(b"\0")
    with pytest.warns(UserWarning, match="removed 8 temporary file"):
        result = train(tiny(cache, out, resume=True))
    assert result.finished
    assert not list(out.rglob("*.tmp"))


def _stale(cache, name, locked: bool | None, age_s: float = 0.0):
    folder = cache / f".synthetic-tudl-{name}"
    (folder / "data").mkdir(parents=True)
    (folder / "data" / "frame.bin").write_bytes(b"x" * 100)
    if locked is not None:
        (folder / ".lock").write_text("")
    if age_s:
        old = time.time() - age_s
        os.utime(folder, (old, old))
    return folder


def test_stale_generation_folders_are_removed_live_ones_kept(tmp_path):
    cache = tmp_path / "cache"
    dead = _stale(cache, "dead", locked=False)
    live = _stale(cache, "live", locked=True)
    old_unlocked = _stale(cache, "old", None, age_s=2 * STALE_UNLOCKED_S)
    young_unlocked = _stale(cache, "young", None)
    other = cache / ".synthetic-mvp-x"
    other.mkdir()
    (other / ".lock").write_text("")
    holder = try_lock(live / ".lock")  # a generation in progress holds its lock
    assert holder is not None
    try:
        with pytest.warns(UserWarning, match="removed 2 temporary folder"):
            removed = remove_stale(cache, ["synthetic-tudl"], "interrupted generations")
    finally:
        os.close(holder)
    assert sorted(removed) == sorted([dead, old_unlocked])
    assert live.exists() and young_unlocked.exists() and other.exists()


def test_generation_cleans_up_first_and_completes(tmp_path):
    cache = tmp_path / "cache"
    dead = _stale(cache, "dead", locked=False)

    def writer(folder):
        folder.mkdir(parents=True)
        (folder / "x.txt").write_text("ok")

    with pytest.warns(UserWarning, match="interrupted synthetic-tudl generations"):
        final = datasets._generate_cached(cache, "synthetic-tudl", {"a": 1}, writer)
    assert not dead.exists() and (final / ".complete").exists() and (final / "x.txt").read_text() == "ok"
    assert sorted(p.name for p in cache.iterdir()) == [final.name]

    def killed(folder):
        folder.mkdir(parents=True)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        datasets._generate_cached(cache, "synthetic-tudl", {"a": 2}, killed)
    assert sorted(p.name for p in cache.iterdir()) == [final.name]  # an exception cleans up itself
    shutil.rmtree(final)
