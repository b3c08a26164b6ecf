from .learnable_sinkhorn import LearnableLogOptimalTransport

__all__ = ["LearnableLogOptimalTransport"]
