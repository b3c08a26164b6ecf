"""iMatcher adapter for RPMNet (learning3d 0.1.0, yewzijian/RPMNet).

Example:
    >>> import torch
    >>> from learning3d.models import PPFNet, RPMNet
    >>> import imatcher_rpmnet
    >>> net = RPMNet(feature_model=PPFNet(num_neighbors=16)).eval()
    >>> _ = imatcher_rpmnet.patch(net, matcher="imatcher", k=4)
    >>> imatcher_rpmnet.estimate(net, torch.rand(1, 40, 3), torch.rand(1, 40, 3), max_iterations=2).shape
    torch.Size([1, 4, 4])
    >>> _ = imatcher_rpmnet.unpatch(net)

See :mod:`imatcher_rpmnet.adapter` for the patch and :mod:`imatcher_rpmnet.training` for the trainer protocol.
"""

from . import adapter, training
from .adapter import *  # noqa: F403  (exactly adapter.__all__)
from .training import *  # noqa: F403  (exactly training.__all__)

__all__ = sorted({*adapter.__all__, *training.__all__})
