"""The matcher's and the adapters' outputs on fixed inputs equal the recorded ones (``tests/golden``).

Bit-identical when this machine runs the torch version and CPU kernels of the recording; the
fingerprints' projections within a float tolerance otherwise (a different BLAS may round
differently; that is not a change of the function).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).parent / "golden" / "golden_outputs.py"
_spec = importlib.util.spec_from_file_location("imatcher_golden_outputs", _PATH)
assert _spec is not None and _spec.loader is not None
golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(golden)


@pytest.mark.parametrize("group", list(golden.GROUPS))
def test_outputs_equal_the_recording(group):
    recorded, machine = golden.load_recorded()
    mine = {k: v for k, v in recorded.items() if k.startswith(f"{group}/")}
    assert mine, f"nothing recorded for {group}"
    now = golden.fingerprints((group,))
    same_machine = machine == golden.machine_fingerprint()
    problems = golden.compare(mine, now, exact=same_machine)
    assert not problems, "\n".join(problems[:20])


def test_compare_detects_a_change():
    import numpy as np

    a = golden.fingerprint(np.arange(12, dtype=np.float32).reshape(3, 4))
    b = golden.fingerprint(np.arange(12, dtype=np.float32).reshape(3, 4) * (1 + 1e-3))
    assert golden.compare({"x": a}, {"x": a}) == []
    assert golden.compare({"x": a}, {"x": b}) and golden.compare({"x": a}, {"x": b}, exact=False)
    assert golden.compare({"x": a}, {}) == ["x: missing now"]


def _recording(**arrays):
    return {key: golden.fingerprint(value) for key, value in arrays.items()}


def test_cross_machine_tolerance_follows_the_scale():
    """Rounding-level changes pass; a changed value or real gradient fails (one 1e-3 of its neighbours too)."""
    import numpy as np

    rng = np.random.default_rng(0)
    for dtype in (np.float32, np.float64):
        eps = np.finfo(dtype).eps
        weight = rng.standard_normal((8, 4)).astype(dtype)
        bias = (rng.standard_normal(8) * 10 * eps).astype(dtype)  # analytically zero: rounding noise
        small = (rng.standard_normal(8) * 1e-3).astype(dtype)  # a small but real gradient
        out = rng.standard_normal(10).astype(dtype)
        base = {"g/train/grad/w": weight, "g/train/grad/b": bias, "g/train/grad/s": small, "g/out": out}

        old = _recording(**base)

        def now(base=base, **changes):
            return _recording(**{**base, **changes})

        rounding = {"g/out": (out * (1 + 4 * eps)).astype(dtype),
                    "g/train/grad/w": (weight * (1 + 4 * eps)).astype(dtype)}
        assert golden.compare(old, now(**rounding), exact=False) == []
        # another machine's noise in a zero gradient: another draw at the same level
        noise = (rng.standard_normal(8) * 10 * eps).astype(dtype)
        assert golden.compare(old, now(**{"g/train/grad/b": noise}), exact=False) == []
        assert golden.compare(old, now(**{"g/train/grad/b": noise}), exact=True)  # bits differ
        for key, changed in (("g/out", out * (1 + 1e-3)), ("g/train/grad/s", small * 1.5),
                             ("g/train/grad/w", weight * (1 + 1e-3))):
            problems = golden.compare(old, now(**{key: changed.astype(dtype)}), exact=False)
            assert problems and problems[0].startswith(key), (dtype, key, problems)


def test_integer_outputs_are_compared_bit_for_bit():
    import numpy as np

    old = _recording(**{"g/pairs": np.arange(6)})
    assert golden.compare(old, _recording(**{"g/pairs": np.arange(6)}), exact=False) == []
    assert golden.compare(old, _recording(**{"g/pairs": np.arange(6)[::-1].copy()}), exact=False)


def test_inputs_and_weights_are_the_same_bits_on_every_cpu(tmp_path):
    """The recording's inputs and initial weights do not depend on the CPU kernels torch picks."""
    import subprocess
    import sys

    script = (
        "import hashlib, importlib.util, torch\n"
        f"spec = importlib.util.spec_from_file_location('g', {str(_PATH)!r})\n"
        "g = importlib.util.module_from_spec(spec); spec.loader.exec_module(g)\n"
        "from imatcher_core import IMatcher, IMatcherConfig\n"
        "torch.manual_seed(0)\n"
        "m = g.portable_parameters(IMatcher(IMatcherConfig(feature_dim=32, k=5, input_dim=24)))\n"
        "gen = torch.Generator().manual_seed(7)\n"
        "parts = [p.detach() for p in m.parameters()] + list(g._cloud_pair(2, 40, 33, 24, torch.float32, 7))\n"
        "parts.append(g.portable_randn(64, generator=gen))\n"
        "print(hashlib.sha256(b''.join(t.numpy().tobytes() for t in parts)).hexdigest())\n"
    )
    digests = set()
    for capability in ("default", "avx2"):
        env = {**__import__("os").environ, "ATEN_CPU_CAPABILITY": capability}
        res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        digests.add(res.stdout.strip())
    assert len(digests) == 1
