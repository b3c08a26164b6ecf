"""iMatcher in place of LoGDesc_reg's Sinkhorn (float64), plus an MVP-RG evaluation helper."""

from .adapter import ADAPTER, MATCHERS, detect, extract_matches, is_patched, patch, patched, unpatch
from .evaluation import estimate_transform, evaluate_mvp

__all__ = ["ADAPTER", "MATCHERS", "detect", "estimate_transform", "evaluate_mvp", "extract_matches", "is_patched",
           "patch", "patched", "unpatch"]
