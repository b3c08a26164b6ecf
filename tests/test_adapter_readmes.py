"""Every adapter README states what its code does: the defaults it documents are read from the code.

Each README carries its preset row (``PRESETS["tudl"]: d=96, k=12, batch 16, 30 epochs, Adam 1e-4``) and its
evaluation-pose defaults (``Defaults (`estimator="default"`): `imatcher` → `mutual_top1` ...``); these
tests parse them and compare with the adapter's ``PRESETS`` / ``SIZES`` / ``DEFAULT_ESTIMATORS``, so a
change of a default that leaves its README behind fails here.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from imatcher_core.experiments import registry

ADAPTERS = Path(__file__).resolve().parents[1] / "adapters"


def _readme(name: str) -> str:
    return " ".join((ADAPTERS / name / "README.md").read_text().split())  # one line: wrapped text reads alike


def _estimator_defaults(text: str) -> dict[str, str]:
    """The ``matcher → estimator`` pairs of the README's ``Defaults (`estimator="default"`): ...`` sentence."""
    found = re.search(r'Defaults \(`estimator="default"`\): (.*?)\.(?: |$)', text)
    assert found is not None, "the README states no estimator defaults"
    pairs = dict(re.findall(r"`(\w+)` → `(\w+)`", found.group(1)))
    assert pairs, found.group(1)
    return pairs


@pytest.mark.parametrize("name", ["dcp", "rpmnet", "logdesc"])
def test_readme_estimator_defaults_are_the_code(name):
    adapter = registry.get_adapter(name)
    assert _estimator_defaults(_readme(name)) == dict(adapter.DEFAULT_ESTIMATORS)


@pytest.mark.parametrize("name", ["dcp", "rpmnet"])
def test_readme_paper_preset_is_the_code(name):
    found = re.search(r'`PRESETS\["(\w+)"\]`: d=(\d+), k=(\d+), batch (\d+), (\d+) epochs, Adam ([0-9.e-]+)',
                      _readme(name))  # fmt: skip
    assert found is not None, "the README states no preset row"
    preset = registry.get_adapter(name).PRESETS[found.group(1)]
    stated = (*(int(v) for v in found.group(2, 3, 4, 5)), float(found.group(6)))
    assert stated == (preset.matcher.feature_dim, preset.matcher.k, preset.batch_size, preset.epochs, preset.lr)


def test_readme_logdesc_preset_and_quick_size_are_the_code():
    text = _readme("logdesc")
    adapter = registry.get_adapter("logdesc")
    found = re.search(r"Preset `(\w+)` \(the paper's row\): (\d+) epochs, batch (\d+), Adam ([0-9.e-]+), "
                      r"d = (\d+), k = (\d+), .*?GT radius ([0-9.]+)", text)  # fmt: skip
    assert found is not None
    p = adapter.PRESETS[found.group(1)]
    assert (int(found.group(2)), int(found.group(3)), float(found.group(4))) == (p.epochs, p.batch_size, p.lr)
    assert (int(found.group(5)), int(found.group(6)), float(found.group(7))) == (
        p.matcher.feature_dim, p.matcher.k, p.match_threshold)
    quick = re.search(r'`SIZES\["quick"\]` \(`--quick`\): (\d+) epochs, batch (\d+), d = (\d+), one GNN layer pair, '
                      r"(\d+) keypoints", text)  # fmt: skip
    assert quick is not None
    q = adapter.SIZES["quick"]["train"]
    assert tuple(int(v) for v in quick.groups()) == (q["epochs"], q["batch_size"], q["matcher_config"]["feature_dim"],
                                                     q["model_overrides"]["num_keypoints"])  # fmt: skip
    assert q["model_overrides"]["L"] == 1  # "one GNN layer pair"


@pytest.mark.parametrize("name", ["dcp", "rpmnet"])
def test_readme_size_presets_keep_the_paper_matcher(name):
    """The READMEs say the quick / cpu sizes use the paper's d and k."""
    found = re.search(r"`SIZES`: the `quick` / `cpu` sizes of `imatcher train/compare --size` \(d=(\d+), k=(\d+)",
                      _readme(name))  # fmt: skip
    assert found is not None
    adapter = registry.get_adapter(name)
    assert set(adapter.SIZES) == {"quick", "cpu"}
    for size in adapter.SIZES.values():
        mcfg = size["train"]["matcher_config"]
        assert (mcfg["feature_dim"], mcfg["k"]) == (int(found.group(1)), int(found.group(2)))
    paper = adapter.PRESETS["tudl"].matcher
    assert (paper.feature_dim, paper.k) == (int(found.group(1)), int(found.group(2)))


def test_readme_dcp_preset_has_no_radius():
    """DCP's README says its preset has no GT radius (the trainer derives it from the data)."""
    assert "(`match_threshold=None`)" in _readme("dcp")
    assert registry.get_adapter("dcp").PRESETS["tudl"].match_threshold is None
