"""The A/B comparison (``imatcher compare``): Sinkhorn vs iMatcher on the same model, data and seeds.

* :mod:`.command`: the comparison (:func:`~.command.compare`) and its command line.

Evaluation is :mod:`imatcher_core.experiments.evaluate`'s, the statistics, tables and plots
:mod:`imatcher_core.experiments.results`'.
"""
