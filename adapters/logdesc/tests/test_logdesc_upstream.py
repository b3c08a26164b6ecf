"""Against a real LoGDesc checkout (karim416/LoGDesc), named by IMATCHER_LOGDESC_SRC.

Only ``models/``, ``modules/`` and ``_init_paths.py`` are needed; ``open3d`` (imported, unused by
the model) is replaced by an empty module when absent. Runs the real ``LoGDesc_reg`` (1 layer pair)
in float64 on a tiny input, unpatched, patched (sinkhorn parity, iMatcher), unpatched again.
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
from imatcher_logdesc import ADAPTER, evaluate_mvp, extract_matches, is_patched, patch, patched, unpatch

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
    for key, value in extract_matches(out["scores"]).items():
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
            output = net(torch.load({str(batch_path)!r}))
        json.dump({{"keys": sorted(net.state_dict()), "shape": list(output["imatcher_scores"].shape)}},
                  open({str(out)!r}, "w"))
    """))
    with patch_on_construction(ADAPTER, "imatcher", k=12, log=print):
        assert run_script(script, keep_path=True) == 0
    seen = json.loads(out.read_text())
    assert seen["shape"] == [1, 48, 48] and any(k.startswith("module.imatcher.") for k in seen["keys"])
    assert "patched models.LoGDesc_reg.LoGDesc_reg with imatcher_logdesc" in capsys.readouterr().out
