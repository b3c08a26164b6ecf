"""The GPU check script (benchmarks/gpu_check.sh) parses, and the device of the ``cuda``-marked tests.

The check itself runs on a GPU machine (or ``--dry-run`` by hand); CI only checks its syntax and options.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from imatcher_core.plugin.testing import TEST_DEVICE_ENV, device_under_test, to_device

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "gpu_check.sh"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def _bash(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", *args], capture_output=True, text=True, timeout=60, cwd=ROOT)


def test_script_syntax_and_help():
    assert _bash("-n", str(SCRIPT)).returncode == 0
    out = _bash(str(SCRIPT), "--help")
    assert out.returncode == 0 and "--dry-run" in out.stdout and "--device" in out.stdout
    bad = _bash(str(SCRIPT), "--bogus")
    assert bad.returncode == 2 and "unknown argument: --bogus" in bad.stderr
    assert _bash("-n", str(ROOT / "benchmarks" / "fetch_wheels.sh")).returncode == 0


def test_cuda_marker_is_registered_and_selected_by_the_script():
    markers = re.search(r"^markers = \[(.*?)^\]", (ROOT / "pyproject.toml").read_text(), re.S | re.M)
    assert markers and '"cuda: ' in markers.group(1)
    assert "-m cuda" in SCRIPT.read_text()


def test_device_under_test(monkeypatch):
    monkeypatch.setenv(TEST_DEVICE_ENV, "cpu")
    assert device_under_test() == (torch.device("cpu"), None)
    monkeypatch.delenv(TEST_DEVICE_ENV)
    dev, reason = device_under_test()
    assert dev == torch.device("cuda") and (reason is None) == torch.cuda.is_available()
    monkeypatch.setenv(TEST_DEVICE_ENV, "no-such-device")
    with pytest.raises(ValueError, match=TEST_DEVICE_ENV):
        device_under_test()


def test_to_device_moves_nested_tensors_only():
    x = torch.ones(2)
    moved = to_device({"a": [x, (x, 3)], "b": "text"}, "meta")
    assert moved["a"][0].device.type == "meta" and moved["a"][1][0].device.type == "meta"
    assert moved["a"][1][1] == 3 and moved["b"] == "text" and isinstance(moved["a"][1], tuple)
    assert x.device.type == "cpu"


def test_hide_cuda_is_scoped():
    from imatcher_core.plugin.testing import hide_cuda

    before = torch.cuda.is_available()
    with hide_cuda():
        assert torch.cuda.is_available() is False
    assert torch.cuda.is_available() == before


def test_assert_grads_close_can_fail():
    from imatcher_core.plugin.testing import assert_grads_close, cpu_grads

    net = torch.nn.Linear(3, 2)
    net(torch.ones(1, 3)).sum().backward()
    want = cpu_grads(net)
    assert set(want) == {"weight", "bias"}
    assert_grads_close({k: v + 1e-6 for k, v in want.items()}, want, 1e-5)
    with pytest.raises(AssertionError, match="weight"):
        assert_grads_close({**want, "weight": want["weight"] + 1e-3}, want, 1e-5)
    with pytest.raises(AssertionError, match="different parameters"):
        assert_grads_close({"weight": want["weight"]}, want, 1e-5)
