"""The validation split carved from the training data (``DataOptions.eval_split = "val"``)."""

from __future__ import annotations

import pytest
import torch

from imatcher_core.experiments.datasets.options import DataOptions
from imatcher_core.experiments.datasets.resolve import resolve_data
from imatcher_core.experiments.datasets.wrappers import holdout_indices


def test_holdout_takes_the_tail_of_each_group():
    groups = [1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 3]
    train, val = holdout_indices(groups, 0.4)
    assert val == [3, 4, 8, 9]  # the last 2 of each 5-item group; the singleton group stays in training
    assert sorted(train + val) == list(range(len(groups)))
    assert not set(train) & set(val)


@pytest.mark.parametrize("fraction", [0.0, 1.0, -0.1])
def test_holdout_rejects_bad_fractions(fraction):
    with pytest.raises(ValueError, match="val_fraction"):
        holdout_indices([0, 0, 0], fraction)


def test_holdout_needs_something_to_hold_out():
    with pytest.raises(ValueError, match="too small"):
        holdout_indices([0, 1, 2], 0.5)


def _opts(**kw):
    return DataOptions(num_src=32, num_tgt=48, synth_train_frames=5, synth_test_frames=2,
                       synth_image_size=(160, 120), synth_objects=[1, 2], **kw)  # fmt: skip


def test_synthetic_tudl_validation_is_disjoint_from_training(tmp_path):
    full = resolve_data("synthetic-tudl", _opts(), seed=0, cache_dir=tmp_path)
    val = resolve_data("synthetic-tudl", _opts(eval_split="val", val_fraction=0.4), seed=0, cache_dir=tmp_path)
    assert val.eval_split == "val" and full.eval_split == "test"
    assert len(val.train) + len(val.test) == len(full.train)
    assert "validation" in val.roots["test"]
    # the held-out frames are the training split's, never its test split's
    train_ids = set(val.train.indices)
    assert not train_ids & set(val.test.indices)
    # deterministic: the same validation pairs twice, whatever the training seed
    again = resolve_data("synthetic-tudl", _opts(eval_split="val", val_fraction=0.4), seed=7, cache_dir=tmp_path)
    a, b = val.test[0], again.test[0]
    assert torch.equal(a["src"], b["src"]) and torch.equal(a["transform"], b["transform"])


def test_unknown_eval_split_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="eval_split"):
        resolve_data("synthetic-tudl", _opts(eval_split="dev"), seed=0, cache_dir=tmp_path)


def test_synthetic_mvp_validation(tmp_path):
    opts = DataOptions(mvp_points=32, synth_mvp_train=12, synth_mvp_test=4, synth_mvp_points=128,
                       eval_split="val", val_fraction=0.25)  # fmt: skip
    bundle = resolve_data("synthetic-mvp", opts, seed=0, cache_dir=tmp_path)
    assert len(bundle.train) + len(bundle.test) == 12
    first = bundle.test[0]
    assert first["src"].shape == (32, 3)
    bundle.train.set_epoch(3)  # training draws move on with the epoch; the validation draw does not
    if hasattr(bundle.test, "set_epoch"):
        bundle.test.set_epoch(3)
    assert torch.equal(bundle.test[0]["transform"], first["transform"])
