"""Finding the user's checkout of a baseline: one rule and one set of error messages for every adapter.

:func:`find_checkout` looks, in this order, at a path argument (``--upstream-src PATH``, ``build_model(src=...)``),
the environment variable ``IMATCHER_<NAME>_SRC`` (:func:`checkout_env`) and the folder an importable (installed or
``PYTHONPATH``) package of the checkout sits in. The first one given must be a checkout (it holds every
``markers`` entry), else :class:`NotACheckoutError` says which place named it and what it lacks; with none of
them, :class:`CheckoutNotFoundError` says how to name one.
"""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Checkout", "CheckoutNotFoundError", "NotACheckoutError", "checkout_env", "find_checkout"]


class CheckoutNotFoundError(ValueError, ImportError):
    """No checkout of a baseline is named (no path, no ``IMATCHER_<NAME>_SRC``, no importable package)."""


class NotACheckoutError(FileNotFoundError):
    """The folder a path, the environment or the installed package names lacks a file of the checkout."""


@dataclass(frozen=True)
class Checkout:
    """What a baseline's checkout looks like, for :func:`find_checkout`'s search and its messages.

    Attributes:
        name: the adapter's name (``"logdesc"``): the environment variable is ``IMATCHER_<NAME>_SRC``.
        project: the baseline's name in messages (``"LoGDesc"``).
        repository: where it comes from (``"karim416/LoGDesc"``).
        markers: paths inside the checkout that must exist (``"models/LoGDesc_reg.py"``; a trailing ``/``: a
            folder).
        package: a module or package of the checkout (``"models.LoGDesc_reg"``, ``"geotransformer"``) found by
            import when nothing names the checkout (the checkout is the folder its top-level package is in), or
            None (no search by import).
        argument: how a path is given in messages (``"--upstream-src PATH"``).
    """

    name: str
    project: str
    repository: str
    markers: tuple[str, ...]
    package: str | None = None
    argument: str = "--upstream-src PATH"

    @property
    def env(self) -> str:
        """``IMATCHER_<NAME>_SRC``."""
        return checkout_env(self.name)

    def advice(self) -> str:
        """How to name a checkout, for the messages."""
        where = f"pass {self.argument} or set {self.env}=<checkout>"
        if self.package:
            where += " or put the checkout on PYTHONPATH"
        return f"{where} (a checkout of {self.repository} with {', '.join(self.markers)})"


def checkout_env(name: str) -> str:
    """The environment variable naming the checkout of adapter ``name``: ``IMATCHER_<NAME>_SRC``."""
    return f"IMATCHER_{name.upper()}_SRC"


def _checked(spec: Checkout, root: Path, named_by: str) -> Path:
    missing = [m for m in spec.markers if not ((root / m).is_dir() if m.endswith("/") else (root / m).is_file())]
    if missing:
        raise NotACheckoutError(f"{named_by} {root} is not a {spec.project} checkout: no {', '.join(missing)} "
                                f"there; {spec.advice()}")  # fmt: skip
    return root


def _package_root(spec: Checkout) -> Path | None:
    if spec.package is None:
        return None
    top = spec.package.split(".")[0]
    try:
        found = importlib.util.find_spec(top) and importlib.util.find_spec(spec.package)
    except (ImportError, ValueError):  # a parent that is no package, a module without a spec
        return None
    if not found or found.origin is None:
        return None
    parts = spec.package.count(".") + 1  # a package's origin is its __init__.py, one folder deeper than a module's
    return Path(found.origin).resolve().parents[parts if found.submodule_search_locations is not None else parts - 1]


def find_checkout(spec: Checkout, path: str | os.PathLike[str] | None = None) -> Path:
    """The checkout: ``path``, else ``$IMATCHER_<NAME>_SRC``, else the folder above the importable ``spec.package``.

    Args:
        spec: what the checkout looks like.
        path: the path argument (None or ``""``: not given).

    Returns:
        The checkout's root, absolute.

    Raises:
        NotACheckoutError: the first place that names a folder names one without ``spec.markers``.
        CheckoutNotFoundError: no place names one.
    """
    if path not in (None, ""):
        return _checked(spec, Path(path).expanduser().resolve(), spec.argument.split()[0])
    env = os.environ.get(spec.env)
    if env:
        return _checked(spec, Path(env).expanduser().resolve(), f"{spec.env}={env}:")
    root = _package_root(spec)
    if root is not None:
        return _checked(spec, root, f"the importable {spec.package} at")
    raise CheckoutNotFoundError(f"no {spec.project} checkout found: {spec.advice()}")
