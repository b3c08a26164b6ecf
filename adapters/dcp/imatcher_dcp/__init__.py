"""iMatcher adapter for DCP (learning3d 0.1.0, WangYueFt/dcp, Jiang-HB/DiffusionReg).

Example:
    >>> import torch
    >>> from learning3d.models import DCP, DGCNN
    >>> import imatcher_dcp
    >>> net = DCP(feature_model=DGCNN(emb_dims=32)).eval()
    >>> _ = imatcher_dcp.patch(net, matcher="imatcher", k=4, feature_dim=32)
    >>> imatcher_dcp.estimate(net, torch.rand(1, 40, 3), torch.rand(1, 40, 3)).shape
    torch.Size([1, 4, 4])
    >>> _ = imatcher_dcp.unpatch(net)

See :mod:`imatcher_dcp.adapter` for the patch and :mod:`imatcher_dcp.training` for the trainer protocol.
"""

from . import adapter, training
from .adapter import *  # noqa: F403  (exactly adapter.__all__)
from .inference import min_points as min_points
from .training import *  # noqa: F403  (exactly training.__all__)

__all__ = sorted({*adapter.__all__, *training.__all__, "min_points"})
