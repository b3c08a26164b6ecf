"""Benchmarks (``imatcher bench``): time and memory of IMatcher against the Sinkhorn layers.

* :mod:`.matcher`: the benchmark grid, its table and plot, and the command line;
* :mod:`.compiled`: eager vs ``torch.compile`` (``imatcher bench --compile``);
* :mod:`.timing`: the timing primitives (round-robin repeats, paired ratios, device syncs).
"""

import pkgutil as _pkgutil

from ..moved import moved_names as _moved_names

# the names of the 0.2 module bench.py: an ImportError naming the module that holds each now
__getattr__ = _moved_names(__name__, [f"{__name__}.{m}" for m in ["matcher"]],
                           [m.name for m in _pkgutil.iter_modules(__path__)])
