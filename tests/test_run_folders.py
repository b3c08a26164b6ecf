"""Output folders: one writer at a time, nothing finished replaced unasked, atomic result files, checkpoint digests."""

from __future__ import annotations

import errno
import json
import os
import socket
import subprocess
import sys
import textwrap
import warnings

import pytest
import torch
from torch import nn

from imatcher_core.experiments.io import atomic, rundir
from imatcher_core.experiments.io.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from imatcher_core.experiments.io.folders import LOCK_NAME, FolderInUseError, OutputExistsError, folder_lock
from imatcher_core.experiments.testing import tiny_train_config as tiny

# ------------------------------------------------------------------------------------------- the lock


@pytest.fixture
def held(tmp_path):
    """A folder whose lock another process holds (until the test ends); yields (folder, that process's pid)."""
    folder = tmp_path / "out"
    code = textwrap.dedent(f"""
        import sys, time
        from imatcher_core.experiments.io.folders import folder_lock
        with folder_lock({str(folder)!r}, "imatcher train"):
            print("locked", flush=True)
            sys.stdin.read()
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})  # fmt: skip
    try:
        assert proc.stdout.readline().strip() == "locked"
        yield folder, proc.pid
    finally:
        proc.stdin.close()
        proc.wait(timeout=30)
    assert not (folder / LOCK_NAME).exists()  # released (and removed) on exit


def test_a_second_writer_refuses_at_once_naming_the_folder_and_the_holder(held):
    folder, pid = held
    with pytest.raises(FolderInUseError) as err:
        with folder_lock(folder, "imatcher compare"):
            pass
    text = str(err.value)
    assert str(folder) in text and f"pid {pid} " in text and "imatcher train" in text and "\n" not in text
    assert json.loads((folder / LOCK_NAME).read_text())["pid"] == pid  # the holder's lock is untouched


def test_train_and_compare_refuse_a_folder_in_use_before_writing_anything(held, tmp_path):
    from imatcher_core.experiments.compare.command import compare
    from imatcher_core.experiments.train.loop import train

    folder, pid = held
    with pytest.raises(FolderInUseError, match=f"pid {pid} "):
        train(tiny(tmp_path / "cache", folder))
    for seeds in ([0], [0, 1]):
        with pytest.raises(FolderInUseError, match=f"pid {pid} "):
            compare(tiny(tmp_path / "cache", tmp_path / "unused"), seeds=seeds, out_dir=folder, plots=False)
    assert sorted(p.name for p in folder.iterdir()) == [LOCK_NAME]
    assert not (tmp_path / "cache").exists()  # refused before the data was made


def test_a_stale_lock_is_taken_over_with_a_warning(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / LOCK_NAME).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(), "started": 1.0}))
    with pytest.warns(UserWarning, match=f"took over the stale lock of pid {dead.pid} "):
        with folder_lock(folder, "imatcher train"):
            assert json.loads((folder / LOCK_NAME).read_text())["pid"] == os.getpid()
    assert not (folder / LOCK_NAME).exists()


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_the_lock_is_released_on_an_exception(tmp_path, exc):
    with pytest.raises(exc):
        with folder_lock(tmp_path, "imatcher train"):
            raise exc()
    assert not (tmp_path / LOCK_NAME).exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no stale-lock warning: it was released
        with folder_lock(tmp_path, "imatcher train"):
            pass


def test_the_lock_is_reentrant_within_a_process(tmp_path):
    with folder_lock(tmp_path, "imatcher compare"):
        with folder_lock(tmp_path / ".", "imatcher compare"):  # the same folder again: no deadlock, no error
            pass
        assert (tmp_path / LOCK_NAME).exists()  # still held by the outer block
        with folder_lock(tmp_path / "seed-0", "imatcher compare"):  # a sub-folder takes its own
            assert (tmp_path / "seed-0" / LOCK_NAME).exists()
    assert not (tmp_path / LOCK_NAME).exists()


# --------------------------------------------------------------------------- nothing finished replaced


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A finished tiny run (one epoch)."""
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.train.loop import train

    root = tmp_path_factory.mktemp("finished")
    train(tiny(root / "cache", root / "run", epochs=1))
    return root


def _files(out):
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in out.rglob("*") if p.is_file()}


def test_a_fresh_train_refuses_to_replace_a_finished_run(finished_run, tmp_path):
    import shutil

    from imatcher_core.experiments.train.loop import train

    out = tmp_path / "run"
    shutil.copytree(finished_run / "run", out)
    before = _files(out)
    with pytest.raises(OutputExistsError) as err:
        train(tiny(finished_run / "cache", out, epochs=1))
    text = str(err.value)
    assert str(out) in text and "--resume" in text and "--overwrite" in text and "new --out" in text
    assert _files(out) == before  # model.pt, last.pt, config.json and the log untouched
    (out / "checkpoints" / "last.pt").unlink()  # resume asked, but only model.pt: a fresh run would replace it
    with pytest.raises(OutputExistsError, match=r"no checkpoints/last\.pt to resume from"):
        train(tiny(finished_run / "cache", out, epochs=1, resume=True))
    # with overwrite the earlier run's files go to previous-<time>/, never deleted
    with pytest.warns(UserWarning, match="moved to"):
        res = train(tiny(finished_run / "cache", out, epochs=1), overwrite=True)
    assert res.finished and (out / "model.pt").exists()
    (aside,) = out.glob("previous-*")
    assert _files(aside) == {k: v for k, v in before.items() if k != "checkpoints/last.pt"}


def test_a_fresh_train_sets_an_unfinished_log_aside_as_before(tmp_path):
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.train.loop import train

    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.jsonl").write_text('{"epoch": 1}\n')  # killed before its first checkpoint
    with pytest.warns(UserWarning, match=r"moved to .*metrics\.jsonl\.previous-"):
        train(tiny(tmp_path / "cache", out, epochs=1))


def _fake_compare(folder, seeds):
    """A finished compare folder (its tables only) of ``seeds``."""
    folder.mkdir(parents=True)
    if len(seeds) > 1:
        for s in seeds:
            _fake_compare(folder / f"seed-{s}", [s])
        record = {"seeds": seeds}
    else:
        record = {"seed": seeds[0]}
    (folder / "table.md").write_text(f"pooled over {seeds}\n")
    (folder / "results.json").write_text(json.dumps(record))
    return _files(folder)


@pytest.mark.parametrize("extra", [{}, {"overwrite": True}])
def test_a_single_seed_compare_never_replaces_the_pooled_tables(tmp_path, extra):
    from imatcher_core.experiments.compare.command import compare

    out = tmp_path / "cmp"
    before = _fake_compare(out, [0, 1, 2])
    with pytest.raises(OutputExistsError) as err:
        compare(tiny(tmp_path / "cache", tmp_path / "unused"), seeds=[0], out_dir=out, plots=False, **extra)
    assert "several seeds" in str(err.value) and str(out / "seed-0") in str(err.value)
    assert _files(out) == before and not (tmp_path / "cache").exists()


@pytest.mark.parametrize("seeds", [[0], [0, 1]])
def test_a_compare_refuses_to_replace_finished_tables(tmp_path, seeds):
    from imatcher_core.experiments.compare.command import compare

    out = tmp_path / "cmp"
    before = _fake_compare(out, seeds)
    with pytest.raises(OutputExistsError) as err:
        compare(tiny(tmp_path / "cache", tmp_path / "unused"), seeds=seeds, out_dir=out, plots=False)
    text = str(err.value)
    assert str(out) in text and "--overwrite" in text and f"--load-dir {out}" in text and "new --out" in text
    assert _files(out) == before and not (tmp_path / "cache").exists()


def test_the_commands_have_overwrite():
    from imatcher_core.experiments.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["train", "--overwrite"]).overwrite is True
    assert parser.parse_args(["compare", "--overwrite"]).overwrite is True
    assert parser.parse_args(["compare"]).overwrite is False


# ------------------------------------------------------------------------------------- atomic writes


def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def test_a_full_disk_leaves_the_previous_result_file_intact_and_names_the_file(tmp_path, monkeypatch):
    path = tmp_path / "results.json"
    atomic.atomic_write_json(path, {"old": list(range(10))})
    big = {"new": list(range(50000))}

    def half_then_full(fh):  # a write that is cut by the full disk
        fh.write(json.dumps(big).encode()[:102400])
        _no_space()

    with pytest.raises(atomic.FileWriteError) as err:
        atomic.atomic_write(path, half_then_full)
    assert str(err.value) == (f"[Errno {errno.ENOSPC}] could not write {path}: no space left on the device (the "
                              "previous file there, if any, is intact)")  # fmt: skip
    monkeypatch.setattr(os, "fsync", _no_space)
    with pytest.raises(atomic.FileWriteError, match=f"could not write {path}: no space left"):
        atomic.atomic_write_json(path, big)
    monkeypatch.undo()
    monkeypatch.setattr(os, "replace", _no_space)
    with pytest.raises(OSError, match=f"could not write {path}: no space left"):
        atomic.atomic_write_text(path, "x")
    monkeypatch.undo()
    assert json.loads(path.read_text()) == {"old": list(range(10))}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]  # no temporary file left


def test_the_run_files_are_written_atomically(tmp_path, monkeypatch):
    rundir.write_run_config(tmp_path, {"seed": 0}, {"epochs": 1}, "abc")
    monkeypatch.setattr(os, "fsync", _no_space)
    with pytest.raises(OSError, match=f"could not write {tmp_path / 'config.json'}: no space left"):
        rundir.write_run_config(tmp_path, {"seed": 1}, {"epochs": 2}, "def")
    monkeypatch.undo()
    assert json.loads((tmp_path / "config.json").read_text())["config"] == {"seed": 0}


def test_a_failed_log_append_names_the_file(tmp_path, monkeypatch):
    log = tmp_path / "metrics.jsonl"
    rundir.append_record(log, {"epoch": 1})

    class Full:
        def __init__(self, *args, **kwargs):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        write = flush = staticmethod(_no_space)

    monkeypatch.setattr(type(log), "open", lambda self, *a, **k: Full())
    with pytest.raises(atomic.FileWriteError, match=f"could not write {log}: no space left on the device"):
        rundir.append_record(log, {"epoch": 2})
    monkeypatch.undo()
    assert log.read_text() == '{"epoch": 1}\n'


def test_plots_are_written_atomically(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    from imatcher_core.experiments.results.plots import new_figure, save_figure

    fig = new_figure(2.0, 2.0)
    fig.add_subplot(1, 1, 1).plot([0, 1], [1, 0])
    path = save_figure(fig, tmp_path / "a.png")
    before = path.read_bytes()
    assert before[:4] == b"\x89PNG"
    monkeypatch.setattr(os, "fsync", _no_space)
    with pytest.raises(atomic.FileWriteError, match=r"a\.png: no space left"):
        save_figure(fig, path)
    monkeypatch.undo()
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["a.png"]


def test_compare_writes_its_tables_through_the_atomic_helpers():
    import importlib
    import inspect
    import pkgutil

    from imatcher_core.experiments import compare, results

    modules = [importlib.import_module(f"{package.__name__}.{info.name}") for package in (compare, results)
               for info in pkgutil.iter_modules(package.__path__)]  # fmt: skip
    assert len(modules) >= 4
    for module in modules:
        source = inspect.getsource(module)
        assert ".write_text(" not in source and "fig.savefig(path" not in source, module.__name__


# --------------------------------------------------------------------------------- checkpoint digest


def _flip_middle(path, count=64):
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + count] = bytes(b ^ 0xFF for b in data[mid:mid + count])
    path.write_bytes(bytes(data))


def test_a_checkpoint_with_flipped_bytes_is_refused_at_load(tmp_path):
    net = nn.Linear(128, 128)
    path = save_checkpoint(tmp_path / "last.pt", model=net, epoch=1)
    assert load_checkpoint(path)["epoch"] == 1
    _flip_middle(path)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    assert str(err.value).startswith(f"checkpoint {path} is corrupted: its content does not match the digest")


def test_a_checkpoint_without_a_digest_still_loads(tmp_path):
    net = nn.Linear(4, 4)
    path = tmp_path / "old.pt"
    torch.save({"format_version": 1, "model": net.state_dict(), "epoch": 3}, path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_checkpoint(path)["epoch"] == 3


def test_the_final_model_carries_a_digest(finished_run, tmp_path):
    import shutil

    from imatcher_core.experiments.train.build import load_trained_model

    path = tmp_path / "model.pt"
    shutil.copy(finished_run / "run" / "model.pt", path)
    assert "sha256" in torch.load(path, weights_only=True)
    load_trained_model(path)
    _flip_middle(path)
    with pytest.raises(CheckpointError, match="corrupted"):
        load_trained_model(path)
