"""A trained model on a user's own clouds: readers, :func:`load` and ``imatcher register``.

* :mod:`.readers`: ``.ply`` / ``.pcd`` / ``.npy`` / ``.npz`` / ``.xyz`` / ``.txt`` / KITTI ``.bin`` clouds
  and 4×4 transform files (:func:`read_cloud`, :func:`read_transform`);
* :mod:`.inputs`: the clouds brought to what the model was trained on;
* :mod:`.registrar`: :func:`load` a ``train`` / ``compare`` folder, :meth:`Registrar.register` pairs;
* :mod:`.matches`: the correspondences a model kept; :mod:`.pictures`: their drawings;
* :mod:`.cli_register`: the ``imatcher register`` command.
"""

from .readers import Cloud, read_cloud, read_transform
from .registrar import Registrar, Registration, find_model, load

__all__ = ["Cloud", "Registrar", "Registration", "find_model", "load", "read_cloud", "read_transform"]
