"""``imatcher bench --compile``: IMatcher compiled whole (``torch.compile(fullgraph=True)``) against eager.

One matcher, one input per (B, M, d); the compiled arm is a deep copy of the same matcher, so both
compute the same function from the same parameters. Forward: eval mode without autograd;
forward + backward: train mode (h2's BatchNorm in batch statistics), the backward of the log-scores'
sum. Times are medians over round-robin rounds and the speed-up is the median of the per-round
ratios eager / compiled (:func:`~imatcher_core.experiments.bench.timing.round_robin_times`); the first
call of the compiled arm (tracing + code generation) is reported apart, as ``compile s``.
``max rel diff`` is the largest difference between the arms of the log-scores (forward) or of the
source features' gradient (forward + backward), relative to the largest magnitude of eager's. The
header names the CPU's vector capability (``torch.backends.cpu.get_cpu_capability()``;
``ATEN_CPU_CAPABILITY=avx2`` caps it, for eager and inductor's generated code alike).

Run by hand; never used in tests for timing.
"""

from __future__ import annotations

import copy
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

from ...matcher import IMatcher, IMatcherConfig
from .timing import round_robin_times, sync_device

__all__ = ["CompileRow", "compile_environment", "format_compile_table", "run_compile_benchmark"]


@dataclass
class CompileRow:
    """One (B, M, d, mode) point: eager and compiled times of IMatcher."""

    batch: int
    points: int
    dim: int
    mode: str  # "forward" (eval, no autograd) or "forward+backward" (train)
    eager_ms: float
    compiled_ms: float
    speedup: float  # eager / compiled, median of the per-round ratios
    compile_s: float  # the compiled arm's first call
    max_rel_diff: float


def compile_environment(device: str) -> str:
    """One line naming the device, the CPU capability, torch and the thread count."""
    line = (
        f"device: {device}, cpu capability: {torch.backends.cpu.get_cpu_capability()}, torch {torch.__version__}, "
        f"threads: {torch.get_num_threads()}"
    )
    if torch.device(device).type == "cuda":
        line += f", gpu: {torch.cuda.get_device_name(torch.device(device))}"
    return line


def _inputs(batch: int, points: int, dim: int, device: torch.device, dtype: torch.dtype) -> list[torch.Tensor]:
    gen = torch.Generator(device="cpu").manual_seed(0)
    shapes = [(batch, points, 3), (batch, points, 3), (batch, points, dim), (batch, points, dim)]
    return [torch.randn(*s, generator=gen, dtype=dtype).to(device) for s in shapes]


def run_compile_benchmark(
    sizes: list[int],
    dims: list[int],
    batches: list[int],
    *,
    k: int = 12,
    repeats: int = 3,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
    modes: tuple[str, ...] = ("forward", "forward+backward"),
    compile_mode: str | None = None,
) -> list[CompileRow]:
    """Time eager against ``torch.compile(matcher, fullgraph=True, mode=compile_mode)`` on each (B, M, d, mode).

    ``compile_mode``: ``torch.compile``'s ``mode`` (``"reduce-overhead"``: CUDA graphs on a GPU).
    The matcher runs with ``validate=False`` in both arms (the compiled one skips value checks anyway).
    """
    dev = torch.device(device)
    rows: list[CompileRow] = []
    for batch in batches:
        for points in sizes:
            for dim in dims:
                src, tgt, fs, ft = _inputs(batch, points, dim, dev, dtype)
                eager = IMatcher(IMatcherConfig(feature_dim=dim, k=k, validate=False)).to(device=dev, dtype=dtype)
                for mode in modes:
                    train = mode != "forward"
                    torch._dynamo.reset()
                    compiled_module = copy.deepcopy(eager).train(train)
                    eager.train(train)
                    compiled = torch.compile(compiled_module, fullgraph=True, mode=compile_mode)
                    rows.append(_time_pair(eager, compiled, (src, tgt, fs, ft), train, repeats, dev,
                                           (batch, points, dim, mode)))  # fmt: skip
    return rows


def _time_pair(
    eager: IMatcher, compiled: Callable, inputs: tuple, train: bool, repeats: int, dev: torch.device, key: tuple
) -> CompileRow:
    src, tgt, fs, ft = inputs
    fs = fs.detach().requires_grad_(train)

    def arm(module: Callable) -> Callable[[], torch.Tensor]:
        return lambda: module(src, tgt, fs, ft).log_scores

    def result(module: Callable) -> torch.Tensor:
        fs.grad = None
        with torch.set_grad_enabled(train):
            out = arm(module)()
            if not train:
                return out.detach()
            out.sum().backward()
            return fs.grad.detach().clone()

    sync_device(dev)
    start = time.perf_counter()
    got = result(compiled)  # tracing + code generation
    sync_device(dev)
    compile_s = time.perf_counter() - start
    want = result(eager).double()
    diff = float((got.double() - want).abs().max() / want.abs().max().clamp_min(1e-30))
    with torch.set_grad_enabled(train):
        times = round_robin_times([arm(eager), arm(compiled)], dev, repeats, backward=train, alternate=True)
    fs.grad = None
    speedup = statistics.median(e / c for e, c in zip(*times, strict=True))  # eager / compiled, per round
    return CompileRow(*key, statistics.median(times[0]), statistics.median(times[1]), speedup, compile_s, diff)


def format_compile_table(rows: list[CompileRow]) -> str:
    """Markdown table: eager and compiled ms, the speed-up, the compile time and the largest difference."""
    lines = [
        "| B | M=N | d | mode | eager ms | compiled ms | speed-up (eager/compiled) | compile s | max rel diff |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.batch} | {r.points} | {r.dim} | {r.mode} | {r.eager_ms:.1f} | {r.compiled_ms:.1f} "
            f"| {r.speedup:.2f} | {r.compile_s:.0f} | {r.max_rel_diff:.1e} |"
        )
    return "\n".join(lines)
