"""A loaded model is the one named, or an error naming the file and what differs; bad options fail before training."""

from __future__ import annotations

import shutil
from dataclasses import replace

import pytest
import torch

pytest.importorskip("learning3d")

from imatcher_core.experiments.compare.command import compare
from imatcher_core.experiments.io.checkpoint import CheckpointError
from imatcher_core.experiments.testing import tiny_train_config


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished one-seed compare folder (1 epoch each arm)."""
    root = tmp_path_factory.mktemp("finished")
    torch.set_num_threads(1)
    base = tiny_train_config(root / "cache", root / "unused", epochs=1)
    compare(base, out_dir=root / "cmp", plots=False)
    return base, root / "cmp"


def test_load_dir_must_exist_and_be_a_compare_folder(finished, tmp_path):
    base, out = finished
    with pytest.raises(FileNotFoundError, match=r"--load-dir .*missing: no such folder"):
        compare(base, out_dir=tmp_path / "a", load_dir=tmp_path / "missing", plots=False)
    with pytest.raises(ValueError, match=r"not a compare folder.*a train folder: pass its compare folder"):
        compare(base, out_dir=tmp_path / "b", load_dir=out / "train" / "imatcher", plots=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b" / "train").exists()  # nothing trained


def test_an_arm_missing_from_the_load_dir_is_trained_with_a_notice(finished, tmp_path):
    base, out = finished
    partial = tmp_path / "partial"
    shutil.copytree(out / "train" / "sinkhorn", partial / "train" / "sinkhorn")
    with pytest.warns(UserWarning, match=r"no train/imatcher/model.pt for the iMatcher arm, so the iMatcher arm of "
                                         r"seed 0 is trained") as caught:  # fmt: skip
        res = compare(base, out_dir=tmp_path / "c", load_dir=partial, plots=False)
    assert [r["source"] for r in res.record["runs"]] == [str(partial / "train" / "sinkhorn" / "model.pt"), "trained"]
    assert sum("--load-dir" in str(w.message) for w in caught) == 1


def test_a_seed_missing_from_a_multi_seed_load_dir_is_trained_with_a_notice(finished, tmp_path):
    base, out = finished
    multi = tmp_path / "multi"
    shutil.copytree(out, multi / "seed-0")
    with pytest.warns(UserWarning, match=rf"--load-dir {multi / 'seed-1'}: seed 1 is not in it"):
        res = compare(replace(base, seed=1), seeds=[1], out_dir=tmp_path / "one", load_dir=multi, plots=False)
    assert [r["source"] for r in res.record["runs"]] == ["trained", "trained"]


@pytest.mark.parametrize(
    ("swap", "change", "names"),
    [
        ("sinkhorn", {}, "matcher: 'sinkhorn' -> 'imatcher'"),  # a Sinkhorn model.pt in the iMatcher slot
        (None, {"matcher_config": {"feature_dim": 16, "k": 6}}, "matcher_config.k: 4 -> 6"),
        (None, {"seed": 1}, "seed: 0 -> 1"),
        (None, {"model_overrides": {"emb_dims": 32}}, "model_overrides.emb_dims: 16 -> 32"),
    ],
    ids=["sinkhorn-in-imatcher-slot", "other-k", "other-seed", "other-width"],
)
def test_a_mismatched_model_is_an_error_naming_file_and_options(finished, tmp_path, swap, change, names):
    base, out = finished
    folder = tmp_path / "load"
    shutil.copytree(out / "train", folder / "train")
    if swap:
        shutil.copy(folder / "train" / swap / "model.pt", folder / "train" / "imatcher" / "model.pt")
    with pytest.raises(ValueError, match=r"--load-dir: .*train/(imatcher|sinkhorn)/model.pt is another model") as err:
        compare(replace(base, **change), out_dir=tmp_path / "d", load_dir=folder, plots=False)
    assert names in str(err.value)
    assert not (tmp_path / "d" / "table.md").exists()


def test_loading_the_same_models_reproduces_the_numbers(finished, tmp_path):
    base, out = finished
    again = compare(base, out_dir=tmp_path / "e", load_dir=out, plots=False)
    fps = again.record["backbone_fingerprints"]
    assert fps["Sinkhorn"] == fps["iMatcher"] and again.record["identical_initial_backbone"]
    assert all(r["source"].endswith("model.pt") for r in again.record["runs"])


@pytest.mark.parametrize(("change", "names"), [({"feature_dim": 30}, "multiple of 4"),
                                               ({"feature_dim": 4}, "num_groups"), ({"k": 0}, "k must be")])
def test_a_bad_matcher_option_fails_before_any_training(tmp_path, change, names):
    base = tiny_train_config(tmp_path / "cache", tmp_path / "unused", epochs=1,
                             matcher_config={"feature_dim": 16, "k": 4, **change})  # fmt: skip
    with pytest.raises((ValueError, TypeError), match=rf"the iMatcher arm: .*{names}"):
        compare(base, out_dir=tmp_path / "f", plots=False)
    assert not (tmp_path / "f" / "train").exists()  # the Sinkhorn arm did not train first


def test_init_that_loads_nothing_is_an_error(tmp_path):
    from imatcher_core.experiments.train.build import build_patched_model, load_init_checkpoint

    net, _ = build_patched_model(tiny_train_config(tmp_path, tmp_path))
    torch.save({"model": {"other.weight": torch.zeros(3, 3)}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match=r"--init .*other.pt: none of its 1 tensor\(s\) is a weight of this"):
        load_init_checkpoint(net, tmp_path / "other.pt")
