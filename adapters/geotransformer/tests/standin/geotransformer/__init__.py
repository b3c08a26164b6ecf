"""Test stand-in for the parts of GeoTransformer (qinzheng93/GeoTransformer @ e7a135a) the adapter touches.

Own code reproducing call signatures and tensor contracts only (device-agnostic, CPU-friendly).
"""
