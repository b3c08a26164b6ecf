"""Access to DCP's code: learning3d (the installable DCP the trainer builds) and the users' checkouts.

The checkouts are found by the kit's rule (:func:`imatcher_core.plugin.upstream.find_checkout`: a path,
``IMATCHER_DCP_SRC`` / ``IMATCHER_DIFFUSIONREG_SRC``, an importable package) for ``imatcher run`` and the tests
against the original code; the patch itself recognises every flavour by structure (:func:`~.adapter.detect`).
"""

from __future__ import annotations

import importlib
from types import ModuleType

from imatcher_core.plugin.upstream import Checkout

__all__ = ["DIFFUSIONREG_CHECKOUT", "WANGYUEFT_CHECKOUT", "learning3d_models"]

#: WangYueFt/dcp (``model.py``: ``DCP(args)``).
WANGYUEFT_CHECKOUT = Checkout(name="dcp", project="DCP", repository="WangYueFt/dcp", markers=("model.py",),
                              argument="src=PATH")  # fmt: skip
#: Jiang-HB/DiffusionReg (``modules/DCP/dcp.py``).
DIFFUSIONREG_CHECKOUT = Checkout(name="diffusionreg", project="DiffusionReg", repository="Jiang-HB/DiffusionReg",
                                 markers=("modules/DCP/dcp.py",), argument="src=PATH")  # fmt: skip


def learning3d_models() -> ModuleType:
    """``learning3d.models`` (imported on first use: it is an optional dependency, the ``learning3d`` extra)."""
    return importlib.import_module("learning3d.models")
