"""Where IMatcher's CPU time goes: torch.profiler self time per operator, summed into categories.

Two workloads (eval mode, ``no_grad``, float32):

* ``matcher``: one IMatcher forward at ``--batch``, ``--points`` (M = N), ``--dim`` (d), k = 12;
* ``dense``: GeoTransformer's dense stage (:func:`imatcher_geotransformer.imatcher_dense_matching`)
  on ``--patches`` patch pairs of ``--points`` points, C = 256, the 3DMatch preset (k = 12) below
  K = 128 and the KITTI one (k = 32) from there, as ``benchmarks/bench_dense_matching.py``.

Categories: GEMMs (``bmm``/``mm``/``addmm``/``baddbmm``/``cdist``'s products are not GEMMs and
count as geometry), normalisation (sums, norms, means, the GroupNorm/BatchNorm affine passes),
pooling (max), gathers (``index_select``, ``gather``, ``embedding_bag``, ``scatter``), copies
(``copy_``, ``cat``, ``clone``, casts), element-wise (add/mul/ReLU/exp/...), selection (top-k,
min/max with indices), geometry (``cdist``, SVD, determinants) and the rest (dispatcher and
view bookkeeping, Python). Self times include the profiler's own overhead per operator call, so
small-op counts weigh a little more than without it; the printed wall time is unprofiled.

    python benchmarks/cpu_speed/profile_breakdown.py matcher --points 256 --dim 256 --threads 1
    python benchmarks/cpu_speed/profile_breakdown.py dense --patches 64 --points 64 --threads 1

The first line also times the Sinkhorn arm the CPU-speed targets compare with (``matcher``: the
100-iteration log-domain OT with its score GEMM, as ``imatcher bench``; ``dense``: the einsum
scores + ``LearnableLogOptimalTransport(100)``, as ``bench_dense_matching.py``), interleaved with
the iMatcher calls, and prints the **GEMM floor**: the iMatcher's profiled GEMM self time over the
Sinkhorn arm's wall time, the ratio that no change outside the GEMMs can go below.
"""

from __future__ import annotations

import argparse
import collections
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from imatcher_core.experiments.bench.matcher import add_environment_arguments, use_allocator
from imatcher_core.matcher import IMatcher, IMatcherConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: the dense stage's inputs
from bench_dense_matching import random_patches

CATEGORIES = {
    "GEMM": ("aten::bmm", "aten::mm", "aten::addmm", "aten::baddbmm"),
    "normalisation": ("aten::sum", "aten::linalg_vector_norm", "aten::mean", "aten::rsqrt", "aten::var_mean"),
    "pooling": ("aten::maximum", "aten::amax", "aten::max_pool1d"),
    "gathers": ("aten::index_select", "aten::gather", "aten::_embedding_bag_forward_only", "aten::_embedding_bag",
                "aten::scatter_add_", "aten::index", "aten::index_put_", "aten::masked_scatter_"),
    "copies": ("aten::copy_", "aten::cat", "aten::clone", "aten::_to_copy", "aten::contiguous", "aten::repeat",
               "aten::repeat_interleave", "aten::stack"),
    "selection": ("aten::topk", "aten::min", "aten::max", "aten::sort", "aten::argmax"),
    "geometry": ("aten::_cdist_forward", "aten::_linalg_svd", "aten::linalg_det", "aten::_linalg_det",
                 "_SpecialProcrustes"),
    "element-wise": ("aten::_add_relu", "aten::add", "aten::add_", "aten::mul", "aten::mul_", "aten::sub",
                     "aten::sub_", "aten::relu", "aten::relu_", "aten::exp", "aten::exp_", "aten::clamp_min",
                     "aten::clamp_min_", "aten::abs", "aten::abs_", "aten::div", "aten::div_", "aten::neg",
                     "aten::masked_fill", "aten::masked_fill_", "aten::where", "aten::pow", "aten::square",
                     "aten::logsumexp", "aten::log_sigmoid_forward", "aten::sigmoid", "aten::log", "aten::log1p",
                     "aten::expm1", "aten::fill_", "aten::isfinite", "aten::eq", "aten::ne", "aten::gt",
                     "aten::lt", "aten::ge", "aten::le", "aten::bitwise_and", "aten::bitwise_not",
                     "aten::logical_and", "aten::logical_not", "aten::all", "aten::any", "aten::addcmul",
                     "aten::lerp", "aten::sign", "aten::zero_", "aten::clamp", "aten::maximum_"),
}


def category(name: str) -> str:
    """The category of a profiler event name (``"other"`` when none lists it)."""
    for cat, names in CATEGORIES.items():
        if name in names:
            return cat
    return "other"


Workload = tuple[Callable[[], object], Callable[[], object]]  # (iMatcher call, Sinkhorn-arm call)


def matcher_workload(args: argparse.Namespace) -> Workload:
    """One IMatcher forward on random clouds of the requested size, and the 100-iteration log-domain
    OT on the same features with its score GEMM (``imatcher bench``'s arm)."""
    from imatcher_core.sinkhorn import log_optimal_transport

    g = torch.Generator().manual_seed(0)
    b, m, d = args.batch, args.points, args.dim
    src, tgt = torch.randn(b, m, 3, generator=g), torch.randn(b, m, 3, generator=g)
    fs, ft = torch.randn(b, m, d, generator=g), torch.randn(b, m, d, generator=g)
    matcher = IMatcher(IMatcherConfig(feature_dim=d, k=12)).eval()
    bin_score = torch.tensor(1.0)
    return (lambda: matcher(src, tgt, fs, ft),
            lambda: log_optimal_transport(fs @ ft.transpose(1, 2) / d**0.5, bin_score, 100))  # fmt: skip


def dense_workload(args: argparse.Namespace) -> Workload:
    """GeoTransformer's dense stage on random patches (the inputs of ``bench_dense_matching.py``), with
    iMatcher and with its own einsum scores / sqrt(C) + ``LearnableLogOptimalTransport(100)``."""
    import math

    from imatcher_geotransformer import imatcher_dense_matching, sinkhorn_dense_matching

    from imatcher_core.sinkhorn import LearnableLogOptimalTransport

    c = 256
    ref, src, ref_f, src_f, ref_m, src_m = random_patches(args.patches, args.points, c)
    cfg = IMatcherConfig.preset("kitti" if args.points >= 128 else "3dmatch", input_dim=c)
    matcher = IMatcher(cfg).eval()
    ot = LearnableLogOptimalTransport(100).eval()

    def sinkhorn() -> object:
        scores = torch.einsum("bnd,bmd->bnm", ref_f, src_f) / math.sqrt(c)
        return sinkhorn_dense_matching(ot, scores, ref_m, src_m)

    return lambda: imatcher_dense_matching(matcher, ref, src, ref_f, src_f, ref_m, src_m), sinkhorn


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workload", choices=["matcher", "dense"])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--points", type=int, default=256)
    parser.add_argument("--dim", type=int, default=256)
    parser.add_argument("--patches", type=int, default=256)
    parser.add_argument("--calls", type=int, default=5, help="profiled calls (and as many unprofiled timed ones)")
    parser.add_argument("--rows", type=int, default=15, help="operators listed after the categories")
    add_environment_arguments(parser)
    args = parser.parse_args(argv)
    torch.set_float32_matmul_precision(args.matmul_precision)
    use_allocator(args.allocator, args.threads)
    fn, ref = (matcher_workload if args.workload == "matcher" else dense_workload)(args)
    with torch.no_grad():
        fn(), ref()
        walls, ref_walls = [], []
        for _ in range(args.calls):  # interleaved: drift on a shared machine hits both arms alike
            for f, out in ((fn, walls), (ref, ref_walls)):
                start = time.perf_counter()
                f()
                out.append((time.perf_counter() - start) * 1e3)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(args.calls):
                fn()
    events = [e for e in prof.key_averages() if e.self_cpu_time_total > 0]
    total = sum(e.self_cpu_time_total for e in events)
    by_cat: dict[str, float] = collections.defaultdict(float)
    calls: dict[str, int] = collections.defaultdict(int)
    for e in events:
        by_cat[category(e.key)] += e.self_cpu_time_total
        calls[category(e.key)] += e.count
    print(f"{args.workload}: wall {statistics.median(walls):.1f} ms per call (median of {args.calls}, unprofiled), "
          f"threads {torch.get_num_threads()}, profiled self time {total / 1e3 / args.calls:.1f} ms per call, "
          f"{sum(e.count for e in events) // args.calls} operator calls per call")
    gemm = by_cat.get("GEMM", 0.0) / 1e3 / args.calls
    ref_ms = statistics.median(ref_walls)
    print(f"Sinkhorn arm: wall {ref_ms:.1f} ms per call (median, interleaved); iMatcher / Sinkhorn "
          f"{statistics.median(walls) / ref_ms:.2f}x; GEMM floor (iMatcher GEMM self time / Sinkhorn wall) "
          f"{gemm / ref_ms:.2f}x")
    print("| category | ms per call | share | operator calls per call |")
    print("|---|---:|---:|---:|")
    for cat, t in sorted(by_cat.items(), key=lambda kv: -kv[1]):
        print(f"| {cat} | {t / 1e3 / args.calls:.2f} | {100 * t / total:.1f}% | {calls[cat] // args.calls} |")
    print()
    print("| operator | ms per call | share | calls per call |")
    print("|---|---:|---:|---:|")
    for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[: args.rows]:
        print(f"| {e.key} | {e.self_cpu_time_total / 1e3 / args.calls:.2f} | "
              f"{100 * e.self_cpu_time_total / total:.1f}% | {e.count // args.calls} |")


if __name__ == "__main__":
    main()
