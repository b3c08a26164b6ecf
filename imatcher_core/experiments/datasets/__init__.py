"""The data a run trains and tests on, from a ``--data`` spec, and the ``imatcher data-stats`` command.

* :mod:`.options`: :class:`~.options.DataOptions` (how pairs are drawn), the ``--data`` spec and the
  resolved :class:`~.options.DataBundle`;
* :mod:`.resolve`: :func:`~.resolve.resolve_data` (the train / test or validation sets of a spec) and the
  cache of the generated synthetic sets (its lock and the sweep of killed generations);
* :mod:`.wrappers`: subsets, the validation split carved from the training data, PCA normals, limited
  rotations;
* :mod:`.scenes`: the scene datasets (3DMatch, KITTI: real folders or synthetic stand-ins);
* :mod:`.stats`: ``imatcher data-stats``, the share of points the gap loss labels matched per radius.
"""

import pkgutil as _pkgutil

from ..moved import moved_names as _moved_names

# the names of the 0.2 module datasets.py: an ImportError naming the module that holds each now
__getattr__ = _moved_names(__name__, [f"{__name__}.{m}" for m in ["resolve", "options", "wrappers"]],
                           [m.name for m in _pkgutil.iter_modules(__path__)])
