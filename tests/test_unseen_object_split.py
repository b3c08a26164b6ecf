"""The leave-one-object-out split (``benchmarks/matching_budgets/unseen_object.py``): what it trains and validates."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from imatcher_core.experiments.datasets.options import DataOptions
from imatcher_core.experiments.datasets.resolve import resolve_data

_SCRIPTS = Path(__file__).resolve().parents[1] / "benchmarks" / "matching_budgets"


@pytest.fixture(scope="module")
def unseen():
    sys.path.insert(0, str(_SCRIPTS))
    try:
        spec = importlib.util.spec_from_file_location("unseen_object", _SCRIPTS / "unseen_object.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.path.remove(str(_SCRIPTS))


@pytest.mark.parametrize("max_rotation_deg", [None, 45.0])
def test_heldout_object_leaves_training_and_keeps_the_sweeps_pairs(unseen, tmp_path, max_rotation_deg):
    opts = DataOptions(num_src=32, num_tgt=48, synth_train_frames=5, synth_test_frames=2, synth_image_size=(160, 120),
                       synth_objects=[1, 2], eval_split="val", val_fraction=0.4,
                       max_rotation_deg=max_rotation_deg)  # fmt: skip
    sweep_bundle = resolve_data("synthetic-tudl", opts, seed=0, cache_dir=tmp_path)
    bundle, tail = unseen.heldout_bundle(sweep_bundle, 2)

    assert set(unseen._object_ids(bundle.train)) == {1}  # object 2 never trained on
    assert set(unseen._object_ids(bundle.test)) == {2}  # and validated on all of its training frames
    assert len(bundle.test) == 5 and tail.sum() == 2  # 2 of them are the sweep's own validation pairs
    train_before = [o for o in unseen._object_ids(sweep_bundle.train) if o == 1]
    assert len(bundle.train) == len(train_before)  # object 1's sweep training frames, none of its validation ones
    sweep_pairs = [j for j, o in enumerate(unseen._object_ids(sweep_bundle.test)) if o == 2]
    for mine, theirs in zip(np.flatnonzero(tail), sweep_pairs):
        a, b = bundle.test[int(mine)], sweep_bundle.test[theirs]
        assert torch.equal(a["src"], b["src"]) and torch.equal(a["tgt"], b["tgt"])
        assert torch.equal(a["transform"], b["transform"])
    assert hasattr(bundle.train, "set_epoch")


def test_an_object_not_in_the_data_is_an_error(unseen, tmp_path):
    opts = DataOptions(num_src=32, num_tgt=48, synth_train_frames=5, synth_test_frames=2, synth_image_size=(160, 120),
                       synth_objects=[1, 2], eval_split="val", val_fraction=0.4)  # fmt: skip
    with pytest.raises(ValueError, match="object 3"):
        unseen.heldout_bundle(resolve_data("synthetic-tudl", opts, seed=0, cache_dir=tmp_path), 3)
