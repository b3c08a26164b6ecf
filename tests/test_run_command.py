"""``imatcher run`` on scripts that build the four baselines themselves (the scripts never import imatcher).

DCP and RPMNet are learning3d's; GeoTransformer and LoGDesc are the adapters' stand-ins
(``adapters/*/tests/standin``), which the scripts put on ``sys.path`` as the upstream scripts'
folders would be. Each script writes what it saw (its model's state_dict keys, classes, outputs)
to a JSON file for the test to check.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from imatcher_core.experiments import cli
from imatcher_core.experiments.run import run_script
from imatcher_core.plugin.testing import isolated_import_path

ADAPTERS = Path(__file__).resolve().parents[1] / "adapters"
GEOTR_STANDIN = ADAPTERS / "geotransformer" / "tests" / "standin"
LOGDESC_STANDIN = ADAPTERS / "logdesc" / "tests" / "standin"

DCP_SCRIPT = """
import json, sys
import torch
from learning3d.models import DCP, DGCNN

mode, ckpt, out = sys.argv[1:4]
torch.set_num_threads(1)
torch.manual_seed(0 if mode == "save" else 123)       # a reload must not depend on the fresh init
net = DCP(feature_model=DGCNN(emb_dims=32))
if mode == "load":
    net.load_state_dict(torch.load(ckpt, weights_only=True))  # strict
net = torch.nn.DataParallel(net)
net.eval()
g = torch.Generator().manual_seed(1)
template, source = torch.rand(1, 32, 3, generator=g), torch.rand(1, 32, 3, generator=g)
with torch.no_grad():
    est = net(template, source)["est_T"]
if mode == "save":
    torch.save(net.module.state_dict(), ckpt)
json.dump({"keys": sorted(net.module.state_dict()), "head": type(net.module.head).__name__,
           "est": est.tolist()}, open(out, "w"))
"""


def _write(folder: Path, name: str, body: str) -> Path:
    path = folder / name
    path.write_text(textwrap.dedent(body))
    return path


def _imatcher_keys(seen: dict) -> list[str]:
    return [k for k in seen["keys"] if "imatcher" in k]


def test_dcp_script_checkpoint_round_trip(tmp_path, capsys):
    pytest.importorskip("learning3d")
    script = _write(tmp_path, "train_dcp.py", DCP_SCRIPT)
    ckpt, saved, loaded = tmp_path / "model.t7", tmp_path / "saved.json", tmp_path / "loaded.json"
    options = ["run", "--adapter", "dcp", "--matcher", "imatcher", "--k", "4", "--d", "32", "--"]
    assert cli.main([*options, str(script), "save", str(ckpt), str(saved)]) == 0
    err = capsys.readouterr().err
    assert err.count("imatcher: patched learning3d.models.dcp.DCP with imatcher_dcp, matcher='imatcher'") == 1
    first = json.loads(saved.read_text())
    assert first["head"] == "SVDHeadWithIMatcher"
    assert any(k.startswith("head.imatcher.imatcher.") for k in first["keys"])  # the script's own checkpoint
    # the checkpoint loads back (strict) under the same options, and the model gives the same pose
    assert cli.main([*options, str(script), "load", str(ckpt), str(loaded)]) == 0
    second = json.loads(loaded.read_text())
    assert capsys.readouterr().err.count("imatcher: patched") == 1
    assert second["keys"] == first["keys"] and second["est"] == first["est"]
    # without imatcher run the script's own (unpatched) DCP refuses it: the iMatcher weights are in it
    assert run_script(script, ["load", str(ckpt), str(tmp_path / "plain.json")]) == 1
    err = capsys.readouterr().err
    assert "Unexpected key(s)" in err and '"head.imatcher.imatcher.' in err and "imatcher: patched" not in err


def test_dcp_sinkhorn_and_unpatched_keys(tmp_path):
    pytest.importorskip("learning3d")
    script = _write(tmp_path, "train_dcp.py", DCP_SCRIPT)
    plain, sink = tmp_path / "plain.json", tmp_path / "sink.json"
    assert run_script(script, ["save", str(tmp_path / "a.t7"), str(plain)]) == 0
    assert cli.main(["run", "--adapter", "dcp", "--matcher", "sinkhorn", "--quiet", "--", str(script), "save",
                     str(tmp_path / "b.t7"), str(sink)]) == 0  # fmt: skip
    plain_seen, sink_seen = json.loads(plain.read_text()), json.loads(sink.read_text())
    assert plain_seen["head"] == "SVDHead" and not _imatcher_keys(plain_seen)
    assert sink_seen["head"] == "SVDHeadWithIMatcher" and plain_seen["est"] != sink_seen["est"]


def test_rpmnet_script(tmp_path, capsys):
    pytest.importorskip("learning3d")
    out = tmp_path / "seen.json"
    script = _write(tmp_path, "train_rpmnet.py", f"""
        import json
        import torch
        from learning3d.models import PPFNet, RPMNet

        def build():
            return RPMNet(feature_model=PPFNet(emb_dims=32, radius=0.5, num_neighbors=8))

        torch.manual_seed(0)
        net = build().eval()
        g = torch.Generator().manual_seed(2)
        with torch.no_grad():
            result = net(torch.rand(1, 24, 3, generator=g), torch.rand(1, 24, 3, generator=g), max_iterations=1)
        json.dump({{"keys": sorted(net.state_dict()), "cls": type(net).__name__,
                    "T": list(result["est_T"].shape)}}, open({str(out)!r}, "w"))
    """)
    assert cli.main(["run", "--adapter", "rpmnet", "--k", "4", "--d", "32", "--", str(script)]) == 0
    seen = json.loads(out.read_text())
    assert seen["cls"] == "RPMNetWithIMatcher" and seen["T"] == [1, 4, 4]
    assert any(k.startswith("imatcher.imatcher.") for k in seen["keys"])
    assert "patched learning3d.models.rpmnet.RPMNet with imatcher_rpmnet" in capsys.readouterr().err


def test_geotransformer_standin_script(tmp_path, capsys):
    out = tmp_path / "seen.json"
    script = _write(tmp_path, "trainval.py", f"""
        import json, sys
        import torch
        sys.path[:0] = [{str(GEOTR_STANDIN / "experiments" / "geotransformer.standin")!r}, {str(GEOTR_STANDIN)!r}]
        from model import create_model, make_batch, make_cfg   # as experiments/<name>/trainval.py does

        torch.manual_seed(0)
        model = create_model(make_cfg()).eval()
        with torch.no_grad():
            output = model(make_batch())
        json.dump({{"keys": sorted(model.state_dict()), "scores": list(output["matching_scores"].shape),
                    "k": model.imatcher.config.k}}, open({str(out)!r}, "w"))
    """)
    with isolated_import_path(tmp_path, ("model", "geotransformer")):
        status = cli.main(["run", "--adapter", "geotransformer", "--k", "3", "--d", "8", "--", str(script)])
    assert status == 0, capsys.readouterr().err
    seen = json.loads(out.read_text())
    assert seen["k"] == 3 and any(k.startswith("imatcher.") for k in seen["keys"])
    assert seen["scores"][1] == seen["scores"][2] == 9  # (P, K+1, K+1), num_points_in_patch 8
    assert "patched model.GeoTransformer with imatcher_geotransformer" in capsys.readouterr().err


def test_logdesc_standin_script(tmp_path, capsys):
    out = tmp_path / "seen.json"
    script = _write(tmp_path, "train.py", f"""
        import json, sys
        import torch
        sys.path.insert(0, {str(LOGDESC_STANDIN)!r})
        from models.LoGDesc_reg import LoGDesc_reg, make_batch

        torch.manual_seed(0)
        net = torch.nn.DataParallel(LoGDesc_reg({{"descriptor_dim": 16}}).double()).eval()
        with torch.no_grad():
            output = net(make_batch())
        json.dump({{"keys": sorted(net.state_dict()), "estimator": output["estimator"],
                    "scores": list(output["imatcher_scores"].shape)}}, open({str(out)!r}, "w"))
    """)
    with isolated_import_path(tmp_path, ("models",)):
        status = cli.main(["run", "--adapter", "logdesc", "--k", "4", "--d", "16", "--", str(script)])
    assert status == 0, capsys.readouterr().err
    seen = json.loads(out.read_text())
    assert seen["estimator"] == "mutual_top1" and seen["scores"] == [2, 24, 20]
    assert any(k.startswith("module.imatcher.") for k in seen["keys"])
    assert "patched models.LoGDesc_reg.LoGDesc_reg with imatcher_logdesc" in capsys.readouterr().err


@pytest.mark.slow
def test_the_command_in_its_own_process(tmp_path):
    """The real entry point: exit status of the script, its uncaught exception, the stderr line."""
    pytest.importorskip("learning3d")
    script = _write(tmp_path, "main.py", """
        import sys
        import torch
        from learning3d.models import DCP, DGCNN
        net = DCP(feature_model=DGCNN(emb_dims=16))
        assert sys.path[0] == sys.argv[1] and __name__ == "__main__"
        assert any("imatcher" in k for k in net.state_dict())
        if sys.argv[2] == "raise":
            raise KeyError("from the script")
        sys.exit(5)
    """)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    base = [sys.executable, "-m", "imatcher_core.experiments.cli", "run", "--adapter", "dcp", "--k", "4", "--d", "16",
            "--", str(script), str(tmp_path.resolve())]  # fmt: skip
    done = subprocess.run([*base, "exit"], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 5, done.stderr[-3000:]
    assert done.stderr.count("imatcher: patched learning3d.models.dcp.DCP") == 1
    done = subprocess.run([*base, "raise"], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 1 and "KeyError: 'from the script'" in done.stderr
    assert "Traceback (most recent call last)" in done.stderr and "runpy" not in done.stderr


# ---------------------------------------------------------------------------------------------
# The original repositories' model code (scripts that build the model as their main.py / train.py do),
# when an environment variable names a checkout.


def _checkout(env: str) -> Path:
    root = os.environ.get(env)
    if not root:
        pytest.skip(f"set {env} to a checkout to run this test")
    return Path(root)


@pytest.mark.upstream
def test_wangyueft_dcp_model_under_imatcher_run(tmp_path, capsys):
    """WangYueFt/dcp: ``main.py`` does ``from model import DCP`` and ``net = DCP(args)``."""
    root = _checkout("IMATCHER_DCP_SRC")
    out = tmp_path / "seen.json"
    script = _write(tmp_path, "main.py", f"""
        import argparse, json, sys
        import torch
        sys.path.insert(0, {str(root)!r})
        from model import DCP
        args = argparse.Namespace(emb_dims=32, cycle=False, emb_nn="pointnet", pointer="transformer", head="svd",
                                  n_blocks=1, dropout=0.0, ff_dims=64, n_heads=4)
        net = DCP(args).eval()   # PointNet embedding: the repository's DGCNN hard-codes cuda
        src = torch.rand(2, 3, 32, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            rot_ab, t_ab, rot_ba, t_ba = net(src, src + 0.05)
        json.dump({{"keys": sorted(net.state_dict()), "rot": list(rot_ab.shape)}}, open({str(out)!r}, "w"))
    """)
    with isolated_import_path(tmp_path, ("model", "util")):
        assert cli.main(["run", "--adapter", "dcp", "--k", "4", "--d", "32", "--", str(script)]) == 0
    seen = json.loads(out.read_text())
    assert seen["rot"] == [2, 3, 3] and any(k.startswith("head.imatcher.imatcher.") for k in seen["keys"])
    assert "patched model.DCP with imatcher_dcp" in capsys.readouterr().err


@pytest.mark.upstream
def test_yewzijian_rpmnet_model_under_imatcher_run(tmp_path, capsys):
    """yewzijian/RPMNet: ``train.py`` builds ``models.rpmnet.get_model(args)``, an ``RPMNetEarlyFusion``."""
    root = _checkout("IMATCHER_RPMNET_SRC")
    out = tmp_path / "seen.json"
    script = _write(tmp_path, "train.py", f"""
        import argparse, json, sys
        import torch
        sys.path.insert(0, {str(root / "src")!r})
        from models.rpmnet import get_model
        args = argparse.Namespace(no_slack=False, num_sk_iter=5, features=["ppf", "dxyz", "xyz"], feat_dim=32,
                                  radius=0.5, num_neighbors=8)
        net = get_model(args).eval()
        g = torch.Generator().manual_seed(0)
        xyz = torch.rand(1, 24, 3, generator=g)
        normals = torch.nn.functional.normalize(torch.randn(1, 24, 3, generator=g), dim=-1)
        data = {{"points_src": torch.cat([xyz, normals], -1), "points_ref": torch.cat([xyz + 0.02, normals], -1)}}
        with torch.no_grad():
            transforms, endpoints = net(data, 2)
        json.dump({{"keys": sorted(net.state_dict()), "cls": type(net).__name__, "n": len(transforms)}},
                  open({str(out)!r}, "w"))
    """)
    with isolated_import_path(tmp_path, ("models", "common")):
        assert cli.main(["run", "--adapter", "rpmnet", "--k", "4", "--", str(script)]) == 0
    seen = json.loads(out.read_text())
    assert seen["cls"] == "RPMNetEarlyFusionWithIMatcher" and seen["n"] == 2
    assert any(k.startswith("imatcher.imatcher.") for k in seen["keys"])
    err = capsys.readouterr().err
    assert err.count("imatcher: patched models.rpmnet.RPMNetEarlyFusion with imatcher_rpmnet") == 1


UPSTREAM_THEN_EVAL = """
import sys
import torch
from learning3d.models import DCP, DGCNN
net = DCP(feature_model=DGCNN(emb_dims=32))
net.load_state_dict(torch.load(sys.argv[1], weights_only=True))   # an upstream checkpoint
net.eval()
g = torch.Generator().manual_seed(1)
with torch.no_grad():
    net(torch.rand(1, 32, 3, generator=g), torch.rand(1, 32, 3, generator=g))
print("evaluated")
"""


def test_the_run_says_what_it_patched_and_fails_when_nothing_was(tmp_path, capsys):
    pytest.importorskip("learning3d")
    script = _write(tmp_path, "train_dcp.py", DCP_SCRIPT)
    out = [str(tmp_path / "m.t7"), str(tmp_path / "o.json")]
    assert cli.main(["run", "--adapter", "dcp", "--k", "4", "--d", "32", "--", str(script), "save", *out]) == 0
    err = capsys.readouterr().err
    assert "imatcher run: patched 1 model(s) with imatcher_dcp (matcher='imatcher'): learning3d.models.dcp.DCP" in err
    # the script builds a DCP, the command names RPMNet: nothing is patched, and that is an error
    assert cli.main(["run", "--adapter", "rpmnet", "--", str(script), "save", *out]) == 120
    err = capsys.readouterr().err
    assert "imatcher run: error: the script built no model that imatcher_rpmnet patches" in err
    assert cli.main(["run", "--adapter", "rpmnet", "--allow-unpatched", "--", str(script), "save", *out]) == 0
    assert "imatcher run: warning: the script built no model" in capsys.readouterr().err


def test_an_upstream_checkpoint_evaluated_under_imatcher_run_is_an_error(tmp_path, capsys, monkeypatch):
    pytest.importorskip("learning3d")
    from imatcher_core.plugin import ALLOW_UNTRAINED_ENV

    monkeypatch.delenv(ALLOW_UNTRAINED_ENV, raising=False)
    import torch
    from learning3d.models import DCP, DGCNN

    torch.save(DCP(feature_model=DGCNN(emb_dims=32)).state_dict(), tmp_path / "upstream.t7")  # no imatcher keys
    script = _write(tmp_path, "test_dcp.py", UPSTREAM_THEN_EVAL)
    ckpt = str(tmp_path / "upstream.t7")
    assert cli.main(["run", "--adapter", "dcp", "--k", "4", "--d", "32", "--", str(script), ckpt]) == 1
    captured = capsys.readouterr()
    assert "MatcherWeightsNotLoadedError: imatcher_dcp: the matcher's weights were neither trained nor loaded" in \
        captured.err and "test_dcp.py:" in captured.err and "evaluated" not in captured.out
    assert cli.main(["run", "--adapter", "dcp", "--k", "4", "--d", "32", "--allow-untrained", "--", str(script),
                     ckpt]) == 0
    assert "evaluated" in capsys.readouterr().out
    assert ALLOW_UNTRAINED_ENV not in __import__("os").environ  # restored after the run


@pytest.mark.parametrize(("option", "names"), [
    (["-o", "k=0"], "k=0: k must be"),
    (["--d", "30"], "feature_dim=30"),
    (["-o", "feature_dim=4"], "feature_dim=4: feature_dim=4 must be divisible by num_groups"),
])
def test_matcher_option_values_are_checked_before_the_script_runs(tmp_path, capsys, option, names):
    script = _write(tmp_path, "never.py", "print('ran')\n")
    assert cli.main(["run", "--adapter", "dcp", *option, "--", str(script)]) == 1
    captured = capsys.readouterr()
    assert f"imatcher_dcp: invalid matcher option(s) {names}" in captured.err and "ran" not in captured.out
    assert "Traceback" not in captured.err


@pytest.mark.parametrize(("option", "names"), [(["-o", "k=abc"], "k must be an integer, got 'abc'"),
                                               (["-o", "use_gcnn=maybe"], "use_gcnn must be True or False")])
def test_matcher_option_types_are_checked_before_the_script_runs(tmp_path, capsys, option, names):
    script = _write(tmp_path, "never.py", "print('ran')\n")
    assert cli.main(["run", "--adapter", "dcp", *option, "--", str(script)]) == 1
    captured = capsys.readouterr()
    assert names in captured.err and "ran" not in captured.out
