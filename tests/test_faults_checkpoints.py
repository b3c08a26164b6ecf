"""Corrupt checkpoints and a full disk: one error naming the file and what to do; the previous checkpoint survives."""

from __future__ import annotations

import errno
import os
import shutil

import pytest
import torch
from torch import nn

from imatcher_core.experiments.io import checkpoint as ck
from imatcher_core.experiments.io.checkpoint import CheckpointError, CheckpointWriteError
from imatcher_core.experiments.testing import tiny_train_config as tiny


def _model(seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 2))


def _corrupt(path, how: str) -> None:
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "zero-length":
        path.write_bytes(b"")
    elif how == "random bytes":
        path.write_bytes(os.urandom(4096))
    elif how == "text":
        path.write_text("not a checkpoint\n")
    elif how == "tail cut":
        path.write_bytes(data[:-20])


@pytest.mark.parametrize("how", ["truncated", "zero-length", "random bytes", "text", "tail cut"])
def test_unreadable_checkpoint_names_the_file_and_what_to_do(tmp_path, how):
    path = tmp_path / "last.pt"
    ck.save_checkpoint(path, model=_model(), epoch=1)
    _corrupt(path, how)
    with pytest.raises(CheckpointError) as err:
        ck.load_checkpoint(path)
    assert str(path) in str(err.value) and "start afresh" in str(err.value)
    assert "\n" not in str(err.value)


FULL_DISK = [OSError(errno.ENOSPC, "No space left on device"),
             RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0"),
             RuntimeError("PytorchStreamWriter failed writing file: No space left")]


@pytest.mark.parametrize("failure", FULL_DISK)
def test_disk_full_says_no_space_and_keeps_the_previous_checkpoint(tmp_path, monkeypatch, failure):
    path = tmp_path / "last.pt"
    ck.save_checkpoint(path, model=_model(0), epoch=1)
    before = path.read_bytes()

    def full_disk(obj, fh, *args, **kwargs):
        fh.write(b"partial")
        raise failure

    monkeypatch.setattr(ck.torch, "save", full_disk)
    with pytest.raises(CheckpointWriteError, match=f"could not write {path}: no space left") as err:
        ck.save_checkpoint(path, model=_model(1), epoch=2)
    assert err.value.errno == errno.ENOSPC
    monkeypatch.undo()
    assert path.read_bytes() == before and ck.load_checkpoint(path)["epoch"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]


def test_other_write_errors_are_not_called_disk_full(tmp_path, monkeypatch):
    def denied(obj, fh, *args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(ck.torch, "save", denied)
    with pytest.raises(CheckpointWriteError, match=r"could not write .*Permission denied"):
        ck.save_checkpoint(tmp_path / "x.pt", model=_model())
    monkeypatch.setattr(ck.torch, "save", lambda *a, **k: (_ for _ in ()).throw(KeyError("bug")))
    with pytest.raises(KeyError):  # not a write error: unchanged
        ck.save_checkpoint(tmp_path / "x.pt", model=_model())


# ---------------------------------------------------------------------------------------------- resume


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    """A tiny run stopped after epoch 1 of 2 (its folder is copied by each test)."""
    pytest.importorskip("learning3d")
    from imatcher_core.experiments.train.loop import train

    root = tmp_path_factory.mktemp("ckpt-faults")
    train(tiny(root / "cache", root / "run", stop_after_epochs=1))
    return root


def _copy(stopped_run, tmp_path):
    shutil.copytree(stopped_run / "run", tmp_path / "run")
    return tmp_path / "run", stopped_run / "cache"


def _edit(path, fn) -> None:
    """Edit a checkpoint's entries, its digest written anew (the defect is in the content, not the bytes)."""
    from imatcher_core.experiments.io.checkpoint import with_digest

    ckpt = torch.load(path, weights_only=True)
    fn(ckpt)
    torch.save(with_digest(ckpt), path)


@pytest.mark.parametrize("case", ["truncated", "zero-length", "random bytes", "no optimizer", "no scheduler",
                                  "another matcher", "epoch beyond the configured", "bad counters"])  # fmt: skip
def test_resume_from_a_bad_checkpoint_is_one_clear_error(stopped_run, tmp_path, case):
    from imatcher_core.experiments.train.build import build_patched_model
    from imatcher_core.experiments.train.loop import train

    out, cache = _copy(stopped_run, tmp_path)
    path = out / "checkpoints" / "last.pt"
    if case in ("truncated", "zero-length", "random bytes"):
        _corrupt(path, case)
    elif case.startswith("no "):
        _edit(path, lambda c: c.pop(case[3:]))
    elif case == "another matcher":
        other, _ = build_patched_model(tiny(cache, out, matcher="sinkhorn"))
        _edit(path, lambda c: c.update(model=other.state_dict()))
    elif case == "epoch beyond the configured":
        _edit(path, lambda c: c.update(epoch=5))
    else:
        _edit(path, lambda c: c.update(global_step=-2))
    with pytest.raises(CheckpointError) as err:
        train(tiny(cache, out, resume=True))
    text = str(err.value)
    assert str(path) in text and "start afresh" in text, text
    assert {"no optimizer": "'optimizer'", "another matcher": "another model",
            "epoch beyond the configured": "configured for 2 epoch(s)"}.get(case, "") in text  # fmt: skip
    assert not (out / "model.pt").exists()  # an epoch beyond the configured ones is not "finished"


def test_resume_from_a_good_checkpoint_still_finishes(stopped_run, tmp_path):
    from imatcher_core.experiments.train.loop import train

    out, cache = _copy(stopped_run, tmp_path)
    result = train(tiny(cache, out, resume=True))
    assert result.finished and [r["epoch"] for r in result.history] == [1, 2] and (out / "model.pt").exists()


def test_resume_from_a_checkpoint_with_flipped_bytes_refuses_naming_the_file(stopped_run, tmp_path):
    from imatcher_core.experiments.train.loop import train

    out, cache = _copy(stopped_run, tmp_path)
    path = out / "checkpoints" / "last.pt"
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(b ^ 0xFF for b in data[mid:mid + 64])
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError) as err:
        train(tiny(cache, out, resume=True))
    text = str(err.value)
    assert text.startswith(f"checkpoint {path} is corrupted: its content does not match the digest written with it")
    assert "start afresh" in text and "NaN" not in text
