"""The data a run trains and tests on, from a ``--data`` spec, and the ``imatcher data-stats`` command.

* :mod:`.resolve`: :class:`~.resolve.DataOptions`, the ``--data`` spec and :func:`~.resolve.resolve_data`
  (the train / validation / test splits, the cached synthetic data and its lock, the dataset wrappers);
* :mod:`.scenes`: the scene datasets (3DMatch, KITTI: real folders or synthetic stand-ins);
* :mod:`.stats`: ``imatcher data-stats``, the share of points the gap loss labels matched per radius.
"""
