"""The GeoTransformer README states what the adapter does: its documented defaults, read from the code."""

from __future__ import annotations

import re
from pathlib import Path

import imatcher_geotransformer
import pytest
import torch
from imatcher_geotransformer.dense import DEFAULT_MAX_CHUNK_ELEMENTS, patch_chunk_size

README = " ".join((Path(__file__).resolve().parents[1] / "README.md").read_text().split())


def test_readme_chunk_budget_is_the_code():
    found = re.search(r"\(2\^(\d+) by default: (\d+) patches at K=(\d+), (\d+) at K=(\d+), d=(\d+)\)", README)
    assert found is not None
    power, at_small, small, at_large, large, d = (int(v) for v in found.groups())
    assert DEFAULT_MAX_CHUNK_ELEMENTS == 2**power
    assert patch_chunk_size(10_000, small, small, d) == at_small
    assert patch_chunk_size(10_000, large, large, d) == at_large


def test_readme_chunks_share_one_batchnorm_in_training():
    """No claim of per-chunk statistics: h2's BatchNorm pools every chunk (tested in test_geotr_chunking)."""
    assert "each chunk has its own BatchNorm" not in README
    assert "h2's BatchNorm runs once over the points of every chunk" in README


@pytest.mark.parametrize("points", [16, 128])
def test_readme_k_and_width_defaults_are_the_code(geotr_standin, points):
    found = re.search(r"`k` \(descriptor-graph neighbours; default (\d+) when `num_points_in_patch >= (\d+)`, "
                      r"[^)]*? else (\d+)\), `feature_dim` \(d, default (\d+)\)", README)  # fmt: skip
    assert found is not None
    k_large, threshold, k_small, width = (int(v) for v in found.groups())
    torch.manual_seed(0)
    model = geotr_standin.create_model(geotr_standin.make_cfg(num_points_in_patch=points)).eval()
    imatcher_geotransformer.patch(model, matcher="imatcher")
    config = model.imatcher.config
    assert config.k == (k_large if points >= threshold else k_small)
    assert config.feature_dim == width
