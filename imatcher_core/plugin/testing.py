"""Test support: import a baseline's stand-in (or checkout) in isolation; the device the device tests run on."""

from __future__ import annotations

import importlib.util
import os
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

import torch

from .kit import to_device  # re-exported: the tests' name for it
from .upstream import Checkout, CheckoutNotFoundError, find_checkout

__all__ = [
    "TEST_DEVICE_ENV",
    "assert_close_at_scale",
    "assert_grads_close",
    "checkout_or_skip",
    "cpu_grads",
    "device_under_test",
    "hide_cuda",
    "isolated_import_path",
    "load_module",
    "to_device",
]

#: The environment variable naming the device of the tests marked ``cuda`` (default ``"cuda"``).
TEST_DEVICE_ENV = "IMATCHER_TEST_DEVICE"


@contextmanager
def isolated_import_path(path: str | Path, top_level: Sequence[str]) -> Iterator[None]:
    """``path`` first on ``sys.path`` inside, with the packages ``top_level`` imported afresh from it.

    On exit ``sys.path`` is restored, the modules imported under ``top_level`` are dropped and the
    ones that were loaded before are put back, so two baselines' packages of the same name (or a
    stand-in and the real checkout) never see each other.

    Args:
        path: the folder holding the packages.
        top_level: the top-level package names to isolate (e.g. ``("models",)``).
    """
    saved_path = list(sys.path)
    saved = {k: v for k, v in sys.modules.items() if k.split(".")[0] in top_level}
    for k in saved:
        del sys.modules[k]
    sys.path.insert(0, str(path))
    try:
        yield
    finally:
        sys.path[:] = saved_path
        for k in [k for k in sys.modules if k.split(".")[0] in top_level]:
            del sys.modules[k]
        sys.modules.update(saved)


def load_module(path: str | Path, name: str) -> ModuleType:
    """Import the file ``path`` as a module called ``name`` (not entered in ``sys.modules``).

    Args:
        path: the ``.py`` file (e.g. a stand-in's ``experiments/<name>/model.py``, not a package).
        name: the module's ``__name__``.

    Returns:
        The executed module.
    """
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def checkout_or_skip(spec: Checkout) -> Path:
    """The user's checkout of a baseline (:func:`~.upstream.find_checkout`), or skip the calling test without one.

    A named folder that is no checkout still fails (:class:`~.upstream.NotACheckoutError`): a wrong setting
    should not pass silently as a skip.
    """
    try:
        return find_checkout(spec)
    except CheckoutNotFoundError as err:
        import pytest

        pytest.skip(str(err))


def device_under_test() -> tuple[torch.device, str | None]:
    """The device of the tests marked ``cuda`` and, when they cannot run there, why (else None).

    ``IMATCHER_TEST_DEVICE`` names it (default ``"cuda"``): on a machine without CUDA the tests are
    skipped, and ``IMATCHER_TEST_DEVICE=cpu`` runs the same tests on the CPU (a dry run of the GPU
    check, ``benchmarks/gpu_check.sh --dry-run``). They compare against a CPU run either way.
    """
    name = os.environ.get(TEST_DEVICE_ENV, "") or "cuda"
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ValueError(f"{TEST_DEVICE_ENV}={name!r} is not a torch device") from err
    if device.type == "cuda" and not torch.cuda.is_available():
        return device, f"needs CUDA (or {TEST_DEVICE_ENV}=cpu for a dry run on the CPU)"
    return device, None


@contextmanager
def hide_cuda() -> Iterator[None]:
    """Inside, ``torch.cuda.is_available()`` is False: for the CPU reference run of a device test.

    learning3d's ``DGCNN`` builds its neighbour indices on ``cuda`` whenever CUDA is available,
    whatever the input's device, so a learning3d DCP cannot run on the CPU of a CUDA machine otherwise.
    """
    saved = torch.cuda.is_available
    torch.cuda.is_available = lambda: False
    try:
        yield
    finally:
        torch.cuda.is_available = saved


def cpu_grads(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The gradients of ``module``'s parameters that have one, by name, on the CPU."""
    return {n: p.grad.detach().cpu() for n, p in module.named_parameters() if p.grad is not None}


def assert_grads_close(got: dict[str, torch.Tensor], want: dict[str, torch.Tensor], tol: float) -> None:
    """The same parameters have gradients on both sides, each within ``tol`` times ``max(1, max |want|)``.

    Raises:
        AssertionError: naming the first parameter that differs (or the names that differ).
    """
    assert want, "no parameter has a gradient"
    assert got.keys() == want.keys(), f"gradients of different parameters: {sorted(got.keys() ^ want.keys())}"
    for name, w in want.items():
        scale = max(1.0, float(w.abs().max()))
        err = float((got[name].to(w.device) - w).abs().max())
        assert err <= tol * scale, f"{name}: |got - want| = {err:.3g} > {tol * scale:.3g}"


def assert_close_at_scale(
    actual: torch.Tensor, expected: torch.Tensor, *, eps_units: float = 64.0, scale: float | None = None
) -> None:
    """``torch.testing.assert_close`` with tolerances taken from the quantity's own scale and dtype.

    Two computations of one quantity in a different order (another chunking, batch layout, BLAS
    kernel or SIMD width) agree to a few rounding steps of the *largest* terms involved, not of each
    entry: a log-domain score of 10 computed next to scores of 30 carries the rounding of 30. So
    ``atol = eps_units * eps * scale`` with ``scale`` the largest finite ``|expected|`` (or the given
    one) and ``rtol = eps_units * eps``, ``eps`` being ``expected``'s machine epsilon. Infinities must
    match exactly.

    Args:
        actual: the computed tensor.
        expected: the reference, same shape; a floating dtype.
        eps_units: how many rounding steps to allow (64 by default: enough for a few hundred
            accumulated products on any CPU, far below any change of the function).
        scale: the scale of the quantity (None: from ``expected``).
    """
    finite = expected[torch.isfinite(expected)]
    if scale is None:
        scale = float(finite.abs().max()) if finite.numel() else 1.0
    eps = torch.finfo(expected.dtype).eps
    tol = eps_units * eps
    torch.testing.assert_close(actual, expected, atol=tol * max(scale, torch.finfo(expected.dtype).tiny), rtol=tol)
