"""A checkpoint's digest error tells a damaged file from one edited on purpose, and an edit can be re-signed."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from imatcher_core.experiments.io.checkpoint import CheckpointError, load_checkpoint, resign_checkpoint, save_checkpoint


@pytest.fixture
def ckpt(tmp_path):
    net = nn.Linear(64, 64)
    return save_checkpoint(tmp_path / "last.pt", model=net, optimizer=torch.optim.Adam(net.parameters()), epoch=2,
                           config={"adapter": "dcp", "seed": 0})  # fmt: skip


def _edit(path, change):
    raw = torch.load(path, weights_only=True)
    change(raw)
    torch.save(raw, path)


@pytest.mark.parametrize("change", [lambda c: c.pop("optimizer"), lambda c: c["config"].update(seed=7)],
                         ids=["optimizer-stripped", "relabelled"])  # fmt: skip
def test_an_edited_checkpoint_is_called_edited_and_says_how_to_re_sign_it(ckpt, change):
    _edit(ckpt, change)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(ckpt)
    text = str(err.value)
    assert text.startswith(f"checkpoint {ckpt} was edited: the file is intact") and "corrupted" not in text
    assert f"resign_checkpoint('{ckpt}')" in text
    assert resign_checkpoint(ckpt) == ckpt
    loaded = load_checkpoint(ckpt)
    assert loaded["epoch"] == 2 and ("optimizer" not in loaded or loaded["config"]["seed"] == 7)


def test_a_checkpoint_with_flipped_bytes_is_called_corrupted_and_is_not_re_signed(ckpt, tmp_path):
    data = bytearray(ckpt.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(b ^ 0xFF for b in data[mid:mid + 64])
    ckpt.write_bytes(bytes(data))
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(ckpt)
    text = str(err.value)
    assert text.startswith(f"checkpoint {ckpt} is corrupted: its content does not match the digest")
    assert "fails its CRC-32 check" in text and "resign" not in text
    with pytest.raises(CheckpointError, match="re-signing it would hide the damage"):
        resign_checkpoint(ckpt, tmp_path / "copy.pt")
    assert not (tmp_path / "copy.pt").exists()
