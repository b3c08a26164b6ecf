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

See :mod:`imatcher_dcp.adapter` for the details.
"""

from . import adapter
from .adapter import *  # noqa: F403  (adapter.__all__)
from .inference import min_points

__all__ = [*adapter.__all__, "min_points"]
