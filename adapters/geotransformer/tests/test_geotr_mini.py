"""The mini model's parts: point-pair convolutions, geometric embedding and attention (shapes, invariance)."""

from __future__ import annotations

import math

import pytest
import torch
from imatcher_geotransformer.mini import MiniConfig, MiniGeoTransformer, build_data_dict
from imatcher_geotransformer.mini_attention import GeometricEmbedding, MiniTransformer, sinusoids
from imatcher_geotransformer.mini_backbone import MiniBackbone, oriented_normals, pair_features

TINY = MiniConfig(voxel_size=0.05, hidden_dim=16, output_dim=16, num_neighbors=8, coarse_neighbors=6,
                  num_points_in_patch=12, num_correspondences=16, num_targets=16, num_heads=2)  # fmt: skip


def _rotation(seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(seed), dtype=dtype))
    return q * torch.sign(torch.linalg.det(q))


def _cloud(n: int, seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """A bumpy surface 1.5-2.5 m in front of the origin (the sensor)."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g, dtype=dtype) * 2 - 1
    z = 2.0 + 0.3 * torch.sin(3 * xy[:, 0]) * torch.cos(2 * xy[:, 1])
    return torch.cat([xy, z[:, None]], dim=1)


def test_normals_face_the_sensor_and_pair_features_are_bounded():
    pts = _cloud(300, 0)
    idx, normals, shape = oriented_normals(pts, 8)
    assert idx.shape == (300, 8) and normals.shape == (300, 3) and shape.shape == (300, 3)
    assert ((normals * pts).sum(-1) <= 0).all()  # towards the origin
    torch.testing.assert_close(normals.norm(dim=-1), torch.ones(300, dtype=pts.dtype))
    torch.testing.assert_close(shape.sum(-1), torch.ones(300, dtype=pts.dtype))
    ppf = pair_features(pts, normals, pts, normals, idx, 0.4)
    assert ppf.shape == (300, 8, 4) and (ppf[..., 0] >= 0).all() and (ppf[..., 1:].abs() <= 1 + 1e-9).all()


def test_geometric_embedding_is_rotation_invariant_and_sees_angles():
    torch.manual_seed(0)
    emb = GeometricEmbedding(16, sigma_d=0.2, sigma_a=15.0, angle_k=3).double()
    pts = _cloud(40, 1)
    out = emb(pts)
    assert out.shape == (40, 40, 16)
    rot = _rotation(2)
    torch.testing.assert_close(emb(pts @ rot.T + torch.tensor([0.3, -1.0, 2.0], dtype=pts.dtype)), out)
    # the angular part contributes: without it (angle_k=0) the same distance projection gives another embedding
    flat = GeometricEmbedding(16, sigma_d=0.2, angle_k=0).double()
    flat.proj_d.load_state_dict(emb.proj_d.state_dict())
    assert not torch.allclose(flat(pts), out)


def test_sinusoids_match_a_hand_computed_case():
    x = torch.tensor([0.0, 1.0], dtype=torch.float64)
    out = sinusoids(x, 4)  # frequencies 1 and 1e-2
    torch.testing.assert_close(out[1], torch.tensor([math.sin(1.0), math.sin(0.01), math.cos(1.0), math.cos(0.01)],
                                                    dtype=torch.float64))  # fmt: skip
    torch.testing.assert_close(out[0], torch.tensor([0.0, 0.0, 1.0, 1.0], dtype=torch.float64))


def test_backbone_and_transformer_are_invariant_to_rotations_about_the_sensor():
    torch.manual_seed(0)
    backbone, transformer = MiniBackbone(TINY).double(), MiniTransformer(16, 16, 2).double()
    levels = [_cloud(n, k) for k, n in enumerate((400, 120, 40))]
    rot = _rotation(3)
    fine, coarse = backbone._cloud(levels)
    fine_r, coarse_r = backbone._cloud([p @ rot.T for p in levels])
    assert fine.shape == (400, 16) and coarse.shape == (40, 16)
    torch.testing.assert_close(fine_r, fine)
    torch.testing.assert_close(coarse_r, coarse)
    other = _cloud(40, 7)
    r, s = transformer(levels[2], other, coarse, coarse.flip(0))
    r2, s2 = transformer(levels[2] @ rot.T, other @ _rotation(4).T, coarse, coarse.flip(0))
    assert r.shape == (40, 16) and s.shape == (40, 16)
    torch.testing.assert_close(r2, r)
    torch.testing.assert_close(s2, s)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_model_outputs_shapes_and_masks(dtype):
    torch.manual_seed(0)
    net = MiniGeoTransformer(TINY).to(dtype).eval()
    ref, src = _cloud(900, 10, dtype), _cloud(700, 11, dtype)
    with torch.no_grad():
        out = net(build_data_dict(ref, src, torch.eye(4, dtype=dtype), TINY))
    p, k = out["ref_node_corr_indices"].shape[0], TINY.num_points_in_patch
    assert 0 < p <= TINY.num_correspondences
    assert out["ref_node_corr_knn_points"].shape == (p, k, 3) and out["src_node_corr_knn_masks"].shape == (p, k)
    assert out["matching_scores"].shape == (p, k + 1, k + 1) and out["matching_scores"].dtype == dtype
    masks = out["ref_node_corr_knn_masks"]
    assert masks.any(1).all()  # every kept patch has a point; empty slots hold the zero sentinel
    assert (out["ref_node_corr_knn_points"][~masks] == 0).all()
    torch.testing.assert_close(out["ref_feats_c"].norm(dim=1), torch.ones(out["ref_feats_c"].shape[0], dtype=dtype))
    assert out["estimated_transform"].shape == (4, 4) and torch.isfinite(out["estimated_transform"]).all()
