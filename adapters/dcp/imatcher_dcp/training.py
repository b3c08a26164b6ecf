"""The trainer protocol of DCP (:mod:`imatcher_core.plugin.trainer`): the model, its pose, its loss, its hooks.

``set_ground_truth`` / ``training_loss`` / ``last_match`` / ``inlier_ratio`` are the kit's: the patch's
:class:`~imatcher_core.plugin.MatchingLayer` records each head call.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from imatcher_core.geometry import make_transform
from imatcher_core.plugin import check_build_options
from imatcher_core.plugin.trainer import rotation_mse_pose_loss

from . import upstream
from .adapter import ADAPTER, PRESETS, detect

__all__ = ["SAME_SIZE_CLOUDS", "WARM_IMPORTS", "build_model", "estimate", "gap_loss", "inlier_ratio", "last_match",
           "last_matches", "pose_loss", "set_ground_truth", "training_loss"]

last_match, inlier_ratio = ADAPTER.last_match, ADAPTER.inlier_ratio
last_matches = ADAPTER.last_matches
set_ground_truth = ADAPTER.set_ground_truth


#: The trainer protocol's objective (:mod:`imatcher_core.plugin.trainer`): MDGAT's gap loss of the last forward
#: pass's scores, without re-running the model; with ``cycle=True`` the mean over both head calls
#: (:meth:`~imatcher_core.plugin.Adapter.training_loss`). ``gap_loss`` is its older name.
training_loss = ADAPTER.training_loss
gap_loss = training_loss

# The trainer protocol's optional hooks (imatcher_core.plugin.trainer.OPTIONAL).
#: learning3d's import builds default modules and so consumes the RNG: import it before seeding.
WARM_IMPORTS = ("learning3d.models",)
#: learning3d's ``DCP.forward`` subtracts the two clouds' feature maps (its ``r`` output), so it needs clouds of
#: one size: an unset ``num_tgt`` equals ``num_src`` (DiffusionReg's own DCP takes 512 scan / 1024 model points).
SAME_SIZE_CLOUDS = True
#: DCP's own pose loss (WangYueFt/dcp): ``MSE(R_estᵀ R_gt, I) + MSE(t_est, t_gt)``.
pose_loss = rotation_mse_pose_loss


def estimate(
    net: nn.Module, src: Tensor, tgt: Tensor, *,
    src_normals: Tensor | None = None,
    tgt_normals: Tensor | None = None,
) -> Tensor:
    """Run the model and return its pose, whichever DCP it is and however it is called.

    Args:
        net: a supported DCP (patched or not), in the mode the caller wants.
        src: :math:`(B, M, 3)` source points.
        tgt: :math:`(B, N, 3)` target points.
        src_normals: :math:`(B, M, 3)` source normals.
        tgt_normals: :math:`(B, N, 3)` target normals; both used only by a DiffusionReg
            DCP with PPF features (zeros when omitted).

    Returns:
        :math:`(B, 4, 4)` source -> target.
    """
    flavor = detect(net)
    if flavor == "learning3d":
        if src.shape[1] != tgt.shape[1]:
            raise ValueError(
                f"learning3d's DCP needs clouds of equal size (its forward subtracts the two feature maps): "
                f"src has {src.shape[1]} points, tgt {tgt.shape[1]}; resample one of them"
            )
        out = net(tgt, src)  # learning3d: forward(template, source), est_* map source onto template
        return out["est_T"]
    if flavor == "wangyueft":
        rot, trans = net(src.transpose(1, 2).contiguous(), tgt.transpose(1, 2).contiguous())[:2]
    else:
        data = {
            "src_pcd": src,
            "model_pcd": tgt,
            "src_pcd_normal": src_normals if src_normals is not None else torch.zeros_like(src),
            "model_pcd_normal": tgt_normals if tgt_normals is not None else torch.zeros_like(tgt),
        }
        rot, trans = net(data)
    return make_transform(rot, trans.reshape(-1, 3))


_BUILD_OPTIONS = ("emb_dims", "pointer", "cycle", "feature_model")


def build_model(preset: str = "tudl", **overrides: Any) -> nn.Module:
    """The learning3d DCP of the paper's TUD-L setup (unpatched).

    ``DCP(feature_model=DGCNN(emb_dims), pointer_="transformer", head="svd", cycle=False)``: DCP-v2
    (DGCNN + one Transformer block with 4 heads, learning3d's fixed ff 1024) with DCP's original
    width ``emb_dims=512``. The feature model is always built here, never learning3d's shared
    default instance.

    Args:
        preset: a key of :data:`PRESETS` (its ``emb_dims``).
        **overrides: ``emb_dims`` (int), ``pointer`` ("transformer" or "identity"), ``cycle``
            (bool), ``feature_model`` (an ``nn.Module`` with ``emb_dims``, replacing the DGCNN).

    Returns:
        A ``learning3d.models.DCP`` in training mode.
    """
    check_build_options(preset, PRESETS, overrides, _BUILD_OPTIONS)
    models = upstream.learning3d_models()
    DCP, DGCNN = models.DCP, models.DGCNN

    emb_dims = int(overrides.get("emb_dims", PRESETS[preset].emb_dims))
    feature_model = overrides.get("feature_model") or DGCNN(emb_dims=emb_dims)
    return DCP(
        feature_model=feature_model,
        cycle=bool(overrides.get("cycle", False)),
        pointer_=overrides.get("pointer", "transformer"),
        head="svd",
    )
