"""The A/B comparison (``imatcher compare``): Sinkhorn vs iMatcher on the same model, data and seeds.

* :mod:`.command`: the comparison (:func:`~.command.compare`) and its command line.

Evaluation is :mod:`imatcher_core.experiments.evaluate`'s, the statistics, tables and plots
:mod:`imatcher_core.experiments.results`'.
"""

import pkgutil as _pkgutil

from ..moved import moved_names as _moved_names

# the names of the 0.2 module compare.py: an ImportError naming the module that holds each now
__getattr__ = _moved_names(__name__, [f"{__name__}.{m}" for m in ["command"]],
                           [m.name for m in _pkgutil.iter_modules(__path__)])
