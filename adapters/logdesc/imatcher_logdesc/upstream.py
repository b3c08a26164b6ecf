"""Where the user's LoGDesc checkout is, and its two modules the trainer calls (never copied here).

The checkout (karim416/LoGDesc, or anything with its layout) is found by the kit's rule
(:func:`imatcher_core.plugin.upstream.find_checkout`: ``IMATCHER_LOGDESC_SRC``, else an importable
``models.LoGDesc_reg``):

* ``models/LoGDesc_reg.py``: ``LoGDesc_reg(config)`` (the model, see :mod:`.adapter`);
* ``MVP_RG/registration/dataset.py``: ``furthest_point_sample(pts (P, 3), max_points) -> (K,)``
  indices (its start point drawn from numpy's global RNG) and ``get_lrfs(kpt_indices, points,
  num_points_per_sample, sample_radius, with_lrf) -> (lrfs (K, 3, 3), patches (K, S, 3), knn (K, S),
  planarity (K,), omnivariance (K,), anisotropy (K,))``: the per-keypoint inputs its ``MVP_RG``
  dataset builds. The file is loaded by path (it is no package); it imports ``open3d`` (the
  ``logdesc`` extra: ``pip install imatcher[logdesc]``, CPU build ``open3d-cpu``).

Both files put their own folders on ``sys.path`` when imported (upstream behaviour).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

import numpy as np

from imatcher_core.plugin.upstream import Checkout, find_checkout

__all__ = ["CHECKOUT", "ENV", "checkout_root", "cloud_seed", "dataset_module", "model_module", "seeded_numpy"]

#: What the LoGDesc checkout looks like (the kit's one rule: a path, ``IMATCHER_LOGDESC_SRC``, an importable
#: ``models.LoGDesc_reg``; :func:`imatcher_core.plugin.upstream.find_checkout`).
CHECKOUT = Checkout(name="logdesc", project="LoGDesc", repository="karim416/LoGDesc",
                    markers=("models/LoGDesc_reg.py",), package="models.LoGDesc_reg", argument="src=PATH")
#: The environment variable naming the LoGDesc checkout.
ENV = CHECKOUT.env
_DATASET = Path("MVP_RG") / "registration" / "dataset.py"
_loaded: dict[str, ModuleType] = {}


def checkout_root(src: str | os.PathLike[str] | None = None) -> Path:
    """The LoGDesc checkout: ``src``, else ``$IMATCHER_LOGDESC_SRC``, else an importable ``models.LoGDesc_reg``'s.

    Raises:
        CheckoutNotFoundError: none of them (an ImportError; the message says how to name one).
        NotACheckoutError: the folder named has no ``models/LoGDesc_reg.py`` (a FileNotFoundError).
    """
    return find_checkout(CHECKOUT, src)


def model_module() -> ModuleType:
    """The checkout's ``models.LoGDesc_reg`` module (imported with the checkout first on ``sys.path``)."""
    root = checkout_root()
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    module = importlib.import_module("models.LoGDesc_reg")
    origin = Path(getattr(module, "__file__", "")).resolve()
    if origin.parents[1] != root:
        raise ImportError(f"models.LoGDesc_reg was already imported from {origin}, not from the checkout {root}; "
                          "start a fresh process")  # fmt: skip
    return module


def dataset_module() -> ModuleType:
    """The checkout's ``MVP_RG/registration/dataset.py`` (loaded by path once per checkout).

    Raises:
        ImportError: the file is missing, or one of its imports (``open3d``: the ``logdesc`` extra) is.
    """
    path = checkout_root() / _DATASET
    key = str(path)
    if key in _loaded:
        return _loaded[key]
    if not path.is_file():
        raise ImportError(f"the LoGDesc checkout has no {_DATASET.as_posix()} ({path}): {CHECKOUT.advice()}")
    spec = importlib.util.spec_from_file_location("imatcher_logdesc_upstream_dataset", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except ModuleNotFoundError as err:
        raise ImportError(f"{path} needs {err.name!r}: pip install 'imatcher[logdesc]' (open3d: the CPU build "
                          "is open3d-cpu; on Debian it needs libusb-1.0-0)") from err  # fmt: skip
    for name in ("furthest_point_sample", "get_lrfs"):
        if not callable(getattr(module, name, None)):
            raise ImportError(f"{path} defines no {name}(): not LoGDesc's MVP-RG dataset code")
    _loaded[key] = module
    return module


def cloud_seed(*arrays: np.ndarray) -> int:
    """A 32-bit seed that is a function of the arrays' bytes (the same cloud gives the same seed)."""
    crc = 0
    for a in arrays:
        crc = zlib.crc32(np.ascontiguousarray(a).tobytes(), crc)
    return crc


@contextmanager
def seeded_numpy(seed: int) -> Iterator[None]:
    """The *global* numpy RNG seeded with ``seed`` inside, its previous state back afterwards.

    LoGDesc's dataset functions draw from the global stream (the FPS start point, placeholder
    arrays); seeding it from the cloud makes their output a function of the input (the same
    keypoints for both arms of an A/B comparison and for a resumed run) without disturbing the
    stream the rest of the program sees.
    """
    state = np.random.get_state()  # noqa: NPY002 - upstream draws from the legacy global stream
    np.random.seed(int(seed) % 2**32)  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(state)  # noqa: NPY002
