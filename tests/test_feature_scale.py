"""Features too large for their dtype's products are an error naming the argument, not near-uniform scores."""

from __future__ import annotations

import pytest
import torch

from imatcher_core import IMatcher, IMatcherConfig
from imatcher_core.matcher.validation import feature_limit


def _inputs(dtype, scale_src=1.0, scale_tgt=1.0):
    g = torch.Generator().manual_seed(0)
    src, tgt = torch.rand(2, 20, 3, generator=g, dtype=dtype), torch.rand(2, 18, 3, generator=g, dtype=dtype)
    fs = torch.randn(2, 20, 16, generator=g, dtype=dtype) * scale_src
    ft = torch.randn(2, 18, 16, generator=g, dtype=dtype) * scale_tgt
    return src, tgt, fs, ft


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("which", ["src_feats", "tgt_feats"])
def test_overflowing_features_are_refused(dtype, which):
    matcher = IMatcher(IMatcherConfig(feature_dim=16, k=4)).to(dtype).eval()
    big = 4 * feature_limit(torch.zeros(1, 16, dtype=dtype))
    inputs = _inputs(dtype, big if which == "src_feats" else 1.0, big if which == "tgt_feats" else 1.0)
    with pytest.raises(ValueError, match=rf"{which} has values of magnitude .*overflow"):
        matcher(*inputs)


def test_large_but_safe_features_are_accepted():
    matcher = IMatcher(IMatcherConfig(feature_dim=16, k=4)).eval()
    assert torch.isfinite(matcher(*_inputs(torch.float32, 1e6, 1e6)).scores).all()  # far from the bound
