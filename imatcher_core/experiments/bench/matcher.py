"""``imatcher bench``: time and peak memory of IMatcher against the three Sinkhorn layers.

Every method gets the same inputs in one run: points ``(B, M, 3)`` and features ``(B, M, d)``
for both clouds. The Sinkhorn side includes its score computation ``<f_i, f_j> / sqrt(d)`` so
that both sides go from features to a score matrix. Times are medians over repeats, taken
round-robin (repeat r of every method before repeat r + 1, each timed call after an untimed one of
the same method) so that drift hits all alike; the ratios are medians of the per-round ratios, which
cancel drift better than a ratio of medians on a shared machine; peak memory
is the high-water mark of tensors allocated by the call (tracked on every device, CPU included,
by a dispatch mode; on CUDA the allocator's own peak is reported when larger).

Memory allocator: on Linux, glibc's ``malloc`` hands every freed multi-MB block back to the kernel
(it trims the heap top and unmaps large blocks), and the next allocation page-faults it back in.
Both sides of the comparison allocate such temporaries (a 768 x 768 score matrix is 2.4 MB), so in
one process a method's time depends on what ran before it: a 100-iteration Sinkhorn took 75 ms after
an IMatcher call and 325 ms on its own, from 228,000 page faults per call. ``imatcher bench``
therefore sets glibc to keep freed memory for reuse in its own process (``--allocator retain``,
the default: :func:`retain_freed_memory`), which is what the jemalloc/tcmalloc allocators that
PyTorch's CPU performance guide recommends do; ``--allocator system`` measures glibc's defaults.

Run by hand; it prints a table and optionally writes it as CSV/JSON lines. Never used in tests
for timing.
"""

from __future__ import annotations

import argparse
import ctypes
import itertools
import json
import math
import platform
import statistics
import weakref
from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

from ...matcher import IMatcher, IMatcherConfig
from ...sinkhorn import LearnableLogOptimalTransport, log_optimal_transport, rpm_sinkhorn
from ..argtypes import int_at_least, int_list_at_least
from .timing import call_once, paired_ratios, round_robin_times

__all__ = [
    "BenchRow",
    "PeakMemory",
    "add_arguments",
    "add_environment_arguments",
    "format_table",
    "plot_rows",
    "retain_freed_memory",
    "run",
    "run_benchmark",
    "use_allocator",
]

# glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


def retain_freed_memory() -> bool:
    """Make glibc keep freed memory in the process for reuse (no heap trimming, no ``mmap`` blocks).

    Process-wide and for the rest of the process's life: call it only in a process of your own
    (``imatcher bench`` does). Equivalent to starting the process with ``MALLOC_TRIM_THRESHOLD_=-1
    MALLOC_MMAP_MAX_=0``. Returns False, changing nothing, where the C library is not glibc.
    """
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # pragma: no cover - glibc always has mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_TRIM_THRESHOLD, -1)) and bool(mallopt(_M_MMAP_MAX, 0))


class PeakMemory(TorchDispatchMode):
    """High-water mark of the bytes held by tensors created inside the ``with`` block.

    Storages are counted once however many views share them and released when their last tensor
    dies; tensors that existed before the block (inputs, parameters) are not counted.
    """

    def __init__(self) -> None:
        super().__init__()
        self.live = 0
        self.peak = 0
        self._refs: dict[tuple[int, str], int] = {}

    def _release(self, key: tuple[int, str], nbytes: int) -> None:
        count = self._refs.get(key, 0) - 1
        if count <= 0:
            self._refs.pop(key, None)
            self.live -= nbytes
        else:
            self._refs[key] = count

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[override]
        out = func(*args, **(kwargs or {}))
        for t in tree_leaves(out):
            if isinstance(t, torch.Tensor) and t.device.type != "meta":
                storage = t.untyped_storage()
                key = (storage.data_ptr(), str(t.device))
                if key in self._refs:
                    self._refs[key] += 1
                else:
                    self._refs[key] = 1
                    self.live += storage.nbytes()
                    self.peak = max(self.peak, self.live)
                weakref.finalize(t, self._release, key, storage.nbytes())
        return out


@dataclass
class BenchRow:
    """One measured (method, B, M, d) point of the benchmark."""

    batch: int
    points: int
    dim: int
    method: str
    iters: int | None
    forward_ms: float
    forward_backward_ms: float
    forward_peak_mb: float
    forward_backward_peak_mb: float
    forward_ratio: float = float("nan")  # IMatcher / this method, median of the per-round ratios
    forward_backward_ratio: float = float("nan")


def _peak_mb(fn: Callable[[], torch.Tensor], device: torch.device, backward: bool) -> float:
    """Peak memory (MB) of tensors allocated by one call of ``fn`` (+ backward of its sum)."""
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
    with PeakMemory() as tracker:
        call_once(fn, backward)
    peak = tracker.peak
    if device.type == "cuda":
        peak = max(peak, torch.cuda.max_memory_allocated(device) - base)
    return peak / 2**20


_Case = tuple[str, int | None, Callable[[bool], Callable[[], torch.Tensor]]]  # name, iterations, make(train)


#: The Sinkhorn layers ``imatcher bench`` times against IMatcher (``--methods`` picks among them).
SINKHORN_METHODS = ("rpm_sinkhorn", "log_optimal_transport", "LearnableLogOptimalTransport")


def _cases(
    batch: int, points: int, dim: int, iters_list: list[int], k: int, device: torch.device, dtype: torch.dtype,
    methods: tuple[str, ...] = SINKHORN_METHODS,
) -> tuple[list[_Case], list[torch.Tensor]]:
    """IMatcher and the ``methods`` on one shared input, and the two feature tensors the backward differentiates."""
    gen = torch.Generator(device="cpu").manual_seed(0)
    src = torch.randn(batch, points, 3, generator=gen, dtype=dtype).to(device)
    tgt = torch.randn(batch, points, 3, generator=gen, dtype=dtype).to(device)
    fs = torch.randn(batch, points, dim, generator=gen, dtype=dtype).to(device)
    ft = torch.randn(batch, points, dim, generator=gen, dtype=dtype).to(device)
    matcher = IMatcher(IMatcherConfig(feature_dim=dim, k=k)).to(device=device, dtype=dtype)
    bin_score = torch.nn.Parameter(torch.tensor(1.0, dtype=dtype, device=device))
    cases: list[_Case] = []

    def imatcher(train: bool) -> Callable[[], torch.Tensor]:
        return lambda: matcher.train(train)(src, tgt, fs, ft).log_scores

    cases.append(("IMatcher", None, imatcher))

    def scores() -> torch.Tensor:
        return fs @ ft.transpose(1, 2) / dim**0.5

    for iters in iters_list:
        geo = LearnableLogOptimalTransport(iters).to(device=device, dtype=dtype)
        cases.append(("rpm_sinkhorn", iters, lambda _t, n=iters: (lambda: rpm_sinkhorn(scores(), n_iters=n))))
        cases.append(
            ("log_optimal_transport", iters,
             lambda _t, n=iters: (lambda: log_optimal_transport(scores(), bin_score, n)))
        )  # fmt: skip
        cases.append(("LearnableLogOptimalTransport", iters, lambda _t, g=geo: (lambda: g(scores()))))
    return [c for c in cases if c[0] == "IMatcher" or c[0] in methods], [fs, ft]


def run_benchmark(
    sizes: list[int],
    dims: list[int],
    batches: list[int],
    iters_list: list[int],
    *,
    k: int = 12,
    repeats: int = 3,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
    progress: bool = True,
    matmul_precision: str = "highest",
    methods: tuple[str, ...] = SINKHORN_METHODS,
) -> list[BenchRow]:
    """Run the grid and return one :class:`BenchRow` per (B, M, d, method, iterations).

    ``methods``: the Sinkhorn layers to time against IMatcher (a subset of :data:`SINKHORN_METHODS`).

    ``matmul_precision`` is applied with ``torch.set_float32_matmul_precision`` for the run (and
    restored after): ``"medium"`` lets float32 GEMMs use bfloat16 on CPUs with AMX/AVX512-BF16 and
    TF32 on CUDA, ``"high"`` TF32 on CUDA only. iMatcher's geometry stays exact either way
    (:mod:`imatcher_core.precision`); the Sinkhorn layers have no GEMM besides their score matrix.
    """
    def grid() -> list[BenchRow]:
        return _run_grid(sizes, dims, batches, iters_list, k, repeats, torch.device(device), dtype, progress, methods)

    try:
        previous = torch.get_float32_matmul_precision()
    except RuntimeError:  # per-backend flags set with the new API: keep them unless told otherwise
        if matmul_precision == "highest":
            return grid()
        raise
    torch.set_float32_matmul_precision(matmul_precision)
    try:
        return grid()
    finally:
        torch.set_float32_matmul_precision(previous)


def _run_grid(
    sizes: list[int],
    dims: list[int],
    batches: list[int],
    iters_list: list[int],
    k: int,
    repeats: int,
    dev: torch.device,
    dtype: torch.dtype,
    progress: bool,
    methods: tuple[str, ...],
) -> list[BenchRow]:
    unknown = sorted(set(methods) - set(SINKHORN_METHODS))
    if unknown:
        raise ValueError(f"unknown methods {unknown}; valid: {list(SINKHORN_METHODS)}")
    rows: list[BenchRow] = []
    grid = list(itertools.product(batches, sizes, dims))
    try:
        from tqdm import tqdm

        iterator = tqdm(grid, desc="bench", disable=not progress)
    except ImportError:  # pragma: no cover - tqdm is a dependency
        iterator = grid
    for batch, points, dim in iterator:
        cases, feats = _cases(batch, points, dim, iters_list, k, dev, dtype, methods)
        with torch.no_grad():
            forward_fns = [make(False) for _, _, make in cases]
            fwd = round_robin_times(forward_fns, dev, repeats, backward=False)
            fwd_mb = [_peak_mb(fn, dev, backward=False) for fn in forward_fns]
        for f in feats:
            f.requires_grad_(True)
        train_fns = [make(True) for _, _, make in cases]
        fb = round_robin_times(train_fns, dev, repeats, backward=True)
        fb_mb = [_peak_mb(fn, dev, backward=True) for fn in train_fns]
        for f in feats:
            f.requires_grad_(False)
            f.grad = None
        fwd_ratio, fb_ratio = paired_ratios(fwd), paired_ratios(fb)
        for i, (name, iters, _) in enumerate(cases):
            rows.append(
                BenchRow(
                    batch, points, dim, name, iters, statistics.median(fwd[i]), statistics.median(fb[i]),
                    fwd_mb[i], fb_mb[i], fwd_ratio[i], fb_ratio[i],
                )
            )  # fmt: skip
    return rows


def format_table(rows: list[BenchRow]) -> str:
    """Markdown table with the ratio IMatcher / method for forward and forward+backward time.

    Times are medians over rounds; ratios are medians of the per-round ratios
    (:func:`~.timing.paired_ratios`), or the ratio of the medians for rows that carry none.
    """
    ref = {(r.batch, r.points, r.dim): r for r in rows if r.method == "IMatcher"}

    def ratio(paired: float, imatcher_ms: float, method_ms: float) -> float:
        return imatcher_ms / method_ms if math.isnan(paired) else paired  # NaN: the row has no paired ratio

    lines = [
        "| B | M=N | d | method | iters | fwd ms | fwd+bwd ms | fwd peak MB | fwd+bwd peak MB "
        "| IMatcher/this fwd | IMatcher/this fwd+bwd |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        base = ref[(r.batch, r.points, r.dim)]
        lines.append(
            f"| {r.batch} | {r.points} | {r.dim} | {r.method} | {r.iters if r.iters is not None else '-'} "
            f"| {r.forward_ms:.1f} | {r.forward_backward_ms:.1f} | {r.forward_peak_mb:.1f} "
            f"| {r.forward_backward_peak_mb:.1f} | {ratio(r.forward_ratio, base.forward_ms, r.forward_ms):.2f} "
            f"| {ratio(r.forward_backward_ratio, base.forward_backward_ms, r.forward_backward_ms):.2f} |"
        )
    return "\n".join(lines)


def _label(row: BenchRow) -> str:
    """``"IMatcher"`` or ``"<method> (<iters> it.)"``."""
    return row.method if row.iters is None else f"{row.method} ({row.iters} it.)"


def _curves(rows: list[BenchRow], field: str) -> dict[tuple[int, int], dict[str, list[tuple[int, float]]]]:
    """Rows grouped for plotting: ``{(B, d): {label: [(M, value), ...] sorted by M}}``.

    ``label`` is :func:`_label`'s; ``field`` is a :class:`BenchRow` time field (``"forward_ms"`` or
    ``"forward_backward_ms"``).
    """
    curves: dict[tuple[int, int], dict[str, list[tuple[int, float]]]] = {}
    for r in rows:
        curves.setdefault((r.batch, r.dim), {}).setdefault(_label(r), []).append((r.points, getattr(r, field)))
    for panel in curves.values():
        for points in panel.values():
            points.sort()
    return curves


def _minor_tick_label(value: float, _position: int) -> str:
    """Label the 2, 3 and 5 of each decade on a log axis (plain numbers), leave the rest blank."""
    if value <= 0:
        return ""
    leading = round(value / 10 ** math.floor(math.log10(value)))
    return f"{value:g}" if leading in (2, 3, 5) else ""


def plot_rows(rows: list[BenchRow], path: str) -> str:
    """Time against M = N (log-log), one panel per (B, d), forward on top and forward+backward below.

    IMatcher is the thick black line; each Sinkhorn layer has its own colour, its iteration counts
    their own line styles. Written with matplotlib's Agg canvas (headless); returns ``path``.
    """
    from ..results.plots import new_figure

    fields = [("forward_ms", "forward"), ("forward_backward_ms", "forward + backward")]
    panels = sorted({(r.batch, r.dim) for r in rows})
    fig = new_figure(3.6 * len(panels) + 2.4, 6.4, layout="constrained")
    axes = fig.subplots(2, len(panels), squeeze=False, sharex=True)
    colours = {"rpm_sinkhorn": "tab:blue", "log_optimal_transport": "tab:orange",
               "LearnableLogOptimalTransport": "tab:green"}  # fmt: skip
    iters = sorted({r.iters for r in rows if r.iters is not None})
    styles = dict(zip(iters, itertools.cycle(["dotted", "dashed", "solid", "dashdot"])))
    by_label = {_label(r): r for r in rows}
    for row_axes, (field, title) in zip(axes, fields):
        curves = _curves(rows, field)
        for ax, key in zip(row_axes, panels):
            for label, points in curves[key].items():
                r = by_label[label]
                xs, ys = zip(*points)
                if r.iters is None:
                    ax.plot(xs, ys, color="black", linewidth=2.5, marker="o", label=label)
                else:
                    ax.plot(xs, ys, color=colours.get(r.method, "tab:gray"), linestyle=styles[r.iters],
                            marker=".", label=label)  # fmt: skip
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.yaxis.set_major_formatter("{x:g}")  # plain numbers, not 10^0
            ax.yaxis.set_minor_formatter(_minor_tick_label)
            sizes = sorted({p for points in curves[key].values() for p, _ in points})
            ax.set_xticks(sizes, [str(p) for p in sizes])
            ax.xaxis.set_minor_formatter("")
            ax.set_title(f"{title}, B={key[0]}, d={key[1]}", fontsize=9)
            ax.grid(True, which="both", alpha=0.3)
            ax.set_ylabel("ms (median)")
    for ax in axes[-1]:
        ax.set_xlabel("points per cloud (M = N)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside right upper", fontsize=8)
    from ..results.plots import save_figure

    return save_figure(fig, path, dpi=120)


def add_environment_arguments(parser: argparse.ArgumentParser) -> None:
    """``--matmul-precision``, ``--allocator`` and ``--threads``: the options of every benchmark script's process."""
    parser.add_argument(
        "--threads", type=int_at_least(1), default=None,
        help="torch intra-op threads (default: torch's); 1 on a machine shared with other jobs",
    )
    parser.add_argument(
        "--matmul-precision", choices=["highest", "high", "medium"], default="highest",
        help="torch.set_float32_matmul_precision for the run ('medium': bfloat16 GEMMs on AMX CPUs)",
    )
    parser.add_argument(
        "--allocator", choices=["retain", "system"], default="retain",
        help="'retain': glibc keeps freed memory for reuse in this process (no page-fault churn, as with "
        "jemalloc/tcmalloc); 'system': glibc's defaults",
    )


def use_allocator(choice: str, threads: int | None = None) -> str:
    """Apply an ``--allocator`` choice (and ``--threads``, when given) to this process; returns the allocator applied.

    The returned string is for the printed header.
    """
    if threads is not None:
        torch.set_num_threads(threads)
    if choice == "retain" and not retain_freed_memory():
        return "system (retain needs glibc)"
    return choice


def _method_list(text: str) -> tuple[str, ...]:
    """``--methods``: comma-separated names of :data:`SINKHORN_METHODS`."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = sorted(set(names) - set(SINKHORN_METHODS))
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"unknown methods {unknown or text!r}; valid: {','.join(SINKHORN_METHODS)}")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``imatcher bench``."""
    parser.add_argument("--sizes", type=int_list_at_least(1), default=[256, 768, 2048],
                        help="M=N values (comma-separated)")
    parser.add_argument("--dims", type=int_list_at_least(1), default=[96, 256], help="feature widths d")
    parser.add_argument("--batches", type=int_list_at_least(1), default=[1, 8], help="batch sizes B")
    parser.add_argument("--iters", type=int_list_at_least(1), default=[5, 50, 100], help="Sinkhorn iterations")
    parser.add_argument("--k", type=int_at_least(1), default=12, help="IMatcher graph neighbours")
    parser.add_argument("--repeats", type=int_at_least(1), default=3, help="timed repeats per case (median reported)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    add_environment_arguments(parser)
    parser.add_argument("--methods", type=_method_list, default=SINKHORN_METHODS,
                        help=f"Sinkhorn layers to time, comma-separated (default: all of {','.join(SINKHORN_METHODS)})")
    parser.add_argument("--quick", action="store_true", help="only B=1, d=256, M=N in {256, 768}")
    parser.add_argument("--jsonl", default=None, help="also write the rows as JSON lines to this file")
    parser.add_argument("--plot", default=None, help="also draw time against M per (B, d) to this image (PNG)")
    parser.add_argument("--compile", action="store_true",
                        help="time IMatcher under torch.compile(fullgraph=True) against eager instead "
                        "(imatcher_core.experiments.bench.compiled; --modes, --compile-mode)")
    parser.add_argument("--modes", type=lambda t: tuple(t.split(",")), default=("forward", "forward+backward"),
                        help="with --compile: forward, forward+backward (comma-separated)")
    parser.add_argument("--compile-mode", default=None,
                        help="with --compile: torch.compile's mode ('reduce-overhead': CUDA graphs on a GPU)")


def run(args: argparse.Namespace) -> int:
    """Run ``imatcher bench`` with parsed arguments; returns the exit status."""
    if args.quick:
        args.sizes, args.dims, args.batches = [256, 768], [256], [1]
    allocator = use_allocator(args.allocator, args.threads)
    if getattr(args, "compile", False):
        from .compiled import compile_environment, format_compile_table, run_compile_benchmark

        compiled_rows = run_compile_benchmark(
            args.sizes, args.dims, args.batches, k=args.k, repeats=args.repeats, device=args.device,
            dtype=getattr(torch, args.dtype), modes=args.modes, compile_mode=args.compile_mode,
        )  # fmt: skip
        print(f"{compile_environment(args.device)}, dtype: {args.dtype}, k={args.k}, allocator: {allocator}")
        print(format_compile_table(compiled_rows))
        return 0
    rows = run_benchmark(
        args.sizes, args.dims, args.batches, args.iters, k=args.k, repeats=args.repeats,
        device=args.device, dtype=getattr(torch, args.dtype), matmul_precision=args.matmul_precision,
        methods=args.methods,
    )
    print(
        f"device: {args.device}, dtype: {args.dtype}, float32 matmul precision: {args.matmul_precision}, "
        f"threads: {torch.get_num_threads()}, k={args.k}, allocator: {allocator}"
    )
    print(format_table(rows))
    if args.jsonl:
        from ..io.atomic import atomic_write_text

        atomic_write_text(args.jsonl, "".join(json.dumps(asdict(r)) + "\n" for r in rows))
    if args.plot:
        print(f"plot: {plot_rows(rows, args.plot)}")
    return 0
