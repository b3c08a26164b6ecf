"""Round-robin wall-clock timing shared by the benchmarks (``imatcher bench``, ``--compile``, the scripts)."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch

__all__ = ["call_once", "paired_ratios", "round_robin_times", "sync_device"]


def sync_device(device: torch.device) -> None:
    """Wait for the work queued on ``device`` (CUDA; a no-op on the CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def call_once(fn: Callable[[], torch.Tensor], backward: bool) -> None:
    """Call ``fn`` once; with ``backward``, back-propagate the sum of its output."""
    out = fn()
    if backward:
        out.sum().backward()


def round_robin_times(
    fns: list[Callable[[], torch.Tensor]], device: torch.device, repeats: int, backward: bool, alternate: bool = False
) -> list[list[float]]:
    """Wall times (ms), ``repeats`` per function, timed in turn: round r of every method runs before round r + 1.

    Interleaving puts every method under the same machine state (clock drift, other load), so the
    ratios of one run are fair even when absolute times drift between runs. Each timed call comes
    right after an untimed call of the same function, as in a training or inference loop, so the
    memory allocator holds that method's own working set rather than the previous method's.
    ``alternate``: every other round runs the methods in reverse order, so that no method always
    follows the same other one. Every function runs ``1 + 2 * repeats`` times in all.
    """
    for fn in fns:  # lazy initialisation
        call_once(fn, backward)
    times: list[list[float]] = [[] for _ in fns]
    for r in range(repeats):
        order = list(zip(fns, times))
        for fn, acc in order[::-1] if alternate and r % 2 else order:
            call_once(fn, backward)
            sync_device(device)
            start = time.perf_counter()
            call_once(fn, backward)
            sync_device(device)
            acc.append((time.perf_counter() - start) * 1e3)
    return times


def paired_ratios(times: list[list[float]]) -> list[float]:
    """``times[0]`` (IMatcher) over each method's times: the median over rounds of the per-round ratio.

    Calls of one round run seconds apart at most, so a ratio taken within a round cancels the slow
    drift of a shared machine that a ratio of two medians would keep.
    """
    return [statistics.median(a / b for a, b in zip(times[0], t)) for t in times]
