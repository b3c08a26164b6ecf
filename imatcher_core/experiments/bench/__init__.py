"""Benchmarks (``imatcher bench``): time and memory of IMatcher against the Sinkhorn layers.

* :mod:`.matcher`: the benchmark grid, its table and plot, and the command line;
* :mod:`.compiled`: eager vs ``torch.compile`` (``imatcher bench --compile``);
* :mod:`.timing`: the timing primitives (round-robin repeats, paired ratios, device syncs).
"""
