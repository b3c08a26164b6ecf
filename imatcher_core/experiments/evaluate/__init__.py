"""Evaluation of a trained model on a test set, object and scene registration side by side.

* :mod:`.objects`: object registration (ModelNet40 / TUD-L / MVP: rotation and translation errors, inlier
  ratio at the top-k correspondences; :func:`~.objects.evaluate`, :class:`~.objects.EvalResult`);
* :mod:`.scenes`: scene registration (3DMatch / KITTI, the benchmarks' published conventions: registration recall,
  inlier ratio, feature-matching recall);
* :mod:`.breakdown`: the per-condition breakdown of a comparison (by overlap, rotation, ...).
"""

import pkgutil as _pkgutil

from ..moved import moved_names as _moved_names

# the names of the 0.2 module evaluate.py: an ImportError naming the module that holds each now
__getattr__ = _moved_names(__name__, [f"{__name__}.{m}" for m in ["objects"]],
                           [m.name for m in _pkgutil.iter_modules(__path__)])
