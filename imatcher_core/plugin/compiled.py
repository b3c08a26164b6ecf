"""``torch.compile`` for the iMatcher inside a patched model: one line after any adapter's ``patch``.

>>> patch(model)                   # any adapter: imatcher_dcp, imatcher_rpmnet, imatcher_geotransformer, ...
>>> compile_matchers(model)        # every IMatcher in it, compiled whole (fullgraph=True, dynamic=True)

Each :class:`~imatcher_core.IMatcher` module is compiled in place (``nn.Module.compile``): its
parameters, ``state_dict`` and class are unchanged, and ``unpatch`` removes it as before. Only the
module's own call is compiled: GeoTransformer's training path, which drives the matcher's stages
(:meth:`~imatcher_core.IMatcher.forward_chunked`), stays eager. The compiled matcher checks shapes,
dtypes and devices but not the values of its inputs (NaN/Inf, empty masks, coordinate scale): as
with ``IMatcherConfig(validate=False)``, validate them upstream.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from ..matcher import IMatcher

__all__ = ["compile_matchers"]


def compile_matchers(model: nn.Module, **compile_options: Any) -> int:
    """Compile every :class:`~imatcher_core.IMatcher` inside ``model`` in place; returns how many.

    Args:
        model: a (patched) model, or a matcher itself.
        **compile_options: ``torch.compile`` options; default ``fullgraph=True, dynamic=True`` (one
            graph, one compilation for every size of batch >= 2; PyTorch specialises sizes 0 and 1).
            ``mode="reduce-overhead"`` adds CUDA graphs on a GPU.
    """
    options = {"fullgraph": True, "dynamic": True, **compile_options}
    matchers = [m for m in model.modules() if isinstance(m, IMatcher)]
    for matcher in matchers:
        matcher.compile(**options)
    return len(matchers)
