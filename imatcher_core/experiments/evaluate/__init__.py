"""Evaluation of a trained model on a test set, object and scene registration side by side.

* :mod:`.objects`: object registration (ModelNet40 / TUD-L / MVP: rotation and translation errors, inlier
  ratio at the top-k correspondences; :func:`~.objects.evaluate`, :class:`~.objects.EvalResult`);
* :mod:`.scenes`: scene registration (3DMatch / KITTI, GeoTransformer's conventions: registration recall,
  inlier ratio, feature-matching recall);
* :mod:`.breakdown`: the per-condition breakdown of a comparison (by overlap, rotation, ...).
"""
