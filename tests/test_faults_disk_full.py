"""A full disk and the modes of result files: reruns that cannot leave a mix, lock files that name themselves."""

from __future__ import annotations

import errno
import json
import os
import stat
from pathlib import Path

import pytest

from imatcher_core.experiments.io import atomic
from imatcher_core.experiments.io.folders import LOCK_NAME, folder_lock, move_aside
from imatcher_core.experiments.testing import tiny_train_config as tiny


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture
def umask():
    def set_to(mask: int) -> None:
        os.umask(mask)

    saved = os.umask(0o022)
    yield set_to
    os.umask(saved)


# ------------------------------------------------------------------------------------------ file modes


@pytest.mark.parametrize(("mask", "mode"), [(0o022, 0o644), (0o027, 0o640), (0o002, 0o664)])
def test_new_result_files_get_the_mode_the_umask_gives(tmp_path, umask, mask, mode):
    import torch

    from imatcher_core.experiments.io.checkpoint import atomic_torch_save

    umask(mask)
    assert _mode(atomic.atomic_write_text(tmp_path / "table.md", "x")) == mode
    assert _mode(atomic.atomic_write_json(tmp_path / "sub" / "results.json", {})) == mode
    assert _mode(atomic_torch_save({"a": torch.zeros(2)}, tmp_path / "model.pt")) == mode
    plain = tmp_path / "plain.txt"
    plain.write_text("as open() makes it")
    assert _mode(plain) == mode


@pytest.mark.parametrize("mode", [0o600, 0o664, 0o444])
def test_a_file_written_over_keeps_its_mode(tmp_path, umask, mode):
    path = atomic.atomic_write_text(tmp_path / "results.json", "old")
    path.chmod(mode)
    atomic.atomic_write_text(path, "new")
    assert path.read_text() == "new" and _mode(path) == mode


# ------------------------------------------------------------------------------------------ the lock file


def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


@pytest.mark.parametrize("call", ["open", "pwrite"])
def test_no_space_for_the_lock_names_it_and_leaves_no_lock_file(tmp_path, monkeypatch, call):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "table.md").write_text("finished\n")
    if call == "open":
        real = os.open

        def fake_open(p, *a, **k):
            return _no_space() if str(p).endswith(LOCK_NAME) else real(p, *a, **k)

        monkeypatch.setattr(os, "open", fake_open)
    else:
        monkeypatch.setattr(os, "pwrite", _no_space)
    with pytest.raises(atomic.FileWriteError) as err, folder_lock(folder, "imatcher compare"):
        pytest.fail("the lock was taken")
    monkeypatch.undo()
    assert str(err.value) == (f"[Errno {errno.ENOSPC}] could not write {folder / LOCK_NAME}: no space left on the "
                              f"device (nothing in {folder} was changed, no lock file left)")  # fmt: skip
    assert sorted(p.name for p in folder.iterdir()) == ["table.md"]
    with folder_lock(folder, "imatcher compare"):  # with space again, it locks
        assert (folder / LOCK_NAME).exists()


# ------------------------------------------------------------------------------------------ --overwrite


def _files(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def _results(out: Path) -> dict[str, bytes]:
    """The finished tables of a compare folder and its seed folders (what --overwrite replaces)."""
    return {k: v for k, v in _files(out).items() if Path(k).name in ("table.md", "results.json")
            and not any(part.startswith("interrupted-") for part in Path(k).parts)}  # fmt: skip


def _full_when_writing(monkeypatch, fragment: str) -> None:
    """``os.fsync`` of a file whose path holds ``fragment`` fails as a full disk does (Linux: ``/proc/self/fd``)."""
    if not Path("/proc/self/fd").is_dir():
        pytest.skip("needs /proc/self/fd to tell which file a descriptor writes")
    real = os.fsync

    def fsync(fd):
        if fragment in os.readlink(f"/proc/self/fd/{fd}"):
            _no_space()
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)


def test_move_aside_is_undone_when_the_locked_run_fails(tmp_path):
    out = tmp_path / "cmp"
    (out / "plots").mkdir(parents=True)
    (out / "table.md").write_text("old table\n")
    (out / "plots" / "a.png").write_bytes(b"old")
    before = _files(out)
    with pytest.raises(atomic.FileWriteError) as err, folder_lock(out, "imatcher compare"):
        with pytest.warns(UserWarning, match="moved to"):
            move_aside(out, ["table.md", "results.json", "plots"], "an earlier compare")
        (out / "table.md").write_text("new table\n")
        (out / "results.json").write_text("{}")
        raise atomic.write_error(out / "plots" / "b.png", OSError(errno.ENOSPC, "full"))
    (interrupted,) = out.glob("interrupted-*")
    assert _files(out) == {**before, **{f"{interrupted.name}/{k}": v for k, v in
                                        {"table.md": b"new table\n", "results.json": b"{}"}.items()}}  # fmt: skip
    assert not list(out.glob("previous-*"))
    text = str(err.value)
    assert f"could not write {out / 'plots' / 'b.png'}: no space left on the device" in text
    assert f"{out} is as before this run: its earlier table.md, plots moved back into place, the new files in " \
           f"{interrupted}" in text


def test_an_interrupted_overwrite_puts_everything_back(tmp_path):
    out = tmp_path / "cmp"
    out.mkdir()
    (out / "model.pt").write_bytes(b"finished")
    with pytest.raises(KeyboardInterrupt), pytest.warns(UserWarning, match="is as before this run"):
        with folder_lock(out, "imatcher train"):
            with pytest.warns(UserWarning, match="moved to"):
                move_aside(out, ["model.pt", "checkpoints/last.pt"], "the earlier run")
            (out / "checkpoints").mkdir()
            (out / "checkpoints" / "last.pt").write_bytes(b"new, unfinished")
            raise KeyboardInterrupt
    assert (out / "model.pt").read_bytes() == b"finished" and not (out / "checkpoints" / "last.pt").exists()
    (interrupted,) = out.glob("interrupted-*")
    assert (interrupted / "checkpoints" / "last.pt").read_bytes() == b"new, unfinished"


@pytest.fixture(scope="module")
def finished_compare(tmp_path_factory):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.compare.command import compare

    root = tmp_path_factory.mktemp("disk-full")
    compare(tiny(root / "cache", root / "unused"), seeds=[0, 1], out_dir=root / "cmp", plots=False)
    return root


@pytest.mark.parametrize("where", ["seed-1/.results.json.", "/cmp/.table.md."])
def test_a_full_disk_during_an_overwrite_leaves_the_finished_results_where_they_were(finished_compare, tmp_path,
                                                                                   monkeypatch, where):  # fmt: skip
    import shutil

    from imatcher_core.experiments.compare.command import compare

    out = Path(shutil.copytree(finished_compare / "cmp", tmp_path / "cmp"))
    before = _results(out)
    _full_when_writing(monkeypatch, where)
    with pytest.raises(atomic.FileWriteError) as err:
        compare(tiny(finished_compare / "cache", tmp_path / "unused"), seeds=[0, 1], out_dir=out, plots=False,
                overwrite=True)  # fmt: skip
    monkeypatch.undo()
    assert _results(out) == before  # every folder's tables, the seeds' that had finished included
    assert not list(out.rglob("previous-*")) and not list(out.rglob("*.tmp"))
    assert {p.parent.parent for p in out.rglob("interrupted-*/*.md")} <= {out, out / "seed-0", out / "seed-1"}
    text = str(err.value)
    assert "could not write" in text and where.split("/.")[-1].rstrip(".") in text and "no space left" in text
    assert f"{out} is as before this run" in text and f"{out / 'seed-0'} is as before this run" in text
    json.loads((out / "results.json").read_text())


def test_a_full_disk_during_an_overwriting_train_puts_the_finished_run_back(tmp_path, monkeypatch):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.train.loop import train

    out = tmp_path / "run"
    train(tiny(tmp_path / "cache", out, epochs=1))
    before = _files(out)
    _full_when_writing(monkeypatch, ".model.pt.")
    with pytest.raises(atomic.FileWriteError) as err, pytest.warns(UserWarning, match="moved to"):
        train(tiny(tmp_path / "cache", out, epochs=1, seed=1), overwrite=True)
    monkeypatch.undo()
    assert {k: v for k, v in _files(out).items() if not k.startswith("interrupted-")} == before
    assert f"could not write {out / 'model.pt'}: no space left" in str(err.value)
    assert f"{out} is as before this run" in str(err.value)
