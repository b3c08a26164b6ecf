"""Evaluation hooks of the runner's scene-level protocol: the fine matching's threshold and the patch's overhead.

* :func:`set_confidence_threshold` / :func:`confidence_threshold_of`: the ``confidence_threshold`` of the model's
  ``fine_matching`` (GeoTransformer's ``LocalGlobalRegistration``: it keeps the mutual top-k correspondences whose
  probability is above it), for either arm; on an iMatcher-patched model also the patch's own option (which
  otherwise overrides the module's value for each call).
* :func:`evaluation_timing`: while open, the iMatcher patch measures what it adds to the user's pipeline beyond
  the model's own work (recovering each patch slot's fine-point index by exact row look-up, and the check that
  the recovered features reproduce the model's scores) and appends it, in ms, to the yielded list; the runner
  reports it as a separate column and leaves it out of the per-pair time.
"""

from __future__ import annotations

import contextlib
import contextvars
import time
from collections.abc import Iterator

import torch
from torch import Tensor, nn

from imatcher_core.plugin import unwrap_parallel

__all__ = ["confidence_threshold_of", "evaluation_timing", "overhead_clock", "set_confidence_threshold"]

_CLOCK: contextvars.ContextVar[list[float] | None] = contextvars.ContextVar("imatcher_geotransformer_clock",
                                                                              default=None)  # fmt: skip


def _fine_matching(net: nn.Module) -> nn.Module:
    fm = getattr(unwrap_parallel(net), "fine_matching", None)
    if fm is None or not hasattr(fm, "confidence_threshold"):
        raise ValueError("net: the model has no fine_matching with a confidence_threshold "
                         "(GeoTransformer's LocalGlobalRegistration)")  # fmt: skip
    return fm


def set_confidence_threshold(net: nn.Module, value: float) -> None:
    """Set the fine matching's confidence threshold (either arm; see the module docstring).

    Args:
        net: a GeoTransformer model (patched or not).
        value: the threshold, in ``[0, 1)``.

    Raises:
        ValueError: ``value`` outside ``[0, 1)``, or a model without such a threshold.
    """
    value = float(value)
    if not 0.0 <= value < 1.0:
        raise ValueError(f"value must be in [0, 1), got {value!r}")
    fm = _fine_matching(net)
    fm.confidence_threshold = value
    options = getattr(fm, "_imatcher_options", None)
    if isinstance(options, dict) and options.get("confidence_threshold") is not None:
        options["confidence_threshold"] = value


def confidence_threshold_of(net: nn.Module) -> float:
    """The confidence threshold the model's fine matching applies (the patch's option when it sets one)."""
    fm = _fine_matching(net)
    options = getattr(fm, "_imatcher_options", None)
    if isinstance(options, dict) and options.get("confidence_threshold") is not None:
        return float(options["confidence_threshold"])
    return float(fm.confidence_threshold)


@contextlib.contextmanager
def evaluation_timing() -> Iterator[list[float]]:
    """Collect the patch's own overhead (ms per fine-matching call) of the forwards run inside."""
    clock: list[float] = []
    token = _CLOCK.set(clock)
    try:
        yield clock
    finally:
        _CLOCK.reset(token)


def overhead_clock() -> list[float] | None:
    """The list of the open :func:`evaluation_timing`, or None (the patch then measures nothing)."""
    return _CLOCK.get()


def stopwatch(like: Tensor) -> float:
    """``time.perf_counter()`` after the device's queued work on ``like``'s device is done (timing only)."""
    if like.is_cuda:
        torch.cuda.synchronize(like.device)
    return time.perf_counter()
