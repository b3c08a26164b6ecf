"""A fifth adapter built from the kit alone (tests/toy_adapter/imatcher_toy), found, patched, trained, compared.

The toy baseline (tests/toy_adapter/toy_baseline: descriptors -> its own Sinkhorn -> weighted Procrustes) stands
in for a third party's code; its adapter uses only imatcher_core.plugin, and the runner finds it through the
``IMATCHER_ADAPTERS`` environment variable, with no runner file naming it.
"""

from __future__ import annotations

import ast
import json
import re
import sys
import types
from pathlib import Path

import pytest
import torch

from imatcher_core.experiments import cli, registry
from imatcher_core.plugin import trainer

ROOT = Path(__file__).resolve().parents[1]
TOY = Path(__file__).resolve().parent / "toy_adapter"


@pytest.fixture
def toy(monkeypatch):
    """The toy adapter module, importable and known to the registry as ``toy`` (IMATCHER_ADAPTERS)."""
    monkeypatch.syspath_prepend(str(TOY))
    monkeypatch.setenv(registry.ADAPTERS_ENV, "toy=imatcher_toy")
    yield registry.get_adapter("toy")
    for name in [n for n in sys.modules if n.split(".")[0] in ("imatcher_toy", "toy_baseline")]:
        del sys.modules[name]


def _pair(points: int = 24, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    from imatcher_core.geometry import apply_transform, random_transform

    gen = torch.Generator().manual_seed(seed)
    src = torch.rand(2, points, 3, generator=gen) - 0.5
    T = random_transform(2, max_angle=0.3, max_translation=0.1, generator=gen)
    return src, apply_transform(T, src), T


def test_the_registry_finds_the_toy_and_it_follows_the_protocol(toy):
    assert toy.__name__ == "imatcher_toy"
    assert "toy" in registry.trainable_adapters()
    assert trainer.check_trainer(toy) is toy
    assert isinstance(toy, trainer.TrainableAdapter)
    assert registry.default_adapter() == next(iter(registry.BUNDLED))  # bundled names come first
    stripped = types.SimpleNamespace(**{k: getattr(toy, k) for k in toy.__all__
                                        if k not in ("training_loss", "last_match", "PRESETS")})
    with pytest.raises(trainer.TrainerProtocolError, match=r"'half' cannot be trained \(it lacks PRESETS, "
                       r"training_loss, last_match;"):  # fmt: skip
        trainer.check_trainer(stripped, "half")


def test_the_toy_patch_records_through_the_kit_and_comes_off(toy):
    torch.manual_seed(0)
    net = toy.build_model("toy").eval()
    src, tgt, T = _pair()
    before = net(src, tgt)
    toy.patch(net, "imatcher", k=4, feature_dim=16)
    assert toy.is_patched(net)
    pose = toy.estimate(net, src, tgt)
    assert pose.shape == (2, 4, 4) and torch.isfinite(pose).all()
    record = toy.last_match(net)
    assert record.log_scores.shape == (2, 24, 24) and record.matcher == "imatcher"
    ir = toy.inlier_ratio(net, T, 0.05)
    assert ir.shape == (2,) and ((ir >= 0) & (ir <= 1)).all()
    net.train()
    toy.set_ground_truth(net, T)
    toy.estimate(net, src, tgt)
    loss = toy.training_loss(net, T, 0.05)
    loss.backward()
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in net.imatcher.parameters())
    with pytest.raises(ValueError, match="give preset= or config=, not both"):  # the kit's one rule
        toy.patch(net, "imatcher", preset="toy", config=toy.PRESETS["toy"].matcher)
    toy.unpatch(net.eval())
    assert not toy.is_patched(net) and not hasattr(net, "imatcher")
    torch.testing.assert_close(net(src, tgt), before, rtol=0, atol=0)


def test_train_and_compare_the_toy_through_the_cli(toy, tmp_path):
    common = ["--adapter", "toy", "--quick", "--cache-dir", str(tmp_path / "cache"), "--no-progress",
              "--threads", "1"]  # fmt: skip
    assert cli.main(["train", *common, "--matcher", "imatcher", "--out", str(tmp_path / "train")]) == 0
    assert (tmp_path / "train" / "model.pt").exists()
    log = [json.loads(line) for line in (tmp_path / "train" / "metrics.jsonl").read_text().splitlines()]
    assert len(log) == 2 and all(torch.isfinite(torch.tensor(r["loss"])) for r in log)

    assert cli.main(["compare", *common, "--no-plots", "--out", str(tmp_path / "compare")]) == 0
    results = json.loads((tmp_path / "compare" / "results.json").read_text())
    text = json.dumps(results)
    assert '"sinkhorn"' in text and '"imatcher"' in text
    assert (tmp_path / "compare" / "table.md").read_text().startswith("**TOY")


def _string_constants(path: Path) -> set[str]:
    return {node.value for node in ast.walk(ast.parse(path.read_text())) if isinstance(node, ast.Constant)
            and isinstance(node.value, str)}  # fmt: skip


def test_no_runner_file_names_an_adapter():
    """No string constant of imatcher_core/experiments/ is an adapter's name or module (docstrings aside)."""
    names = set(registry.BUNDLED) | set(registry.BUNDLED.values()) | {"toy", "imatcher_toy"}
    for path in sorted((ROOT / "imatcher_core" / "experiments").rglob("*.py")):
        assert not names & _string_constants(path), path


def test_no_runner_text_names_a_bundled_adapter():
    """Nor does any text there (docstrings, comments, --help): adapter-specific facts live in the adapters.

    Case-insensitive, whole words (``DCP``, ``GeoTransformer``, ``imatcher_logdesc``, ...), every file under
    imatcher_core/experiments/ but compiled caches; no exception. (The toy's name stays out of this check: it is
    the example of the ``IMATCHER_ADAPTERS`` syntax in the registry's docstring and error message.)
    """
    names = sorted(set(registry.BUNDLED) | set(registry.BUNDLED.values()))
    word = re.compile(r"\b(" + "|".join(map(re.escape, names)) + r")\b", re.IGNORECASE)
    files = [p for p in sorted((ROOT / "imatcher_core" / "experiments").rglob("*"))
             if p.is_file() and "__pycache__" not in p.parts]  # fmt: skip
    assert len(files) > 20
    hits = [f"{p.relative_to(ROOT)}:{n}: {line.strip()}" for p in files
            for n, line in enumerate(p.read_text().splitlines(), 1) if word.search(line)]  # fmt: skip
    assert not hits, "\n".join(hits)
