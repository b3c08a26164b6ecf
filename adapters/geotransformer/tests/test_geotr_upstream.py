"""Against a real GeoTransformer checkout (qinzheng93/GeoTransformer), named by IMATCHER_GEOTRANSFORMER_SRC.

Needs the checkout's compiled ``geotransformer.ext`` (CPU C++ sources), ``easydict``, ``einops``, ``ipdb``
and ``IPython`` (``open3d`` is replaced by a PLY-reading shim when absent).
Without CUDA the upstream ``.cuda()`` calls are made no-ops for the duration of each test
(``torch.Tensor.cuda`` monkeypatched to return the tensor itself), so the real code runs on CPU.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import sys
import textwrap
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from imatcher_geotransformer import (
    ADAPTER,
    imatcher_dense_matching,
    is_patched,
    patch,
    patched,
    sinkhorn_dense_matching,
    unpatch,
)

from imatcher_core.experiments.run import run_script
from imatcher_core.matcher import IMatcher
from imatcher_core.plugin.construction import patch_on_construction

SRC = os.environ.get("IMATCHER_GEOTRANSFORMER_SRC")
pytestmark = [
    pytest.mark.upstream,
    pytest.mark.slow,
    pytest.mark.skipif(not SRC, reason="IMATCHER_GEOTRANSFORMER_SRC not set"),
]
EXPERIMENT = "geotransformer.kitti.stage5.gse.k3.max.oacl.stage2.sinkhorn"
_NAMES = ("geotransformer", "config", "model", "backbone", "loss", "dataset")


def _open3d_shim() -> types.ModuleType:
    """Just enough of ``open3d`` for KPConv's kernel loading: ``io.read_point_cloud`` of a binary PLY."""

    def read_point_cloud(path: str) -> types.SimpleNamespace:
        data = Path(path).read_bytes()
        end = data.index(b"end_header\n") + len(b"end_header\n")
        header = data[:end].decode().splitlines()
        count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
        kind = "<f8" if "property float64 x" in header or "property double x" in header else "<f4"
        return types.SimpleNamespace(points=np.frombuffer(data[end:], dtype=kind, count=3 * count).reshape(count, 3))

    o3d = types.ModuleType("open3d")
    o3d.io = types.SimpleNamespace(read_point_cloud=read_point_cloud)
    return o3d


@pytest.fixture
def upstream(monkeypatch):
    root = Path(SRC)
    saved = {k: v for k, v in sys.modules.items() if k.split(".")[0] in _NAMES}
    for k in saved:
        del sys.modules[k]
    monkeypatch.syspath_prepend(str(root / "experiments" / EXPERIMENT))
    monkeypatch.syspath_prepend(str(root))
    if not torch.cuda.is_available():
        monkeypatch.setattr(torch.Tensor, "cuda", lambda self, *a, **k: self)
    if importlib.util.find_spec("open3d") is None:
        monkeypatch.setitem(sys.modules, "open3d", _open3d_shim())
    device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        yield device
    finally:
        for k in [k for k in sys.modules if k.split(".")[0] in _NAMES]:
            del sys.modules[k]
        sys.modules.update(saved)


def test_real_sinkhorn_parity(upstream):
    from geotransformer.modules.sinkhorn import LearnableLogOptimalTransport

    torch.manual_seed(0)
    ot = LearnableLogOptimalTransport(100).to(upstream)
    scores = torch.randn(6, 16, 16, device=upstream)
    rm = torch.rand(6, 16, device=upstream) > 0.3
    cm = torch.rand(6, 16, device=upstream) > 0.3
    rm[:, 0] = cm[:, 0] = True
    torch.testing.assert_close(sinkhorn_dense_matching(ot, scores, rm, cm, chunk_size=4), ot(scores, rm, cm))


def test_real_local_global_registration_takes_imatcher_scores(upstream):
    from geotransformer.modules.geotransformer import LocalGlobalRegistration

    torch.manual_seed(0)
    p, k, c = 8, 32, 32
    ref = torch.rand(p, k, 3, device=upstream)
    src = ref + 0.01 * torch.randn_like(ref)
    feats = torch.randn(p, k, c, device=upstream)
    masks = torch.ones(p, k, dtype=torch.bool, device=upstream)
    matcher = IMatcher(feature_dim=c, k=4).to(upstream).eval()
    with torch.no_grad():
        scores = imatcher_dense_matching(matcher, ref, src, feats, feats + 0.01, masks, masks)
        lgr = LocalGlobalRegistration(2, 0.6, mutual=True, confidence_threshold=0.0)
        ref_c, src_c, corr_scores, transform = lgr(ref, src, masks, masks, scores[:, :-1, :-1], torch.ones(p))
    assert transform.shape == (4, 4) and torch.isfinite(transform).all() and ref_c.shape[0] > 0


def _scene(seed, n=6000):
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-15, 15, (n // 2, 2)), rng.normal(0, 0.05, n // 2)]
    boxes = np.c_[rng.uniform(-15, 15, (n // 2, 2)), rng.uniform(0, 3, n // 2)]
    boxes[:, :2] = np.round(boxes[:, :2] / 3.0) * 3.0 + rng.normal(0, 0.3, (n // 2, 2))
    return np.concatenate([ground, boxes]).astype(np.float32)


def _batch(cfg, device):
    from geotransformer.utils.data import registration_collate_fn_stack_mode

    ref = _scene(0)
    angle = 0.05
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]], np.float32)
    t = np.array([0.5, -0.3, 0.0], np.float32)
    src = (ref - t) @ rot  # ref = R src + t
    transform = np.eye(4, dtype=np.float32)
    transform[:3, :3], transform[:3, 3] = rot, t
    item = {"ref_points": ref, "src_points": src, "ref_feats": np.ones((len(ref), 1), np.float32),
            "src_feats": np.ones((len(src), 1), np.float32), "transform": transform}
    batch = registration_collate_fn_stack_mode(
        [item], cfg.backbone.num_stages, cfg.backbone.init_voxel_size, cfg.backbone.init_radius, [400] * 5
    )

    def move(x):
        if isinstance(x, torch.Tensor):
            return x.to(device)
        if isinstance(x, list):
            return [move(v) for v in x]
        return x

    return {k: move(v) for k, v in batch.items()}


def test_real_kitti_model_end_to_end(upstream, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    config = importlib.import_module("config")
    model_module = importlib.import_module("model")
    loss_module = importlib.import_module("loss")
    cfg = config.make_cfg()
    torch.manual_seed(0)
    model = model_module.create_model(cfg).to(upstream).eval()
    keys = set(model.state_dict())
    batch = _batch(cfg, upstream)
    with torch.no_grad():
        base = model(batch)
        with patched(model, "sinkhorn"):
            same = model(batch)
        torch.testing.assert_close(same["matching_scores"], base["matching_scores"])
        patch(model, "imatcher", k=32)
        assert is_patched(model) and model.imatcher.config.k == 32
        out = model(batch)
    p = out["ref_node_corr_knn_points"].shape[0]
    k = cfg.model.num_points_in_patch
    assert out["matching_scores"].shape == (p, k + 1, k + 1)
    assert torch.isfinite(out["estimated_transform"]).all()
    # training: GT superpoint pairs, real FineMatchingLoss / OverallLoss, gradients into iMatcher
    model.train()
    out = model(batch)
    losses = loss_module.OverallLoss(cfg)(out, batch)
    losses["loss"].backward()
    assert torch.isfinite(losses["f_loss"])
    assert any(q.grad is not None and q.grad.abs().sum() > 0 for q in model.imatcher.parameters())
    model.eval()
    unpatch(model)
    assert set(model.state_dict()) == keys
    with torch.no_grad():
        again = model(batch)
    torch.testing.assert_close(again["matching_scores"], base["matching_scores"])


def test_real_model_under_imatcher_run(upstream, tmp_path, monkeypatch, capsys):
    """The experiment's own construction (``config.make_cfg``, ``model.create_model``, as its ``test.py`` does),
    run as a script under ``imatcher run``'s hook, then one forward."""
    monkeypatch.chdir(tmp_path)
    batch_path, out = tmp_path / "batch.pt", tmp_path / "seen.json"
    torch.save(_batch(importlib.import_module("config").make_cfg(), upstream), batch_path)
    script = tmp_path / "test.py"
    script.write_text(textwrap.dedent(f"""
        import json
        import torch
        from config import make_cfg
        from model import create_model
        model = create_model(make_cfg()).to({upstream!r}).eval()
        with torch.no_grad():
            output = model(torch.load({str(batch_path)!r}, weights_only=False))
        json.dump({{"keys": sorted(model.state_dict()), "scores": list(output["matching_scores"].shape),
                   "finite": bool(torch.isfinite(output["estimated_transform"]).all())}}, open({str(out)!r}, "w"))
    """))
    assert "model" not in sys.modules  # imported by the script: the hook finds it on import
    with patch_on_construction(ADAPTER, "imatcher", k=32, log=print):
        assert run_script(script, keep_path=True) == 0
    seen = json.loads(out.read_text())
    assert seen["finite"] and seen["scores"][1] == seen["scores"][2]
    assert any(k.startswith("imatcher.") for k in seen["keys"])
    assert "patched model.GeoTransformer with imatcher_geotransformer" in capsys.readouterr().out


def test_real_compare_fine_tunes_from_an_upstream_snapshot(upstream, tmp_path, monkeypatch):
    """``imatcher compare`` on the checkout's real 3DMatch experiment: ``--init`` from a snapshot in upstream's
    layout (``{"epoch", "iteration", "model"}``), both arms trained one epoch, evaluated on the same pairs."""
    import imatcher_geotransformer as geotr

    from imatcher_core.experiments.compare.command import compare
    from imatcher_core.experiments.datasets.options import DataOptions
    from imatcher_core.experiments.train.config import TrainConfig

    monkeypatch.chdir(tmp_path)
    name = "geotransformer.3dmatch.stage4.gse.k3.max.oacl.stage2.sinkhorn"
    overrides = geotr.upstream_overrides("3dmatch", SRC, name)
    torch.manual_seed(3)
    donor = geotr.build_model("3dmatch", **overrides)
    snapshot = tmp_path / "geotransformer-3dmatch.pth.tar"
    torch.save({"epoch": 40, "iteration": 0, "model": donor.state_dict()}, snapshot)
    data = DataOptions(scene_point_limit=2000, synth_scene_rooms=(1, 1, 1), synth_scene_fragments=6,
                       max_train_pairs=2, max_test_pairs=2)  # fmt: skip
    base = TrainConfig(adapter="geotransformer", preset="3dmatch", epochs=1, data_options=data,
                       model_overrides=overrides, init_checkpoint=str(snapshot), cache_dir=str(tmp_path / "cache"),
                       progress=False)  # fmt: skip
    with pytest.warns(UserWarning, match=rf"loaded {len(donor.state_dict())} tensor\(s\); \d+ iMatcher weight"):
        result = compare(base, out_dir=tmp_path / "cmp", plots=False)
    record = json.loads((tmp_path / "cmp" / "results.json").read_text())
    assert record["model"].startswith(f"GeoTransformer experiment `{name}`") and record["identical_initial_backbone"]
    assert len(record["runs"][0]["config"]["model_overrides"]["neighbor_limits"]) == 4
    for r in result.results:
        assert r.summary["num_pairs"] == 2 and np.isfinite(r.per_pair["rre"]).all()
