"""Stand-in for ``geotransformer/utils/pointcloud.py``: ``random_sample_rotation`` (own code, same contract)."""

import numpy as np
from scipy.spatial.transform import Rotation


def random_sample_rotation(rotation_factor=1.0):
    """A (3, 3) rotation of z-y-x Euler angles drawn uniformly in [0, 2 pi / rotation_factor), numpy's global stream."""
    angles = np.random.rand(3) * 2 * np.pi / rotation_factor  # noqa: NPY002 - upstream draws from the global stream
    return Rotation.from_euler("zyx", angles).as_matrix()
