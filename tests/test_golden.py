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
