"""Stand-in for karim416/LoGDesc ``MVP_RG/registration/dataset.py`` (own code; contract only).

Reproduced: the two functions the adapter calls, with upstream's signatures, dtypes and shapes,
and their use of numpy's *global* RNG (upstream's FPS draws its start point there and
``get_lrfs`` draws placeholder arrays before filling them). Upstream defines
``furthest_point_sample`` in ``MVP_RG/pcd.py`` and imports it here (with ``open3d``); the stand-in
keeps both in this file and needs neither.

* ``furthest_point_sample(pts (P, 3), max_points) -> (max_points,)`` int indices;
* ``get_lrfs(kpt_indices (K,), points (P, 3), num_points_per_sample=1024, sample_radius=0.3,
  with_lrf=True) -> (lrfs (K, 3, 3) float32, patches (K, S, 3), knn (K, S) int, planarity (K,),
  omnivariance (K,), anisotropy (K,))`` from the covariance of each keypoint's S nearest points.
"""

import numpy as np


def furthest_point_sample(pts, max_points):
    pts = np.asarray(pts)
    n = len(pts)
    chosen = np.zeros(max_points, dtype=int)
    chosen[0] = np.random.randint(0, n)  # noqa: NPY002 - upstream draws from the global stream
    d2 = np.full(n, np.inf)
    for i in range(1, max_points):
        d2 = np.minimum(d2, ((pts - pts[chosen[i - 1]]) ** 2).sum(-1))
        chosen[i] = int(np.argmax(d2))
    return chosen


def get_lrfs(kpt_indices, points, num_points_per_sample=1024, sample_radius=0.3, with_lrf=True):
    kpts = points[kpt_indices]
    np.random.rand(len(kpts), num_points_per_sample, 3)  # noqa: NPY002 - upstream's placeholder draws
    np.random.rand(len(kpts), 3, 3)  # noqa: NPY002
    dist = ((kpts[:, None, :] - points[None, :, :]) ** 2).sum(-1)
    knn = np.argsort(dist, axis=1, kind="stable")[:, :num_points_per_sample]
    patches = points[knn]
    offsets = patches - kpts[:, None, :]
    cov = np.einsum("kni,knj->kij", offsets, offsets) / num_points_per_sample
    vals, vecs = np.linalg.eigh(cov)  # ascending
    l0, l1, l2 = vals[:, 2], vals[:, 1], vals[:, 0]
    safe = np.where(l0 > 0, l0, 1.0)
    planarity, anisotropy = (l1 - l2) / safe, (l0 - l2) / safe
    omnivariance = np.cbrt(np.clip(l0 * l1 * l2, 0.0, None))
    z = vecs[:, :, 0]
    z = z * np.where((np.einsum("ki,kni->k", z, -offsets) < 0), -1.0, 1.0)[:, None]
    weight = (sample_radius - np.linalg.norm(offsets, axis=-1)) ** 2 * np.einsum("kni,ki->kn", offsets, z) ** 2
    tangent = offsets - np.einsum("kni,ki->kn", offsets, z)[..., None] * z[:, None, :]
    x = np.einsum("kn,kni->ki", weight, tangent)
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    x = np.where(norm > 1e-4, x / np.where(norm > 0, norm, 1.0), np.array([1.0, 0.0, 0.0]))
    y = np.cross(z, x)
    y /= np.linalg.norm(y, axis=-1, keepdims=True).clip(1e-12)
    x = np.cross(y, z)
    lrfs = np.stack([x, y, z], axis=-1)
    return lrfs.astype(np.float32), patches, knn, planarity, omnivariance, anisotropy
