"""Fixtures shared by ``tests/`` and ``adapters/*/tests``: the device of the tests marked ``cuda``."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch

from imatcher_core.plugin.testing import device_under_test


@pytest.fixture
def device() -> Iterator[torch.device]:
    """The device of a ``cuda``-marked test (``IMATCHER_TEST_DEVICE``, default cuda; skipped without it).

    TF32 is turned off for the test (PyTorch lets cuDNN convolutions use it by default), so that a
    float32 run on the device is compared with the CPU's float32, not with 10-bit mantissas.
    """
    dev, reason = device_under_test()
    if reason:
        pytest.skip(reason)
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        yield dev
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved
