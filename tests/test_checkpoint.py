"""Atomic checkpoints, weights_only loading, RNG state round trips."""

from __future__ import annotations

import pickle
import random

import numpy as np
import pytest
import torch
from torch import nn

from imatcher_core.experiments.io import checkpoint as ck


def _model(seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(4, 8), nn.BatchNorm1d(8), nn.Linear(8, 2))


def test_save_load_round_trip(tmp_path):
    net = _model()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, 0.9)
    net(torch.randn(5, 4)).sum().backward()
    opt.step()
    sched.step()
    path = ck.save_checkpoint(tmp_path / "c" / "last.pt", model=net, optimizer=opt, scheduler=sched, epoch=3,
                              step_in_epoch=2, global_step=17, config={"a": 1, "t": [1, 2]},
                              extra={"best": 0.5})  # fmt: skip
    got = ck.load_checkpoint(path)
    assert (got["epoch"], got["step_in_epoch"], got["global_step"]) == (3, 2, 17)
    assert got["config"] == {"a": 1, "t": [1, 2]} and got["extra"] == {"best": 0.5}
    other = _model(seed=1)
    other.load_state_dict(got["model"])
    for a, b in zip(net.state_dict().values(), other.state_dict().values()):
        assert torch.equal(a, b)
    opt2 = torch.optim.Adam(other.parameters(), lr=1e-3)
    opt2.load_state_dict(got["optimizer"])
    assert opt2.state_dict()["param_groups"][0]["lr"] == pytest.approx(opt.param_groups[0]["lr"])
    assert not list(path.parent.glob(".*tmp")), "temporary files left behind"


def test_failed_save_keeps_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    ck.save_checkpoint(path, model=_model(0), epoch=1)
    before = path.read_bytes()

    def exploding_save(obj, fh, *args, **kwargs):
        fh.write(b"partial garbage")
        raise OSError("disk full")

    monkeypatch.setattr(ck.torch, "save", exploding_save)
    with pytest.raises(OSError, match="disk full"):
        ck.save_checkpoint(path, model=_model(1), epoch=2)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert ck.load_checkpoint(path)["epoch"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]


class _Evil:
    def __reduce__(self):  # would run on a plain pickle load
        return (print, ("executed",))


def test_load_uses_weights_only(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"model": {}, "payload": _Evil()}, path)
    with pytest.raises(pickle.UnpicklingError):
        ck.load_checkpoint(path)


def test_load_rejects_non_checkpoints(tmp_path):
    with pytest.raises(FileNotFoundError):
        ck.load_checkpoint(tmp_path / "missing.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not an imatcher checkpoint"):
        ck.load_checkpoint(tmp_path / "other.pt")


def test_rng_state_round_trip_through_a_file(tmp_path):
    torch.manual_seed(3)
    np.random.seed(3)  # noqa: NPY002 - the legacy global stream is what is saved
    random.seed(3)
    ck.save_checkpoint(tmp_path / "r.pt", model=_model())
    expected = (torch.rand(3), np.random.rand(3), random.random())  # noqa: NPY002
    torch.manual_seed(99)
    np.random.seed(99)  # noqa: NPY002
    random.seed(99)
    ck.restore_rng_state(ck.load_checkpoint(tmp_path / "r.pt")["rng"])
    got = (torch.rand(3), np.random.rand(3), random.random())  # noqa: NPY002
    assert torch.equal(expected[0], got[0])
    np.testing.assert_array_equal(expected[1], got[1])
    assert expected[2] == got[2]


def test_state_fingerprint():
    a, b, c = _model(0).state_dict(), _model(0).state_dict(), _model(1).state_dict()
    assert ck.state_fingerprint(a) == ck.state_fingerprint(b)
    assert ck.state_fingerprint(a) != ck.state_fingerprint(c)
    assert ck.state_fingerprint(a, prefix="0.") == ck.state_fingerprint(c | {k: v for k, v in a.items()
                                                                             if k.startswith("0.")}, prefix="0.")
