"""Benchmark GeoTransformer's dense (fine) matching stage: iMatcher vs. the 100-iteration Sinkhorn.

Both arms take the same ``P`` patch pairs of ``K`` points with ``C``-dim features and return the
``(P, K+1, K+1)`` log layout GeoTransformer's ``LocalGlobalRegistration`` / ``FineMatchingLoss``
consume: the Sinkhorn arm is the einsum scores + ``LearnableLogOptimalTransport(100)``, the
iMatcher arm :func:`imatcher_geotransformer.imatcher_dense_matching` (chunked). Inference mode
(``eval()``, ``no_grad``). The two arms are timed round-robin as in ``imatcher bench`` (each timed
call after an untimed call of the same arm); the time ratio is the median of the per-round ratios.
Peak memory: ``torch.cuda.max_memory_allocated`` on CUDA; on CPU the high-water mark of the tensors
the call allocates (``imatcher_core.experiments.bench.matcher.PeakMemory``).

Example::

    python benchmarks/bench_dense_matching.py --repeats 5 --threads 1
    python benchmarks/bench_dense_matching.py --device cuda --patches 256 --points 64 128
    python benchmarks/bench_dense_matching.py --matmul-precision medium   # bfloat16 GEMMs (AMX CPUs)
"""

from __future__ import annotations

import argparse
import functools
import math
import statistics
from collections.abc import Callable

import torch
from imatcher_geotransformer import DEFAULT_MAX_CHUNK_ELEMENTS, imatcher_dense_matching, sinkhorn_dense_matching

from imatcher_core.experiments.bench.matcher import PeakMemory, add_environment_arguments, use_allocator
from imatcher_core.experiments.bench.timing import paired_ratios, round_robin_times
from imatcher_core.matcher import IMatcher, IMatcherConfig
from imatcher_core.sinkhorn import LearnableLogOptimalTransport


def _peak_mib(fn: Callable[[], torch.Tensor], device: torch.device) -> float:
    """Peak memory (MiB) of one call of ``fn``: the CUDA allocator's on CUDA, the tensors' high-water mark on CPU."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        base = torch.cuda.memory_allocated(device)
        fn()
        torch.cuda.synchronize(device)
        return (torch.cuda.max_memory_allocated(device) - base) / 2**20
    with PeakMemory() as tracker:  # tensor high-water mark, outside the timed calls
        fn()
    return tracker.peak / 2**20


def random_patches(p: int, k: int, c: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """P random patch pairs of K points with C-dim features, 10 % padded slots (slot 0 always real), on the CPU:
    ``ref, src (P, K, 3)``, ``ref_f, src_f (P, K, C)``, ``ref_m, src_m (P, K)`` bool."""
    g = torch.Generator().manual_seed(seed)
    ref, src = torch.randn(p, k, 3, generator=g), torch.randn(p, k, 3, generator=g)
    ref_f, src_f = torch.randn(p, k, c, generator=g), torch.randn(p, k, c, generator=g)
    ref_m, src_m = torch.rand(p, k, generator=g) > 0.1, torch.rand(p, k, generator=g) > 0.1
    ref_m[:, 0] = src_m[:, 0] = True
    return ref, src, ref_f, src_f, ref_m, src_m


@torch.no_grad()
def _sinkhorn_arm(ot: torch.nn.Module, ref_f: torch.Tensor, src_f: torch.Tensor, ref_m: torch.Tensor,
                  src_m: torch.Tensor, max_chunk_elements: int) -> torch.Tensor:
    """GeoTransformer's stage: ``einsum / sqrt(C)`` then the 100-iteration learnable Sinkhorn."""
    scores = torch.einsum("bnd,bmd->bnm", ref_f, src_f) / math.sqrt(ref_f.shape[-1])
    return sinkhorn_dense_matching(ot, scores, ref_m, src_m, max_chunk_elements=max_chunk_elements)


@torch.no_grad()
def _imatcher_arm(matcher: IMatcher, inputs: tuple[torch.Tensor, ...], max_chunk_elements: int) -> torch.Tensor:
    """iMatcher over all patch pairs, chunked, in the same (P, K+1, K+1) layout."""
    return imatcher_dense_matching(matcher, *inputs, max_chunk_elements=max_chunk_elements)


def run(patches: int, points: list[int], channels: int, repeats: int, warmup: int, device: torch.device,
        max_chunk_elements: int, seed: int = 0) -> list[dict[str, float]]:
    """Time both arms for every ``K`` in ``points``; returns one row per ``K``."""
    rows = []
    for k_pts in points:
        ref, src, ref_f, src_f, ref_m, src_m = (t.to(device) for t in random_patches(patches, k_pts, channels, seed))
        cfg = IMatcherConfig.preset("kitti" if k_pts >= 128 else "3dmatch", input_dim=channels)
        matcher = IMatcher(cfg).to(device).eval()
        ot = LearnableLogOptimalTransport(100).to(device)

        sinkhorn_arm = functools.partial(_sinkhorn_arm, ot, ref_f, src_f, ref_m, src_m, max_chunk_elements)
        imatcher_arm = functools.partial(_imatcher_arm, matcher, (ref, src, ref_f, src_f, ref_m, src_m),
                                         max_chunk_elements)
        for _ in range(warmup - 1):
            sinkhorn_arm(), imatcher_arm()
        times = round_robin_times([imatcher_arm, sinkhorn_arm], device, repeats, backward=False)
        t_i, t_s = (statistics.median(t) / 1e3 for t in times)
        rows.append({"K": k_pts, "k": cfg.k, "sinkhorn_s": t_s, "imatcher_s": t_i,
                     "ratio": paired_ratios(times)[1], "sinkhorn_mib": _peak_mib(sinkhorn_arm, device),
                     "imatcher_mib": _peak_mib(imatcher_arm, device)})
    return rows


def format_table(rows: list[dict[str, float]], patches: int, channels: int, device: torch.device) -> str:
    """A plain-text table with the iMatcher / Sinkhorn ratios."""
    head = (f"dense matching, P={patches}, C={channels}, device={device} "
            f"(torch {torch.__version__}, {torch.get_num_threads()} threads)\n")
    cols = ("K", "iM k", "Sinkhorn100 ms", "iMatcher ms", "time ratio", "Sinkhorn MiB", "iMatcher MiB", "mem ratio")
    lines = [head + " | ".join(f"{c:>14}" for c in cols)]
    for r in rows:
        mem_ratio = r["imatcher_mib"] / r["sinkhorn_mib"] if r["sinkhorn_mib"] > 0 else float("nan")
        vals = (f"{r['K']:d}", f"{r['k']:d}", f"{1e3 * r['sinkhorn_s']:.1f}", f"{1e3 * r['imatcher_s']:.1f}",
                f"{r['ratio']:.2f}x", f"{r['sinkhorn_mib']:.1f}", f"{r['imatcher_mib']:.1f}",
                f"{mem_ratio:.2f}x")
        lines.append(" | ".join(f"{v:>14}" for v in vals))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--patches", type=int, default=256)
    parser.add_argument("--points", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--channels", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1, help="untimed calls of each arm before the rounds (>= 1)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--max-chunk-elements", type=int, default=DEFAULT_MAX_CHUNK_ELEMENTS)
    add_environment_arguments(parser)
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    torch.set_float32_matmul_precision(args.matmul_precision)
    allocator = use_allocator(args.allocator, args.threads)
    rows = run(args.patches, args.points, args.channels, args.repeats, args.warmup, device, args.max_chunk_elements)
    print(f"float32 matmul precision: {args.matmul_precision}, allocator: {allocator}")
    print(format_table(rows, args.patches, args.channels, device))


if __name__ == "__main__":
    main()
