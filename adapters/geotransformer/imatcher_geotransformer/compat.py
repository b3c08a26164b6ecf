"""Running upstream GeoTransformer with current torch / scipy, and plain upstream weights from a patched model.

* :func:`upstream_compat`: what ``imatcher run --adapter geotransformer`` wraps the upstream script in
  (``--no-compat`` turns it off): upstream's datasets ``torch.load`` their own ``.pth`` point files, which
  torch >= 2.6 refuses by default (weights-only loading of numpy arrays): ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1``
  is set for the run unless already set (those files are the user's own data: trusted); and upstream's
  nearest-neighbour helpers pass ``n_jobs=-1`` to ``cKDTree.query``, which scipy >= 1.9 removed (``workers``
  replaces it): ``scipy.spatial.cKDTree`` is replaced for the run by a subclass that maps ``n_jobs`` to
  ``workers``; and, on a machine without CUDA only, upstream's hard-coded ``cuda`` moves
  (``torch.Tensor.cuda``, ``torch.nn.Module.cuda``) return the tensor (made contiguous, as the GPU copy would
  be) / the module, so the scripts
  run on the CPU (with the CPU build of ``geotransformer.ext``, see the README).
* :func:`export_upstream_state_dict`: a checkpoint trained under iMatcher holds the iMatcher's weights
  (``imatcher.*`` keys), so upstream's own ``test.py`` (a strict ``load_state_dict``) refuses it; this drops
  them, for the plain model (whose fine matching is then upstream's Sinkhorn again).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Mapping
from typing import Any

from torch import Tensor, nn

__all__ = ["export_upstream_state_dict", "upstream_compat"]

_WEIGHTS_ONLY_ENV = "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"
#: The state-dict prefix of the adapter's module on a GeoTransformer model (its ``imatcher`` child).
ADAPTER_PREFIXES = ("imatcher.",)


def _tolerant_kdtree() -> type:
    from scipy.spatial import cKDTree

    class CompatKDTree(cKDTree):  # type: ignore[misc,valid-type]
        """``cKDTree`` whose ``query`` also accepts scipy < 1.9's ``n_jobs`` (as ``workers``)."""

        def query(self, x: Any, *args: Any, n_jobs: int | None = None, **kwargs: Any) -> Any:
            if n_jobs is not None:
                kwargs.setdefault("workers", n_jobs)
            return super().query(x, *args, **kwargs)

    return CompatKDTree


@contextlib.contextmanager
def upstream_compat(weights_only_env: bool = True, kdtree_n_jobs: bool = True,
                    cuda_on_cpu: bool | None = None) -> Iterator[list[str]]:  # fmt: skip
    """Inside, upstream GeoTransformer's known incompatibilities with current torch / scipy are covered.

    Args:
        weights_only_env: set ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` unless the environment sets it.
        kdtree_n_jobs: replace ``scipy.spatial.cKDTree`` by a subclass accepting ``n_jobs``.
        cuda_on_cpu: make ``Tensor.cuda`` / ``Module.cuda`` stay on the CPU (a contiguous tensor, the module); ``None``
            (default): only when ``torch.cuda.is_available()`` is False.

    Yields:
        What was changed (one line each), for the run's log; everything is put back on exit.
    """
    import torch

    changed: list[str] = []
    saved_env = os.environ.get(_WEIGHTS_ONLY_ENV)
    saved_tree = None
    saved_cuda = None
    if cuda_on_cpu is None:
        cuda_on_cpu = not torch.cuda.is_available()
    try:
        if cuda_on_cpu:
            saved_cuda = (torch.Tensor.cuda, nn.Module.cuda)
            torch.Tensor.cuda = _contiguous  # type: ignore[method-assign,assignment]
            nn.Module.cuda = _same  # type: ignore[method-assign,assignment]
            changed.append("Tensor.cuda / Module.cuda stay on the CPU (no CUDA on this machine)")
        if weights_only_env and saved_env is None:
            os.environ[_WEIGHTS_ONLY_ENV] = "1"
            changed.append(f"{_WEIGHTS_ONLY_ENV}=1 (upstream torch.loads its own .pth data files)")
        if kdtree_n_jobs:
            import scipy.spatial

            saved_tree = scipy.spatial.cKDTree
            scipy.spatial.cKDTree = _tolerant_kdtree()
            changed.append("scipy.spatial.cKDTree.query accepts n_jobs (as workers)")
        yield changed
    finally:
        if weights_only_env and saved_env is None:
            os.environ.pop(_WEIGHTS_ONLY_ENV, None)
        if saved_tree is not None:
            import scipy.spatial

            scipy.spatial.cKDTree = saved_tree
        if saved_cuda is not None:
            torch.Tensor.cuda, nn.Module.cuda = saved_cuda  # type: ignore[method-assign]


def _same(self: Any, *args: Any, **kwargs: Any) -> Any:
    """``Module.cuda`` on a machine without CUDA: the module itself."""
    return self


def _contiguous(self: Tensor, *args: Any, **kwargs: Any) -> Tensor:
    """``Tensor.cuda`` on a machine without CUDA: the tensor, contiguous as a copy to the GPU would make it.

    Upstream's KPConv ``view``s the column slices of its neighbour tables that its trainer moved to the GPU;
    left non-contiguous on the CPU, that ``view`` fails.
    """
    return self.contiguous()


def export_upstream_state_dict(model_or_state: nn.Module | Mapping[str, Tensor]) -> dict[str, Tensor]:
    """The plain upstream model's weights: a patched model's (or a checkpoint's) ``state_dict`` less the adapter's.

    Args:
        model_or_state: a patched (or plain) GeoTransformer model, or a state dict (e.g. the ``"model"``
            entry of a snapshot written under ``imatcher run``).

    Returns:
        A new dict without the adapter's keys (the patch's own prefixes for a patched model, else ``imatcher.*``);
        upstream's ``model.load_state_dict(..., strict=True)`` accepts it.
    """
    from imatcher_core.plugin.patching import get_patch, unwrap_parallel

    prefixes: tuple[str, ...] = ADAPTER_PREFIXES
    if isinstance(model_or_state, nn.Module):
        root = unwrap_parallel(model_or_state)
        record = get_patch(root)
        if record is not None and record.root_prefixes:
            prefixes = tuple(record.root_prefixes)
        state: Mapping[str, Tensor] = root.state_dict()
    else:
        state = model_or_state
    return {k: v for k, v in state.items() if not k.startswith(prefixes)}
