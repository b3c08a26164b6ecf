"""iMatcher: local-to-global geometric-consistency matching for point cloud registration."""

__version__ = "0.1.0"
