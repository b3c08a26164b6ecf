"""iMatcher in place of LoGDesc_reg's Sinkhorn (float64), plus an MVP-RG evaluation helper."""

from .adapter import MATCHERS, extract_matches, is_patched, patch, patched, unpatch
from .evaluation import estimate_transform, evaluate_mvp

__all__ = ["MATCHERS", "estimate_transform", "evaluate_mvp", "extract_matches", "is_patched", "patch", "patched",
           "unpatch"]
