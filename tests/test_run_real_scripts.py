"""``imatcher run`` on the REAL upstream scripts, unmodified, each in its own process.

Each test is skipped unless its environment variable names a checkout:

* ``IMATCHER_DCP_SRC`` (WangYueFt/dcp): ``main.py`` trains 1 epoch on a tiny ModelNet40 h5 set written
  into a temporary copy of the checkout (its ``data.py`` reads ``<repo>/data/modelnet40_ply_hdf5_2048``
  and ``main.py`` writes ``checkpoints/`` in its working directory), then ``main.py --eval --model_path``
  loads that checkpoint back under ``imatcher run``.
* ``IMATCHER_RPMNET_SRC`` (yewzijian/RPMNet): ``src/train.py`` 1 epoch on a tiny ModelNet40 set in
  ``tmp_path``, then ``src/eval.py --resume`` on its best checkpoint (all outputs go to ``tmp_path``).
* ``IMATCHER_LOGDESC_SRC`` (karim416/LoGDesc): ``mvp_test.py`` on a tiny ``MVP_Test_RG.h5`` (2 pairs of
  1,024 points) in a temporary copy of the checkout, with a checkpoint that a script of this test writes
  after building ``LoGDesc_reg`` under ``imatcher run`` (the script's own loader then loads it, strict).

The scripts run in ``$IMATCHER_REAL_PYTHON`` (default: this interpreter), so that these tests can be
run from a virtual environment holding the scripts' third-party dependencies; a dependency that
interpreter cannot import skips the test with its name. ``IMATCHER_REAL_PYTHONPATH`` (os.pathsep-separated)
is put in front of the scripts' ``PYTHONPATH`` only (e.g. a stand-in package such as a torchvision that
provides only ``transforms.Compose``, which is all RPMNet uses, where no torchvision wheel matches torch).

The compatibility shim (a ``sitecustomize.py`` this test writes into ``tmp_path`` and puts first on the
scripts' ``PYTHONPATH``) changes nothing in the scripts' logic. Where the scripts' interpreter has no CUDA
it makes ``Tensor.cuda()`` / ``Module.cuda()`` no-ops (the scripts hard-code ``.cuda()``); on a CUDA
machine that part is left out and ``.cuda()`` is the real one. Independently of CUDA it only puts back
aliases that newer libraries removed, and only where they are missing: scipy's
``Rotation.from_dcm`` / ``as_dcm`` (removed in scipy 1.6, used by WangYueFt/dcp's ``util.py``) and
matplotlib's ``cm.get_cmap`` (removed in 3.9, used by RPMNet's ``train.py``). With the old libraries and
CUDA it does nothing at all.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from imatcher_core.data.synthetic import write_synthetic_mvp

REPO = Path(__file__).resolve().parents[1]
ADAPTERS = ("dcp", "rpmnet", "geotransformer", "logdesc")
TIMEOUT = 900  # seconds per script run
PATCH_OPTIONS = ["--k", "8", "--d", "32"]

SHIM_CUDA = """
    # No CUDA in this interpreter: .cuda() on tensors and modules returns them unchanged.
    import torch
    torch.Tensor.cuda = lambda self, *args, **kwargs: self
    torch.nn.Module.cuda = lambda self, *args, **kwargs: self
"""
SHIM_ALIASES = """
    # Aliases removed by newer libraries, put back only where missing (the renamed functions).
    try:
        from scipy.spatial.transform import Rotation as _Rotation
        if not hasattr(_Rotation, "from_dcm"):
            _Rotation.from_dcm, _Rotation.as_dcm = _Rotation.from_matrix, _Rotation.as_matrix
    except ImportError:
        pass
    try:
        import matplotlib as _mpl
        import matplotlib.cm as _cm
        if not hasattr(_cm, "get_cmap"):
            _cm.get_cmap = lambda name=None, lut=None: _mpl.colormaps[name]
    except ImportError:
        pass
"""

PROBE = """
import importlib, json, sys
missing = []
for name in sys.argv[1:]:
    try:
        importlib.import_module(name)
    except Exception as exc:  # an import that fails for any reason (a missing shared library too)
        missing.append(f"{name} ({type(exc).__name__}: {exc})")
import torch
print(json.dumps({"missing": missing, "cuda": torch.cuda.is_available()}))
"""


def _checkout(env: str, marker: str) -> Path:
    root = os.environ.get(env)
    if not root:
        pytest.skip(f"set {env} to a checkout to run this test")
    path = Path(root).resolve()
    if not (path / marker).is_file():
        pytest.fail(f"{env}={root} has no {marker}")
    return path


class Scripts:
    """The scripts' interpreter and environment (``PYTHONPATH``: shim, extra entries, this worktree)."""

    def __init__(self, tmp_path: Path, modules: tuple[str, ...]) -> None:
        self.python = os.environ.get("IMATCHER_REAL_PYTHON") or sys.executable
        extra = [p for p in os.environ.get("IMATCHER_REAL_PYTHONPATH", "").split(os.pathsep) if p]
        ours = [str(REPO), *(str(REPO / "adapters" / name) for name in ADAPTERS)]
        inherited = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        self.env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1",
                    "PYTHONPATH": os.pathsep.join([*extra, *ours, *inherited])}  # fmt: skip
        self.env["MPLBACKEND"] = "Agg"  # no display
        probe = subprocess.run([self.python, "-c", PROBE, *modules], env=self.env, capture_output=True, text=True,
                               timeout=300)  # fmt: skip
        assert probe.returncode == 0, f"{self.python} cannot run the probe:\n{probe.stderr[-3000:]}"
        seen = json.loads(probe.stdout.strip().splitlines()[-1])
        if seen["missing"]:
            pytest.skip(f"{self.python} cannot import the script's dependencies: {'; '.join(seen['missing'])}")
        self.cuda = bool(seen["cuda"])
        shim = tmp_path / "compat_shim"
        shim.mkdir()
        body = SHIM_ALIASES if self.cuda else SHIM_CUDA + SHIM_ALIASES
        (shim / "sitecustomize.py").write_text(textwrap.dedent(body))
        self.env["PYTHONPATH"] = os.pathsep.join([str(shim), self.env["PYTHONPATH"]])

    def run(self, adapter: str, script: str | Path, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
        """``imatcher run --adapter ADAPTER --k 8 --d 32 -- SCRIPT ARGS`` in ``cwd``; asserts exit status 0."""
        cmd = [self.python, "-m", "imatcher_core.experiments.cli", "run", "--adapter", adapter, *PATCH_OPTIONS,
               "--", str(script), *args]  # fmt: skip
        done = subprocess.run(cmd, cwd=cwd, env=self.env, capture_output=True, text=True, timeout=TIMEOUT)
        assert done.returncode == 0, f"{' '.join(cmd)}\nstdout:\n{done.stdout[-3000:]}\nstderr:\n{done.stderr[-5000:]}"
        return done


def _patched_once(stderr: str, cls: str, adapter: str) -> None:
    lines = [line for line in stderr.splitlines() if line.startswith("imatcher: patched")]
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"imatcher: patched {cls} with {adapter}, matcher='imatcher', k=8"), lines[0]


def _imatcher_keys(state_dict: dict) -> list[str]:
    return [k for k in state_dict if ".imatcher." in f".{k}"]


def _write_modelnet(folder: Path, n_train: int = 4, n_test: int = 2, points: int = 1024, seed: int = 0) -> Path:
    """A tiny ``modelnet40_ply_hdf5_2048`` folder: ellipsoid clouds with normals, 2 categories.

    ``ply_data_{train,test}0.h5`` hold ``data`` / ``normal`` (N, points, 3) float32 and ``label`` (N, 1)
    uint8, as the original files; ``{train,test}_files.txt`` and ``shape_names.txt`` as the original list them.
    """
    folder.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for subset, n in (("train", n_train), ("test", n_test)):
        xyz = rng.normal(size=(n, points, 3))
        xyz /= np.linalg.norm(xyz, axis=-1, keepdims=True)
        xyz *= rng.uniform(0.5, 1.0, size=(n, 1, 3))
        with h5py.File(folder / f"ply_data_{subset}0.h5", "w") as fh:
            fh["data"] = xyz.astype(np.float32)
            fh["normal"] = (xyz / np.linalg.norm(xyz, axis=-1, keepdims=True)).astype(np.float32)
            fh["label"] = (np.arange(n) % 2).astype(np.uint8)[:, None]
        (folder / f"{subset}_files.txt").write_text(f"data/modelnet40_ply_hdf5_2048/ply_data_{subset}0.h5\n")
    (folder / "shape_names.txt").write_text("airplane\nbathtub\n")
    return folder


def _copy_checkout(root: Path, dest: Path) -> Path:
    """The checkout's code (no ``.git``, data, checkpoints or logs) in ``dest``."""
    ignore = shutil.ignore_patterns(".git", "data", "checkpoints", "pretrained", "pre-trained", "logs", "*.h5",
                                    "*.pth", "*.t7", "*.zip", "__pycache__")  # fmt: skip
    shutil.copytree(root, dest, ignore=ignore)
    return dest


# ---------------------------------------------------------------------------------------------
# WangYueFt/dcp


def _dcp_test_loss(stdout: str, title: str) -> float:
    found = re.search(rf"=={title}==\s*A--------->B\s*EPOCH:: -?\d+, Loss: ([-\d.eE+]+)", stdout)
    assert found, stdout[-3000:]
    return float(found.group(1))


@pytest.mark.upstream
def test_wangyueft_dcp_main_trains_and_evaluates(tmp_path):
    root = _checkout("IMATCHER_DCP_SRC", "main.py")
    scripts = Scripts(tmp_path, ("h5py", "scipy", "tqdm", "tensorboardX", "sklearn"))
    repo = _copy_checkout(root, tmp_path / "dcp")
    _write_modelnet(repo / "data" / "modelnet40_ply_hdf5_2048")
    common = "--emb_dims 32 --ff_dims 64 --batch_size 2 --test_batch_size 2 --num_points 64".split()
    train = scripts.run("dcp", "main.py", ["--exp_name", "tiny", *common, "--epochs", "1"], cwd=repo)
    _patched_once(train.stderr, "model.DCP", "imatcher_dcp")
    ckpt = repo / "checkpoints" / "tiny" / "models" / "model.best.t7"
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert any(k.startswith("head.imatcher.imatcher.") for k in state), sorted(state)
    assert len(_imatcher_keys(state)) < len(state)  # the whole DCP, not only the matcher
    best = _dcp_test_loss(train.stdout, "BEST TEST")
    # --eval: the patched DCP loads the script's checkpoint (load_state_dict, strict) and tests it again
    ev = scripts.run("dcp", "main.py", ["--exp_name", "tiny_eval", *common, "--eval", "--model_path", str(ckpt)],
                     cwd=repo)  # fmt: skip
    _patched_once(ev.stderr, "model.DCP", "imatcher_dcp")
    final = _dcp_test_loss(ev.stdout, "FINAL TEST")
    assert math.isfinite(final) and final == pytest.approx(best, rel=1e-4, abs=1e-6)


# ---------------------------------------------------------------------------------------------
# yewzijian/RPMNet

RPMNET_MODEL = ["--num_points", "64", "--feat_dim", "32", "--num_neighbors", "8", "--val_batch_size", "2",
                "--num_reg_iter", "1"]  # fmt: skip


@pytest.mark.upstream
def test_yewzijian_rpmnet_train_and_eval(tmp_path):
    root = _checkout("IMATCHER_RPMNET_SRC", "src/train.py")
    deps = ("open3d", "torchvision", "tensorboardX", "coloredlogs", "git", "pandas", "openpyxl", "h5py", "tqdm",
            "matplotlib")  # fmt: skip
    scripts = Scripts(tmp_path, deps)
    data = _write_modelnet(tmp_path / "modelnet40_ply_hdf5_2048")
    logs = tmp_path / "logs"
    train = scripts.run("rpmnet", "train.py", [
        "--logdir", str(logs), "--name", "tiny", "--dataset_path", str(data), "--train_categoryfile=",
        "--val_categoryfile=", *RPMNET_MODEL, "--train_batch_size", "2", "--epochs", "1", "--validate_every", "2",
        "--summary_every", "100", "--num_workers", "0", "--num_train_reg_iter", "1",
    ], cwd=root / "src")  # fmt: skip
    _patched_once(train.stderr, "models.rpmnet.RPMNetEarlyFusion", "imatcher_rpmnet")
    (ckpt,) = logs.glob("*_tiny/ckpt/model-best.pth")
    state = torch.load(ckpt, map_location="cpu", weights_only=False)["state_dict"]
    assert any(k.startswith("imatcher.imatcher.") for k in state), sorted(state)
    assert len(_imatcher_keys(state)) < len(state)
    out = tmp_path / "eval"
    ev = scripts.run("rpmnet", "eval.py", [
        "--logdir", str(logs), "--dataset_path", str(data), "--test_category_file=", *RPMNET_MODEL,
        "--resume", str(ckpt), "--eval_save_path", str(out),
    ], cwd=root / "src")  # fmt: skip
    _patched_once(ev.stderr, "models.rpmnet.RPMNetEarlyFusion", "imatcher_rpmnet")
    pred = np.load(out / "pred_transforms.npy")
    assert pred.shape[0] == 2 and np.isfinite(pred).all()
    summary = json.loads((out / "summary_metrics.json").read_text())
    assert all(math.isfinite(float(v)) for v in summary.values()), summary


# ---------------------------------------------------------------------------------------------
# karim416/LoGDesc

LOGDESC_CKPT = """
    import sys
    import torch
    sys.path.insert(0, sys.argv[1])
    import _init_paths  # noqa: F401  (the checkout's own path setup, as mvp_test.py does)
    from models.LoGDesc_reg import LoGDesc_reg
    cfg = {"sinkhorn_iterations": 50, "descriptor_dim": 48, "L": 1, "GNN_layers": ["self", "cross"],
           "use_kpt": True, "lr": 1e-4}
    torch.manual_seed(0)
    torch.save(torch.nn.DataParallel(LoGDesc_reg(cfg)).state_dict(), sys.argv[2])
"""


def _write_mvp_test(dest: Path, tmp: Path) -> None:
    """``MVP_Test_RG.h5`` with 2 pairs of 1,024 points and the keys ``MVP_RG('val')`` reads.

    The project's synthetic MVP writer gives ``rotated_src``, ``rotated_tgt``, ``transforms``, ``rot_level``,
    ``match_level``, ``cat_label``, ``pose_src``, ``pose_tgt``; LoGDesc's loader also reads ``cat_labels`` and
    a ``match_id`` group (here: the src/tgt index pairs closer than 0.05 once src is moved by ``transforms``).
    """
    from scipy.spatial import cKDTree

    folder = write_synthetic_mvp(tmp, num_train=1, num_test=2, num_points=1024, dense_points=8192)
    shutil.copy(folder / "MVP_Test_RG.h5", dest)
    with h5py.File(dest, "a") as fh:
        fh["cat_labels"] = fh["cat_label"][:]
        group = fh.create_group("match_id")
        for i, (src, tgt, t) in enumerate(zip(fh["rotated_src"][:], fh["rotated_tgt"][:], fh["transforms"][:])):
            dist, nn = cKDTree(tgt).query(src @ t[:3, :3].T + t[:3, 3])
            keep = np.flatnonzero(dist < 0.05)
            group[str(i)] = np.stack([keep, nn[keep]], axis=1).astype(np.int32)


@pytest.mark.upstream
def test_logdesc_mvp_test(tmp_path):
    root = _checkout("IMATCHER_LOGDESC_SRC", "mvp_test.py")
    scripts = Scripts(tmp_path, ("open3d", "einops", "munch", "yaml", "sklearn", "h5py", "packaging"))
    repo = _copy_checkout(root, tmp_path / "logdesc")
    (repo / "MVP_RG" / "registration" / "data").mkdir(exist_ok=True)
    _write_mvp_test(repo / "MVP_RG" / "registration" / "data" / "MVP_Test_RG.h5", tmp_path / "mvp")
    (repo / "pre-trained").mkdir(exist_ok=True)
    ckpt = repo / "pre-trained" / "tiny.pth"
    maker = tmp_path / "make_ckpt.py"
    maker.write_text(textwrap.dedent(LOGDESC_CKPT))
    made = scripts.run("logdesc", maker, [str(repo), str(ckpt)], cwd=tmp_path)
    _patched_once(made.stderr, "models.LoGDesc_reg.LoGDesc_reg", "imatcher_logdesc")
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert _imatcher_keys(state) and len(_imatcher_keys(state)) < len(state)
    done = scripts.run("logdesc", "mvp_test.py", ["--resume_model", "tiny.pth", "--l", "1", "--descriptor_dim", "48"],
                       cwd=repo)  # fmt: skip
    _patched_once(done.stderr, "models.LoGDesc_reg.LoGDesc_reg", "imatcher_logdesc")
    pairs = re.findall(r"^\s*(\d+), r_err ([^,]+), t_err ([^,]+), trans rmse (\S+)$", done.stdout, re.M)
    assert [p[0] for p in pairs] == ["0", "1"], done.stdout[-3000:]
    totals = {k: float(v) for k, v in re.findall(r"^(r_err|t_err|tot_rmse) (\S+)$", done.stdout, re.M)}
    assert set(totals) == {"r_err", "t_err", "tot_rmse"}, done.stdout[-3000:]
    values = [*totals.values(), *(float(x) for p in pairs for x in p[1:])]
    assert all(math.isfinite(v) for v in values), values
