"""Training (``imatcher train``): what a run is, the model, the loop, the command line, several processes.

* :mod:`.config`: what a run is (:class:`~.config.TrainConfig`, :class:`~.config.TrainResult`), the
  adapters' size presets and the values a run resolves from them;
* :mod:`.build`: the model, built reproducibly, initialised from a backbone checkpoint or loaded once trained;
* :mod:`.setup`: a run's set-up (its state, the output folder claimed, data, model, optimizer);
* :mod:`.loop`: the training loop (:func:`~.loop.train`): resume or fresh start, epochs, steps, checkpoints;
* :mod:`.batches`: batches of pairs (collated, loaded in a sampler's order) and a batch's pose estimate;
* :mod:`.command`: the ``imatcher train`` command line (``add_arguments``, ``config_from_args``, ``run``);
* :mod:`.distributed`: torchrun's processes (DDP, the sharded sampler);
* :mod:`.radius`: the gap loss's default match radius, from the training data's point density.

The run folder, its log and checkpoints are :mod:`imatcher_core.experiments.io`'s.
"""

import pkgutil as _pkgutil

from ..moved import moved_names as _moved_names

# the names of the 0.2 module train.py: an ImportError naming the module that holds each now
__getattr__ = _moved_names(
    __name__,
    [*(f"{__name__}.{m}" for m in ("config", "build", "loop", "batches", "command")),
     "imatcher_core.experiments.io.rundir"],
    [m.name for m in _pkgutil.iter_modules(__path__)],
)
