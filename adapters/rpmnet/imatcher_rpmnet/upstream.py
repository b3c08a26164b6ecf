"""Access to RPMNet's code: learning3d (the installable RPMNet the trainer builds) and the user's checkout.

The checkout of yewzijian/RPMNet is found by the kit's rule (:func:`imatcher_core.plugin.upstream.find_checkout`:
a path, ``IMATCHER_RPMNET_SRC``) for ``imatcher run`` and the tests against the original code; the patch itself
recognises both flavours by structure (:func:`~.adapter.detect`).
"""

from __future__ import annotations

import importlib
from types import ModuleType

from imatcher_core.plugin.upstream import Checkout

__all__ = ["CHECKOUT", "learning3d_models"]

#: yewzijian/RPMNet (``src/models/rpmnet.py``; its scripts run from ``src/``).
CHECKOUT = Checkout(name="rpmnet", project="RPMNet", repository="yewzijian/RPMNet", markers=("src/models/rpmnet.py",),
                    argument="src=PATH")  # fmt: skip


def learning3d_models() -> ModuleType:
    """``learning3d.models`` (imported on first use: it is an optional dependency, the ``learning3d`` extra)."""
    return importlib.import_module("learning3d.models")
