"""``imatcher register`` and ``imatcher_core.load`` on a quick train and compare: pose, files, errors naming files."""

from __future__ import annotations

import re
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import imatcher_core
from imatcher_core.data import write_ply
from imatcher_core.experiments.cli import main
from imatcher_core.experiments.datasets.resolve import resolve_data
from imatcher_core.experiments.io.checkpoint import CheckpointError
from imatcher_core.experiments.testing import tiny_train_config
from imatcher_core.inference.cli_register import pose_errors

pytest.importorskip("learning3d")


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """A finished ``train`` folder and a ``compare`` folder (DCP, the runner's smallest sizes), and a test pair."""
    from imatcher_core.experiments.compare.command import compare
    from imatcher_core.experiments.train.config import data_options_for
    from imatcher_core.experiments.train.loop import train

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("register")
    cfg = tiny_train_config(root / "cache", root / "train", epochs=1)
    train(cfg)
    compare(tiny_train_config(root / "cache", root / "unused", epochs=1), out_dir=root / "cmp", plots=False)
    opts = replace(data_options_for(cfg), num_tgt=1024)  # a larger target: drawn down to the model's 32 points
    item = resolve_data(None, opts, cache_dir=cfg.cache_dir).test[1]
    write_ply(root / "a.ply", item["src"].numpy())  # ASCII
    write_ply(root / "b.ply", item["tgt"].numpy(), binary=True)
    np.savetxt(root / "T.txt", item["transform"].double().numpy(), fmt="%.12f")
    return {"root": root, "train": root / "train", "cmp": root / "cmp", "a": root / "a.ply", "b": root / "b.ply",
            "gt": root / "T.txt"}  # fmt: skip


def _register(capsys, *argv: object) -> tuple[int, str, str]:
    code = main(["register", *map(str, argv), "--device", "cpu"])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_register_prints_a_rigid_pose_and_writes_three_files(runs, capsys, tmp_path):
    out = tmp_path / "out"
    code, text, _ = _register(capsys, runs["a"], runs["b"], "--model", runs["cmp"], "--gt", runs["gt"], "--out", out)
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["correspondences.csv", "registration.png", "transform.txt"]
    T = np.loadtxt(out / "transform.txt")
    assert T.shape == (4, 4)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)  # float32 model, 12 decimals written
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-5) and np.array_equal(T[3], [0, 0, 0, 1])
    lines = text.splitlines()
    start = lines.index("transform (source -> target):") + 1
    printed = np.array([[float(v) for v in line.split()] for line in lines[start : start + 4]])
    np.testing.assert_allclose(printed, T, atol=1e-6)  # printed with 6 decimals
    rre, rte = pose_errors(T, np.loadtxt(runs["gt"]))
    shown = re.search(r"RRE ([0-9.]+) deg, RTE ([0-9.e+-]+), IR ([0-9.]+)", text)
    assert shown is not None
    assert float(shown.group(1)) == pytest.approx(rre, abs=1e-4)  # printed with 4 decimals
    assert float(shown.group(2)) == pytest.approx(rte, rel=1e-5)
    lines = (out / "correspondences.csv").read_text().splitlines()
    assert lines[0].startswith("# indices are rows of the original input files") and "32 of the 1024 target" in lines[0]
    assert lines[1] == "source_index,target_index,score,inlier"
    rows = np.array([[float(v) for v in line.split(",")] for line in lines[2:]])
    kept = int(re.search(r"correspondences kept: (\d+)", text).group(1))
    assert len(rows) == kept > 0
    assert rows[:, 0].max() < 32 and rows[:, 1].max() < 1024 and (np.diff(rows[:, 2]) <= 0).all()  # best first
    assert float(shown.group(3)) == pytest.approx(rows[:, 3].mean(), abs=1e-3)
    assert (out / "registration.png").read_bytes()[:4] == b"\x89PNG"


def test_load_gives_the_same_transform_and_its_rre(runs, capsys, tmp_path):
    from imatcher_core.inference import read_cloud

    _register(capsys, runs["a"], runs["b"], "--model", runs["cmp"], "--out", tmp_path)
    written = np.loadtxt(tmp_path / "transform.txt")
    registrar = imatcher_core.load(runs["cmp"], arm="imatcher", device="cpu")
    src, tgt = read_cloud(runs["a"]).points, read_cloud(runs["b"]).points
    T, corr, scores = registrar.register(src, tgt)
    np.testing.assert_allclose(T, written, atol=1e-11)  # transform.txt keeps 12 decimals
    assert corr.shape == (len(scores), 2) and corr.dtype == np.int64
    assert pose_errors(T, np.loadtxt(runs["gt"]))[0] == pytest.approx(pose_errors(written, np.loadtxt(runs["gt"]))[0],
                                                                      abs=1e-6)  # fmt: skip
    registrar.adapter.set_ground_truth(registrar.net, torch.eye(4)[None])  # a stale GT must not reach the forward
    np.testing.assert_array_equal(registrar.register(src, tgt)[0], T)
    T_t, _, _ = registrar.register(torch.from_numpy(src).float(), torch.from_numpy(tgt).float())  # tensors too
    np.testing.assert_allclose(T_t, T, atol=1e-5)  # float32 coordinates in
    batch, corr_b, _ = registrar.register(np.stack([src, src]), np.stack([tgt, tgt]))  # one batched forward
    assert batch.shape == (2, 4, 4) and len(corr_b) == 2
    np.testing.assert_allclose(batch[0], T, atol=1e-5)
    np.testing.assert_allclose(batch[1], T, atol=1e-5)


def test_registering_the_test_pairs_repeats_the_evaluation(runs):
    """The compare's test pairs through ``load().register``: each arm's RRE is the evaluation's, pair by pair."""
    import json

    from imatcher_core.experiments.train.config import TrainConfig, data_options_for

    record = json.loads((runs["cmp"] / "results.json").read_text())
    for run, result in zip(record["runs"], record["results"]):
        cfg = TrainConfig.from_dict(run["config"])
        test = resolve_data(None, data_options_for(cfg), seed=cfg.seed, cache_dir=cfg.cache_dir).test
        registrar = imatcher_core.load(runs["cmp"], arm=cfg.matcher)
        for i in range(len(test)):
            T, _, _ = registrar.register(test[i]["src"], test[i]["tgt"])
            rre = pose_errors(T, test[i]["transform"].double().numpy())[0]
            assert rre == pytest.approx(result["per_pair"]["rre"][i], abs=1e-3), (cfg.matcher, i)  # float32 poses


def test_train_folder_and_arms(runs):
    train = imatcher_core.load(runs["train"])
    sinkhorn = imatcher_core.load(runs["cmp"], arm="sinkhorn")
    assert train.arm == "imatcher" and train.model_path == runs["train"] / "model.pt"
    assert sinkhorn.arm == "sinkhorn" and sinkhorn.model_path.parent.name == "sinkhorn"
    with pytest.raises(FileNotFoundError, match="no trained imatcher-a arm"):
        imatcher_core.load(runs["cmp"], arm="imatcher-a")


def test_multi_seed_folder_needs_a_seed(runs, tmp_path):
    for seed in (0, 4):
        shutil.copytree(runs["cmp"] / "train", tmp_path / f"seed-{seed}" / "train")
    with pytest.raises(ValueError, match=r"multi-seed compare folder \(seeds \[0, 4\]\)"):
        imatcher_core.load(tmp_path)
    assert imatcher_core.load(tmp_path, seed=4).model_path == tmp_path / "seed-4" / "train" / "imatcher" / "model.pt"
    with pytest.raises(ValueError, match="no seed-2"):
        imatcher_core.load(tmp_path, seed=2)


def test_batch_registers_every_line(runs, capsys, tmp_path):
    shutil.copy(runs["a"], tmp_path / "a.ply")
    listing = tmp_path / "pairs.txt"
    listing.write_text(f"# src tgt gt\na.ply {runs['b']} {runs['gt']}\n\n{runs['b']} a.ply\n")
    code, text, _ = _register(capsys, "--batch", listing, "--model", runs["train"], "--out", tmp_path / "out")
    assert code == 0
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| #")]
    assert len(rows) == 2 and "a.ply" in rows[0] and rows[1].rstrip().endswith("|")
    assert (tmp_path / "out" / "results.md").exists()
    assert all((tmp_path / "out" / f"pair-{i}" / "transform.txt").exists() for i in (0, 1))


def _bad_inputs(runs, tmp_path) -> dict[str, tuple[list[object], str]]:
    """Case -> (register arguments, the file the one-line error must name)."""
    (tmp_path / "empty.ply").write_bytes(b"")
    np.savetxt(tmp_path / "nan.xyz", np.array([[0.0, 0.0, 0.0], [np.nan, 1.0, 2.0]] * 20))
    np.savetxt(tmp_path / "few.xyz", np.random.default_rng(0).normal(size=(10, 3)))  # DCP's DGCNN needs 20
    (tmp_path / "scan.e57").write_text("x")
    (tmp_path / "nothing").mkdir()
    unfinished = tmp_path / "unfinished"
    (unfinished / "checkpoints").mkdir(parents=True)
    shutil.copy(runs["train"] / "checkpoints" / "last.pt", unfinished / "checkpoints" / "last.pt")
    damaged = tmp_path / "damaged"
    shutil.copytree(runs["train"], damaged)
    raw = bytearray((damaged / "model.pt").read_bytes())
    middle = len(raw) // 2
    raw[middle : middle + 8] = bytes(255 - b for b in raw[middle : middle + 8])  # flipped bytes in the weights
    (damaged / "model.pt").write_bytes(bytes(raw))
    a, b, model = runs["a"], runs["b"], ["--model", runs["train"]]
    return {"missing": ([tmp_path / "missing.ply", b, *model], tmp_path / "missing.ply"),
            "empty": ([tmp_path / "empty.ply", b, *model], tmp_path / "empty.ply"),
            "format": ([a, tmp_path / "scan.e57", *model], tmp_path / "scan.e57"),
            "nan": ([tmp_path / "nan.xyz", b, *model], tmp_path / "nan.xyz"),
            "few": ([a, tmp_path / "few.xyz", *model], tmp_path / "few.xyz"),
            "no-model": ([a, b, "--model", tmp_path / "nothing"], tmp_path / "nothing"),
            "unfinished": ([a, b, "--model", unfinished], unfinished),
            "digest": ([a, b, "--model", damaged], damaged / "model.pt"),
            "bad-gt": ([a, b, *model, "--gt", tmp_path / "few.xyz"], tmp_path / "few.xyz")}  # fmt: skip


def test_each_bad_input_is_one_line_naming_the_file(runs, capsys, tmp_path):
    for case, (argv, path) in _bad_inputs(runs, tmp_path).items():
        code, _, err = _register(capsys, *argv)
        assert code == 1, case
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("imatcher register: error: "), (case, err)
        assert str(path) in lines[0] and "Traceback" not in err, (case, err)
    assert "at least 20" in _register(capsys, runs["a"], tmp_path / "few.xyz", "--model", runs["train"])[2]
    assert "does not match the digest" in _register(capsys, runs["a"], runs["b"], "--model", tmp_path / "damaged")[2]


def test_a_model_of_another_adapter_is_refused(runs, tmp_path):
    with pytest.raises(ValueError, match=r"model.pt: a model of the 'dcp' adapter, not of 'rpmnet'"):
        imatcher_core.load(runs["train"], adapter="rpmnet")
    with pytest.raises(CheckpointError):
        imatcher_core.load(runs["train"] / "metrics.jsonl")  # not a checkpoint
    from imatcher_core.experiments.io.checkpoint import atomic_torch_save, load_checkpoint, with_digest

    ckpt = load_checkpoint(runs["train"] / "model.pt")
    ckpt["config"] = {**ckpt["config"], "adapter": "nobody"}
    atomic_torch_save(with_digest(ckpt), tmp_path / "model.pt")  # a valid file, of an adapter not installed here
    with pytest.raises(ValueError, match=r"model.pt: a model of the adapter 'nobody', which cannot be loaded here"):
        imatcher_core.load(tmp_path)


def test_rpmnet_gets_estimated_normals(tmp_path, capsys):
    from imatcher_core.experiments.train.loop import train

    torch.set_num_threads(1)
    cfg = tiny_train_config(tmp_path / "cache", tmp_path / "rpm", adapter="rpmnet", epochs=1,
                            model_overrides={"num_neighbors": 8}, matcher_config={"feature_dim": 16, "k": 4})
    train(cfg)
    pts = np.random.default_rng(1).normal(size=(200, 3)) * 0.3
    np.save(tmp_path / "s.npy", pts)
    np.save(tmp_path / "t.npy", pts[::-1] + 0.01)
    code, text, _ = _register(capsys, tmp_path / "s.npy", tmp_path / "t.npy", "--model", tmp_path / "rpm")
    assert code == 0 and "normals estimated" in text and "32 of its 200 points" in text
    registrar = imatcher_core.load(tmp_path / "rpm")
    assert registrar.plan.normals and registrar.plan.num_tgt == 1024
    T, _, _ = registrar.register(pts, pts[::-1] + 0.01)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5)


def test_scale_far_off_is_noted(runs, capsys, tmp_path):
    np.save(tmp_path / "mm.npy", np.random.default_rng(2).normal(size=(64, 3)) * 100.0)  # millimetres
    code, text, _ = _register(capsys, tmp_path / "mm.npy", tmp_path / "mm.npy", "--model", runs["train"])
    assert code == 0 and "the model may fail at this scale" in text
    np.save(tmp_path / "far.npy", np.random.default_rng(2).normal(size=(64, 3)) * 0.3 + [5.0, 0.0, 0.0])
    code, text, _ = _register(capsys, tmp_path / "far.npy", tmp_path / "far.npy", "--model", runs["train"])
    assert code == 0 and re.search(r"far\.npy: centred \(its centroid is [45]\.\d+ from the origin", text), text


def test_evaluation_keeps_the_matches_of_its_picture_pairs(tmp_path):
    """``evaluate``'s picture samples carry their kept correspondences (points of the pair), and compare draws them."""
    from imatcher_core.experiments.evaluate.objects import evaluate
    from imatcher_core.experiments.testing import toy_pairs
    from imatcher_core.experiments.train.build import build_patched_model
    from imatcher_core.inference.pictures import plot_match_samples

    torch.set_num_threads(1)
    cfg = tiny_train_config(tmp_path / "cache", tmp_path / "unused")
    net, _ = build_patched_model(cfg)
    pairs = toy_pairs("dcp", count=3)
    result = evaluate(net, imatcher_core.experiments.train.config.load_adapter("dcp"), pairs, picture_indices=(0, 2),
                      progress=False)  # fmt: skip
    assert [s["index"] for s in result.samples] == [0, 2]
    for s in result.samples:
        c = len(s["match_scores"])
        assert s["match_src"].shape == s["match_tgt"].shape == (c, 3) and c > 0
        assert (np.diff(s["match_scores"]) <= 0).all()
        # the matched points are points of the pair's clouds (DCP's matcher sees the inputs themselves)
        src, tgt = pairs[s["index"]]["src"].numpy(), pairs[s["index"]]["tgt"].numpy()
        assert np.abs(s["match_src"][:, None] - src[None]).sum(-1).min(1).max() < 1e-6
        assert np.abs(s["match_tgt"][:, None] - tgt[None]).sum(-1).min(1).max() < 1e-6
    path = plot_match_samples(result, tmp_path / "matches.png", threshold=0.1)
    assert path is not None and path.read_bytes()[:4] == b"\x89PNG"
    result.samples = [{k: v for k, v in s.items() if not k.startswith("match_")} for s in result.samples]
    assert plot_match_samples(result, tmp_path / "none.png", threshold=0.1) is None
    assert not (tmp_path / "none.png").exists()
