"""The A/B comparison (``imatcher compare``): Sinkhorn vs iMatcher on the same model, data and seeds.

* :mod:`.command`: the comparison (:func:`~.command.compare`: its checks, one seed or several) and its
  command line;
* :mod:`.arms`: one seed's A/B (each arm trained or loaded, then evaluated; its tables and record);
* :mod:`.seeds`: several seeds (where each loads from, the pooled tables, record and plots);
* :mod:`.record`: ``results.json``'s record (one builder for one seed and several) and ``table.md``'s header.

Evaluation is :mod:`imatcher_core.experiments.evaluate`'s, the statistics, tables and plots
:mod:`imatcher_core.experiments.results`'.
"""

import pkgutil as _pkgutil

from ..moved import moved_names as _moved_names

# the names of the 0.2 module compare.py: an ImportError naming the module that holds each now
__getattr__ = _moved_names(__name__, [f"{__name__}.{m}" for m in ["command", "arms", "record"]],
                           [m.name for m in _pkgutil.iter_modules(__path__)])
