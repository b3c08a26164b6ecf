"""LoGDesc's per-pair inputs, built by the user's checkout exactly as its ``MVP_RG`` dataset builds them.

For each cloud of a pair (upstream ``MVP_RG/registration/dataset.py``, ``MVP_RG.__getitem__``):
``furthest_point_sample(cloud, max_points=num_keypoints)`` keypoint indices (all points when the
cloud has no more than ``num_keypoints``), then ``get_lrfs(indices, cloud,
num_points_per_sample=patch_points, sample_radius=sample_radius)``: the local reference frames
and the planarity / omnivariance / anisotropy of each keypoint's ``patch_points`` nearest points
*of the full cloud*. Upstream's order of calls (FPS source, FPS target, LRFs source, LRFs target)
is kept, inside :func:`~.upstream.seeded_numpy` seeded from the pair's points, so the inputs are
a function of the pair (see there why).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from imatcher_core._checks import check

from . import upstream

__all__ = ["InputSettings", "logdesc_inputs"]

_FEATURES = ("planarity", "omnivariance", "anisotropy")


@dataclass(frozen=True)
class InputSettings:
    """How a pair becomes LoGDesc's inputs (defaults: LoGDesc's MVP-RG setup)."""

    num_keypoints: int = 768  # FPS keypoints per cloud (mvp_test.py --max_keypoints, the paper's 768)
    patch_points: int = 128  # neighbours per keypoint for its LRF and features (dataset.py)
    sample_radius: float = 0.3  # MVP_RG(sample_radius=0.3)

    def __post_init__(self) -> None:
        """Validate the settings (positive counts, positive finite radius)."""
        for name in ("num_keypoints", "patch_points"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not (np.isfinite(self.sample_radius) and self.sample_radius > 0):
            raise ValueError(f"sample_radius must be a finite number > 0, got {self.sample_radius!r}")

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> InputSettings:
        """Settings from a dict (``None``: the defaults)."""
        return cls(**(d or {}))


def _cloud_inputs(module: Any, cloud: np.ndarray, settings: InputSettings) -> dict[str, np.ndarray]:
    """Keypoint indices (upstream FPS) for one cloud; the LRFs are added by :func:`_add_lrfs`."""
    if settings.num_keypoints < len(cloud):
        idx = np.asarray(module.furthest_point_sample(cloud, max_points=settings.num_keypoints), dtype=np.int64)
    else:
        idx = np.arange(len(cloud), dtype=np.int64)
    return {"indices": idx}


def _add_lrfs(module: Any, cloud: np.ndarray, item: dict[str, np.ndarray], settings: InputSettings) -> None:
    lrfs, _patches, _knn, planarity, omnivariance, anisotropy = module.get_lrfs(
        item["indices"], cloud, num_points_per_sample=settings.patch_points, sample_radius=settings.sample_radius,
        with_lrf=True,
    )
    item["lrfs"] = np.asarray(lrfs)
    for name, value in zip(_FEATURES, (planarity, omnivariance, anisotropy)):
        item[name] = np.asarray(value)[:, None]  # (K, 1), as the dataset's np.expand_dims(..., -1)


def logdesc_inputs(src: Tensor, tgt: Tensor, settings: InputSettings | None = None) -> dict[str, Tensor]:
    """LoGDesc's input dict of a batch of pairs.

    Args:
        src: :math:`(B, P, 3)` full source clouds (MVP-RG: 2048 points).
        tgt: :math:`(B, Q, 3)` full target clouds.
        settings: keypoints, patch size and radius (default :class:`InputSettings`).

    Returns:
        On ``src``'s device: ``pc0``/``keypoints0`` :math:`(B, K, 3)`, ``pc1``/``keypoints1``
        :math:`(B, K', 3)` (``src``'s dtype), ``lrfs_i`` :math:`(B, K, 3, 3)`, ``lrfs_j``,
        ``planarity0``, ``omnivariance0``, ``anisotropy0`` :math:`(B, K, 1)` and the ``...1`` of the
        target (float64), ``kpt_indices0`` :math:`(B, K)`, ``kpt_indices1`` (int64 indices into the clouds).

    Raises:
        ValueError: clouds that are not ``(B, P, 3)`` with one batch size, or fewer points than
            ``settings.patch_points``. ImportError: no LoGDesc checkout (see :mod:`.upstream`).
    """
    settings = settings or InputSettings()
    for name, x in (("src", src), ("tgt", tgt)):
        check(isinstance(x, Tensor) and x.ndim == 3 and x.shape[2] == 3 and x.is_floating_point(),
              f"{name} must be a float (B, P, 3) tensor, got {getattr(x, 'shape', type(x))}")
    check(src.shape[0] == tgt.shape[0], f"src has {src.shape[0]} clouds but tgt has {tgt.shape[0]}")
    for name, x in (("src", src), ("tgt", tgt)):
        check(x.shape[1] >= settings.patch_points,
              f"{name} has {x.shape[1]} points per cloud, fewer than patch_points={settings.patch_points}")
    module = upstream.dataset_module()
    items: list[tuple[dict[str, np.ndarray], dict[str, np.ndarray]]] = []
    for s, t in zip(src.detach().cpu().double().numpy(), tgt.detach().cpu().double().numpy()):
        with upstream.seeded_numpy(upstream.cloud_seed(s, t)):
            a, b = _cloud_inputs(module, s, settings), _cloud_inputs(module, t, settings)
            _add_lrfs(module, s, a, settings)
            _add_lrfs(module, t, b, settings)
        items.append((a, b))
    dev = src.device

    def stack(side: int, key: str, dtype: torch.dtype) -> Tensor:
        return torch.from_numpy(np.stack([it[side][key] for it in items])).to(device=dev, dtype=dtype)

    idx0, idx1 = stack(0, "indices", torch.int64), stack(1, "indices", torch.int64)
    kpts0 = torch.gather(src, 1, idx0[..., None].expand(-1, -1, 3))
    kpts1 = torch.gather(tgt, 1, idx1[..., None].expand(-1, -1, 3))
    out = {"pc0": kpts0, "pc1": kpts1, "keypoints0": kpts0, "keypoints1": kpts1,
           "lrfs_i": stack(0, "lrfs", torch.float64), "lrfs_j": stack(1, "lrfs", torch.float64),
           "kpt_indices0": idx0, "kpt_indices1": idx1}  # fmt: skip
    for name in _FEATURES:
        out[f"{name}0"], out[f"{name}1"] = stack(0, name, torch.float64), stack(1, name, torch.float64)
    return out
