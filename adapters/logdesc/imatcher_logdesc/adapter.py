"""Per-instance patch of LoGDesc's registration model (``models/LoGDesc_reg.py``, ``LoGDesc_reg``).

In the real ``LoGDesc_reg.forward`` the matcher is the *module-level* function
``log_optimal_transport(scores, self.bin_score, iters=self.config['sinkhorn_iterations'])`` applied
to ``scores = einsum(final_proj(desc0), final_proj(desc1)) / sqrt(descriptor_dim)``; the output
dict then carries ``scores`` ((B, N+1, M+1) log with dustbin), ``matches0/1``,
``matching_scores0/1``, ``desc0/1`` (the final descriptors, (B, D, N)) and ``keypoints0/1``.

Patching the module-level function would change every instance, so this adapter never touches it.
Instead the instance's class is swapped (:mod:`imatcher_core.plugin.patching`) for one whose ``forward``

1. runs the original forward with ``sinkhorn_iterations = 0`` for this call only (an instance
   attribute, restored afterwards; skips the 50 wasted iterations and their autograd memory),
2. runs iMatcher (child module ``imatcher``, float64 like the model) on the final descriptors
   ``desc0/desc1`` and keypoints ``keypoints0/1`` of the output,
3. writes back ``scores`` = iMatcher's ``log S`` bordered by the unassigned-mass dustbin
   (:func:`imatcher_core.losses.unassigned_log_scores`) and re-extracts ``matches0/1`` and
   ``matching_scores0/1`` with LoGDesc's rule (row/column argmax including the dustbin).

``matcher="sinkhorn"`` recomputes the scores with :func:`imatcher_core.sinkhorn.log_optimal_transport`
(same ``bin_score`` and iterations): the outputs equal the unpatched model's (parity check).
"""

from __future__ import annotations

import math
from contextlib import AbstractContextManager
from typing import Any

import torch
from torch import Tensor, nn

from imatcher_core.matcher import IMatcher, IMatcherConfig
from imatcher_core.plugin.patching import (
    apply_patch,
    get_patch,
    is_patched_by,
    patched_restoring,
    remove_patch,
    unwrap_parallel,
)
from imatcher_core.sinkhorn import log_optimal_transport

__all__ = ["MATCHERS", "TAG", "extract_matches", "is_patched", "patch", "patched", "unpatch"]

TAG = "logdesc"
MATCHERS = ("imatcher", "sinkhorn")


def extract_matches(log_scores: Tensor) -> dict[str, Tensor]:
    """LoGDesc's match extraction from ``(B, N+1, M+1)`` log-scores with a dustbin.

    Row ``i`` is matched to ``argmax_j`` over all ``M+1`` columns unless that is the dustbin;
    confidence ``exp(max)`` (0 when unmatched); symmetrically for columns.

    Returns:
        ``matches0 (B, N)``, ``matches1 (B, M)`` long (-1 = unmatched), ``matching_scores0 (B, N)``,
        ``matching_scores1 (B, M)``.
    """
    max0 = log_scores[:, :-1, :].max(2)
    max1 = log_scores[:, :, :-1].max(1)
    valid0 = max0.indices < log_scores.shape[2] - 1
    valid1 = max1.indices < log_scores.shape[1] - 1
    zero = log_scores.new_tensor(0.0)
    return {
        "matches0": torch.where(valid0, max0.indices, max0.indices.new_tensor(-1)),
        "matches1": torch.where(valid1, max1.indices, max1.indices.new_tensor(-1)),
        "matching_scores0": torch.where(valid0, max0.values.exp(), zero),
        "matching_scores1": torch.where(valid1, max1.values.exp(), zero),
    }


def _forward(self: nn.Module, data: dict[str, Any], *args: Any, **kwargs: Any) -> dict[str, Any]:
    record = get_patch(self)
    assert record is not None
    options = record.options
    config = self.config
    if options["matcher"] == "imatcher" and options["skip_sinkhorn"]:
        self.config = {**config, "sinkhorn_iterations": 0}
    try:
        output = super(type(self), self).forward(data, *args, **kwargs)
    finally:
        self.config = config
    desc0, desc1 = output["desc0"], output["desc1"]  # (B, D, N), (B, D, M)
    if options["matcher"] == "sinkhorn":
        scores = torch.einsum("bdn,bdm->bnm", desc0, desc1) / math.sqrt(config["descriptor_dim"])
        log_scores = log_optimal_transport(scores, self.bin_score, config["sinkhorn_iterations"])
    else:
        kpts0, kpts1 = output["keypoints0"][..., :3], output["keypoints1"][..., :3]
        gt = data.get("T_gt") if self.imatcher.training else None
        result = self.imatcher(
            kpts0.to(desc0.dtype), kpts1.to(desc0.dtype), desc0.transpose(1, 2), desc1.transpose(1, 2),
            gt_transform=None if gt is None else gt.to(desc0),
        )
        log_scores = result.with_dustbin(eps=options["eps"])
        output["imatcher_scores"] = result.scores
    output["scores"] = log_scores
    output.update(extract_matches(log_scores))
    return output


def is_patched(model: nn.Module) -> bool:
    """True when this adapter patched ``model`` (or the module a ``DataParallel`` wraps)."""
    return is_patched_by(unwrap_parallel(model), TAG)


def patch(
    model: nn.Module,
    matcher: str = "imatcher",
    *,
    k: int | None = None,
    config: IMatcherConfig | None = None,
    imatcher: IMatcher | None = None,
    dtype: torch.dtype = torch.float64,
    skip_sinkhorn: bool = True,
    eps: float = 1e-6,
) -> nn.Module:
    """Replace LoGDesc_reg's Sinkhorn with iMatcher on one model instance.

    Args:
        model: a ``LoGDesc_reg`` (``final_proj``, ``bin_score``, ``config`` dict); ``DataParallel``
            is unwrapped.
        matcher: ``"imatcher"`` or ``"sinkhorn"`` (the original transport, for parity checks).
        k: iMatcher graph neighbours (default: preset ``mvp_rg``, 12).
        config: a full :class:`IMatcherConfig`; ``input_dim`` is set to ``descriptor_dim`` (132)
            when it differs from ``feature_dim`` (256 in the MVP-RG preset).
        imatcher: an existing (e.g. trained) iMatcher to use.
        dtype: the iMatcher's dtype; LoGDesc runs in float64.
        skip_sinkhorn: run the original forward with 0 Sinkhorn iterations (its output is replaced).
        eps: smallest unassigned mass of the dustbin entries.

    Returns:
        ``model``, patched in place; the iMatcher is the child ``imatcher``. Patching again with the
        same options is a no-op.
    """
    if matcher not in MATCHERS:
        raise ValueError(f"matcher must be one of {MATCHERS}, got {matcher!r}")
    root = unwrap_parallel(model)
    for name in ("final_proj", "bin_score", "config"):
        if not hasattr(root, name):
            raise ValueError(f"{type(root).__name__} is not a LoGDesc_reg model: missing attribute {name!r}")
    options = {"matcher": matcher, "k": k, "config": config, "dtype": dtype, "skip_sinkhorn": skip_sinkhorn,
               "eps": eps}
    current = get_patch(root)
    if current is not None and current.tag == TAG and current.options == options and imatcher is None:
        return model
    if current is not None:
        remove_patch(root)
    children: dict[str, nn.Module] = {}
    if matcher == "imatcher":
        if imatcher is None:
            cfg = config or IMatcherConfig.preset("mvp_rg")
            if k is not None:
                cfg = cfg.replace(k=k)
            width = int(root.config["descriptor_dim"])
            if width != cfg.feature_dim and cfg.input_dim is None:
                cfg = cfg.replace(input_dim=width)
            imatcher = IMatcher(cfg)
        imatcher = imatcher.to(device=root.bin_score.device, dtype=dtype)
        imatcher.train(root.training)
        children["imatcher"] = imatcher
    apply_patch(root, TAG, options, [(root, {"forward": _forward}, children)])
    return model


def unpatch(model: nn.Module) -> nn.Module:
    """Undo :func:`patch` (a no-op on an unpatched model)."""
    root = unwrap_parallel(model)
    record = get_patch(root)
    if record is not None and record.tag == TAG:
        remove_patch(root)
    return model


def patched(model: nn.Module, matcher: str = "imatcher", **options: Any) -> AbstractContextManager[nn.Module]:
    """Context manager: patched inside, previous state (incl. a previous patch and its iMatcher) after."""
    return patched_restoring(patch, unpatch, TAG, model, matcher, **options)
