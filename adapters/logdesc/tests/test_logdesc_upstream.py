"""Against a real LoGDesc checkout (karim416/LoGDesc), named by IMATCHER_LOGDESC_SRC.

Needs ``models/``, ``modules/``, ``_init_paths.py`` and ``MVP_RG/`` (its ``pcd.py`` and
``registration/dataset.py``: the keypoints, LRFs and local features the trainer builds with them),
and ``einops``; ``open3d`` (imported, unused by what runs) is replaced by an empty module when
absent. Runs the real ``LoGDesc_reg`` (1 layer pair) in float64 on a tiny input, unpatched, patched
(sinkhorn parity, iMatcher), unpatched again; then trains it (``imatcher train``'s trainer) for a
few steps on a tiny MVP-RG h5 pair in the real layout: the gap loss falls and a resumed run ends
bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import random
import sys
import textwrap
import types

import numpy as np
import pytest
import torch
from imatcher_logdesc import ADAPTER, evaluate_mvp, is_patched, patch, patched, unpatch
from imatcher_logdesc.adapter import extract_mutual_matches

from imatcher_core.experiments.run import run_script
from imatcher_core.plugin.construction import patch_on_construction

SRC = os.environ.get("IMATCHER_LOGDESC_SRC")
pytestmark = [pytest.mark.upstream, pytest.mark.skipif(not SRC, reason="IMATCHER_LOGDESC_SRC not set")]
_NAMES = ("models", "modules", "_init_paths")


@pytest.fixture
def real_logdesc(monkeypatch):
    saved = {k: v for k, v in sys.modules.items() if k.split(".")[0] in _NAMES}
    for k in saved:
        del sys.modules[k]
    monkeypatch.syspath_prepend(SRC)
    if importlib.util.find_spec("open3d") is None:
        monkeypatch.setitem(sys.modules, "open3d", types.ModuleType("open3d"))
    try:
        yield importlib.import_module("models.LoGDesc_reg")
    finally:
        for k in [k for k in sys.modules if k.split(".")[0] in _NAMES]:
            del sys.modules[k]
        sys.modules.update(saved)


def _batch(b=1, n=48, seed=0):
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(b, n, 3, 3, generator=g))
    pc0 = torch.rand(b, n, 3, generator=g)
    gt = torch.eye(4).repeat(b, 1, 1)
    gt[:, :3, 3] = 0.05
    data = {"pc0": pc0, "pc1": pc0 + 0.05, "lrfs_i": q, "lrfs_j": q, "T_gt": gt}
    for key in ("planarity", "omnivariance", "anisotropy"):
        data[key + "0"] = torch.rand(b, n, 1, generator=g)
        data[key + "1"] = data[key + "0"].clone()
    return data


def test_real_logdesc_patch_cycle(real_logdesc):
    torch.manual_seed(0)
    config = {"descriptor_dim": 132, "L": 1, "GNN_layers": ["self", "cross"], "use_kpt": False, "lr": 1e-4,
              "sinkhorn_iterations": 50}
    model = real_logdesc.LoGDesc_reg(config).double().eval()
    fn = real_logdesc.log_optimal_transport
    keys = set(model.state_dict())
    batch = _batch()
    def run():  # the real model draws random numbers (surface construction): seed every call
        torch.manual_seed(1)
        np.random.seed(1)  # noqa: NPY002 (upstream draws from the legacy global RNG)
        random.seed(1)
        return model(batch)

    with torch.no_grad():
        base = run()
        torch.testing.assert_close(run()["scores"], base["scores"], rtol=0, atol=0)
        with patched(model, "sinkhorn"):
            same = run()
        torch.testing.assert_close(same["scores"], base["scores"], rtol=1e-10, atol=1e-10)
        patch(model, k=12)
        assert is_patched(model) and real_logdesc.log_optimal_transport is fn
        out = run()
    assert out["scores"].shape == base["scores"].shape and out["scores"].dtype == torch.float64
    assert out["estimator"] == "mutual_top1"  # evaluation with the iMatcher: the paper's mutual top-1 pairs
    for key, value in extract_mutual_matches(out["scores"]).items():
        torch.testing.assert_close(value, out[key])
    metrics = evaluate_mvp(model, [batch])
    assert set(metrics) >= {"RRE", "RTE", "L_RMSE", "recall"}
    unpatch(model)
    assert set(model.state_dict()) == keys
    with torch.no_grad():
        torch.testing.assert_close(run()["scores"], base["scores"], rtol=0, atol=0)


def test_real_logdesc_under_imatcher_run(real_logdesc, tmp_path, capsys):
    """A script building the checkout's ``LoGDesc_reg`` (as its training script does) run under ``imatcher run``."""
    batch_path, out = tmp_path / "batch.pt", tmp_path / "seen.json"
    torch.save(_batch(), batch_path)
    script = tmp_path / "train.py"
    script.write_text(textwrap.dedent(f"""
        import json
        import torch
        from models.LoGDesc_reg import LoGDesc_reg
        config = {{"descriptor_dim": 132, "L": 1, "GNN_layers": ["self", "cross"], "use_kpt": False, "lr": 1e-4,
                   "sinkhorn_iterations": 50}}
        net = torch.nn.DataParallel(LoGDesc_reg(config).double()).eval()
        with torch.no_grad():
            output = net(torch.load({str(batch_path)!r}, weights_only=True))
        json.dump({{"keys": sorted(net.state_dict()), "shape": list(output["imatcher_scores"].shape)}},
                  open({str(out)!r}, "w"))
    """))
    with patch_on_construction(ADAPTER, "imatcher", k=12, log=print):
        assert run_script(script, keep_path=True) == 0
    seen = json.loads(out.read_text())
    assert seen["shape"] == [1, 48, 48] and any(k.startswith("module.imatcher.") for k in seen["keys"])
    assert "patched models.LoGDesc_reg.LoGDesc_reg with imatcher_logdesc" in capsys.readouterr().out


# --------------------------------------------------------------------------- training the real LoGDesc_reg


def _write_mvp_rg(folder, n_train=6, n_test=3, points=160, seed=0):
    """A tiny MVP-RG pair of h5 files in the real layout (keys of MVP_Train_RG.h5 / MVP_Test_RG.h5)."""
    import h5py

    rng = np.random.default_rng(seed)

    def view_pair():
        radii = rng.uniform(0.3, 0.6, 3)
        surf = rng.normal(size=(4 * points, 3))
        surf = surf / np.linalg.norm(surf, axis=1, keepdims=True) * radii
        a, b = surf[surf[:, 0] > -0.2][:points], surf[surf[:, 0] < 0.2][:points]
        return a.astype(np.float32), b.astype(np.float32), surf[:points].astype(np.float32)

    folder.mkdir(parents=True, exist_ok=True)
    with h5py.File(folder / "MVP_Train_RG.h5", "w") as f:
        pairs = [view_pair() for _ in range(n_train)]
        f["src"], f["tgt"], f["complete"] = (np.stack([p[i] for p in pairs]) for i in range(3))
        f["cat_label"] = np.arange(n_train, dtype=np.int32) % 2
        f["match_level"] = np.ones(n_train, dtype=np.int32)
        group = f.create_group("match_id")
        for i in range(n_train):
            group[str(i)] = np.stack([np.arange(8), np.arange(8)], 1).astype(np.int32)
    with h5py.File(folder / "MVP_Test_RG.h5", "w") as f:
        pairs = [view_pair() for _ in range(n_test)]
        transforms = np.tile(np.eye(4, dtype=np.float32), (n_test, 1, 1))
        transforms[:, :3, 3] = rng.uniform(-0.1, 0.1, (n_test, 3))
        f["rotated_src"] = np.stack([p[0] for p in pairs])
        f["rotated_tgt"] = np.stack([p[1] + t[:3, 3] for p, t in zip(pairs, transforms)])
        f["transforms"], f["rot_level"] = transforms, np.zeros(n_test, dtype=np.int32)
        f["match_level"], f["cat_label"] = np.ones(n_test, dtype=np.int32), np.zeros(n_test, dtype=np.int32)
        f["pose_src"] = f["pose_tgt"] = np.tile(np.eye(4, dtype=np.float32), (n_test, 1, 1))


def _train_cfg(tmp_path, name, **kw):
    from imatcher_core.experiments.datasets.options import DataOptions
    from imatcher_core.experiments.train.config import TrainConfig

    base = {"adapter": "logdesc", "preset": "mvp", "data": f"mvp:{tmp_path / 'mvp'}", "epochs": 3, "batch_size": 2,
            "lr": 3e-3, "out_dir": str(tmp_path / name), "progress": False, "threads": 1,
            "data_options": DataOptions(max_rotation_deg=0.0),
            "model_overrides": {"L": 1, "num_keypoints": 48, "patch_points": 32},
            "matcher_config": {"feature_dim": 32, "k": 8}}
    base.update(kw)
    return TrainConfig(**base)


def _fixed_gap_loss(cfg, net):
    from imatcher_logdesc import estimate, gap_loss, set_ground_truth

    from imatcher_core.experiments.datasets.resolve import resolve_data
    from imatcher_core.experiments.train.config import data_options_for

    bundle = resolve_data(cfg.data, data_options_for(cfg), seed=cfg.seed)
    items = [bundle.train[i] for i in range(4)]
    src, tgt = torch.stack([it["src"] for it in items]), torch.stack([it["tgt"] for it in items])
    gt = torch.stack([it["transform"] for it in items]).double()
    net.train()
    set_ground_truth(net, gt)
    torch.manual_seed(3)
    np.random.seed(3)  # noqa: NPY002 (the real surface construction draws from the global streams)
    with torch.no_grad():
        estimate(net, src, tgt)
        return float(gap_loss(net, gt, 0.05))


def test_real_logdesc_trains_and_resumes_exactly(real_logdesc, monkeypatch, tmp_path):
    from imatcher_core.experiments.train.build import build_patched_model
    from imatcher_core.experiments.train.loop import train

    monkeypatch.setenv("IMATCHER_LOGDESC_SRC", SRC)
    _write_mvp_rg(tmp_path / "mvp")
    cfg = _train_cfg(tmp_path, "full")
    before = _fixed_gap_loss(cfg, build_patched_model(cfg)[0])
    full = train(cfg)
    assert full.finished and type(full.model).__mro__[1] is real_logdesc.LoGDesc_reg
    a = {k: v.clone() for k, v in full.model.state_dict().items()}  # before the training-mode forward below
    after = _fixed_gap_loss(cfg, full.model)
    assert after < before, (before, after)
    part = train(_train_cfg(tmp_path, "part", stop_after_steps=4))  # mid epoch 2 (3 steps per epoch)
    assert not part.finished
    rest = train(_train_cfg(tmp_path, "part", resume=True))
    b = rest.model.state_dict()
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    assert [r["loss"] for r in full.history] == [r["loss"] for r in rest.history]
