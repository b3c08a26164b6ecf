"""The experiment runner: training, A/B comparison, evaluation, reports, benchmarks and the ``imatcher`` command.

Built on the library (:mod:`imatcher_core`) and the adapters, which it finds through
:mod:`.registry`; nothing in the library imports this package. Grouped by job:

* :mod:`.train`: ``imatcher train`` (the run's config, the model, the loop, the command line, DDP);
* :mod:`.compare`: ``imatcher compare`` (the Sinkhorn vs iMatcher A/B);
* :mod:`.evaluate`: object and scene evaluation side by side, and the per-condition breakdown;
* :mod:`.results`: paired statistics, markdown tables and plots;
* :mod:`.datasets`: the data a run uses (``--data``) and ``imatcher data-stats``;
* :mod:`.io`: atomic files, folder locks, the run folder and checkpoints;
* :mod:`.bench`: ``imatcher bench``;
* :mod:`.run`: ``imatcher run`` (an upstream script, its models' matcher swapped);
* :mod:`.cli` (the ``imatcher`` command), :mod:`.registry` (the adapters), :mod:`.argtypes` (option
  types shared by the commands), :mod:`.testing` (small configs for tests).

The module paths of 0.2 that 0.3.0 removed raise an error naming their new path (:mod:`.moved`).
"""

from . import moved

moved.install()
