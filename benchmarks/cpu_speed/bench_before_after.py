"""One matcher change timed before and after, in one process, against the 100-iteration Sinkhorn arm.

"Before" is ``imatcher_core`` at a git commit, extracted with ``git archive`` into a scratch folder
and imported under another name (``imatcher_before``: the package's own imports are relative);
"after" is the working tree. Both arms get the same weights and inputs; the script first reports
whether their outputs are bit-identical (else the largest difference relative to each array's
scale), then times the three arms round-robin (``imatcher bench``'s ``round_robin_times``: each
timed call after an untimed call of the same arm, here with the order reversed every other round)
and prints medians of the per-round ratios.

Workloads:

* ``dense``: GeoTransformer's dense stage (:func:`imatcher_geotransformer.imatcher_dense_matching`,
  chunked) on P random patch pairs of K points, C = 256, 10 % padded slots, the ``3dmatch`` preset
  (``kitti`` at K >= 128); Sinkhorn arm: the einsum scores / sqrt(C) + ``LearnableLogOptimalTransport(100)``.
* ``matcher``: one ``IMatcher`` forward (B, M, N, d, k = 12); Sinkhorn arm: the score GEMM + the
  100-iteration log-domain OT, as ``imatcher bench``.

``--backward``: training steps instead, both matchers in train mode, each call a forward and the
backward of a fixed random projection of its first output (gradients for the features and the
weights); the output check then compares the feature gradients too.

    python benchmarks/cpu_speed/bench_before_after.py --before 632242b dense --patches 256 --points 64 --rounds 4
    python benchmarks/cpu_speed/bench_before_after.py --before 632242b matcher --batch 8 --points 256 --dim 256
"""

from __future__ import annotations

import argparse
import importlib
import math
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import torch
from profile_breakdown import random_patches

from imatcher_core.experiments.bench.matcher import add_environment_arguments, use_allocator
from imatcher_core.experiments.bench.timing import round_robin_times
from imatcher_core.matcher import IMatcher, IMatcherConfig

ROOT = Path(__file__).resolve().parents[2]
BEFORE = "imatcher_before"


def import_before(commit: str, scratch: Path):
    """``imatcher_core`` as of ``commit``, imported as :data:`BEFORE` from ``scratch``."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", commit, "imatcher_core"], check=True,
                             capture_output=True).stdout  # fmt: skip
    subprocess.run(["tar", "-x", "-C", str(scratch)], input=archive, check=True)
    (scratch / "imatcher_core").rename(scratch / BEFORE)
    sys.path.insert(0, str(scratch))
    return importlib.import_module(BEFORE)


def tensors(obj: object) -> list[torch.Tensor]:
    """Every tensor in a (nested) output, in a fixed order."""
    if isinstance(obj, torch.Tensor):
        return [obj]
    if isinstance(obj, (tuple, list)):
        return [t for x in obj for t in tensors(x)]
    if isinstance(obj, dict):
        return [t for x in obj.values() for t in tensors(x)]
    if hasattr(obj, "__dict__"):
        return [t for x in vars(obj).values() for t in tensors(x)]
    return []


def dense_arms(args: argparse.Namespace, before) -> dict[str, Callable[[], object]]:
    from imatcher_geotransformer import imatcher_dense_matching, sinkhorn_dense_matching

    from imatcher_core.sinkhorn import LearnableLogOptimalTransport

    c = 256
    ref, src, ref_f, src_f, ref_m, src_m = random_patches(args.patches, args.points, c)
    ref_f.requires_grad_(args.backward)
    preset = "kitti" if args.points >= 128 else "3dmatch"
    after = IMatcher(IMatcherConfig.preset(preset, input_dim=c)).train(args.backward)
    old = before.IMatcher(before.IMatcherConfig.preset(preset, input_dim=c)).train(args.backward)
    old.load_state_dict(after.state_dict())
    ot = LearnableLogOptimalTransport(100).train(args.backward)

    def sinkhorn() -> object:
        return sinkhorn_dense_matching(ot, torch.einsum("bnd,bmd->bnm", ref_f, src_f) / math.sqrt(c), ref_m, src_m)

    arms = {"after": lambda: imatcher_dense_matching(after, ref, src, ref_f, src_f, ref_m, src_m),
            "before": lambda: imatcher_dense_matching(old, ref, src, ref_f, src_f, ref_m, src_m),
            "sinkhorn": sinkhorn}  # fmt: skip
    return {name: training_step(fn, ref_f) for name, fn in arms.items()} if args.backward else arms


def matcher_arms(args: argparse.Namespace, before) -> dict[str, Callable[[], object]]:
    from imatcher_core.sinkhorn import log_optimal_transport

    g = torch.Generator().manual_seed(0)
    b, m, n, d = args.batch, args.points, args.target_points or args.points, args.dim
    xs, xt = torch.randn(b, m, 3, generator=g), torch.randn(b, n, 3, generator=g)
    fs, ft = torch.randn(b, m, d, generator=g).requires_grad_(args.backward), torch.randn(b, n, d, generator=g)
    after = IMatcher(IMatcherConfig(feature_dim=d, k=12)).train(args.backward)
    old = before.IMatcher(before.IMatcherConfig(feature_dim=d, k=12)).train(args.backward)
    old.load_state_dict(after.state_dict())
    bin_score = torch.tensor(1.0, requires_grad=args.backward)
    arms = {"after": lambda: after(xs, xt, fs, ft).scores, "before": lambda: old(xs, xt, fs, ft).scores,
            "sinkhorn": lambda: log_optimal_transport(fs @ ft.transpose(1, 2) / d**0.5, bin_score, 100)}  # fmt: skip
    if not args.backward:
        arms["after"], arms["before"] = (lambda: after(xs, xt, fs, ft)), (lambda: old(xs, xt, fs, ft))
        return arms
    return {name: training_step(fn, fs) for name, fn in arms.items()}


def training_step(fn: Callable[[], object], leaf: torch.Tensor) -> Callable[[], list[torch.Tensor]]:
    """``fn``'s forward and the backward of a fixed random projection of its first output; returns
    ``[output, grad of leaf]``."""
    weights: dict[tuple[int, ...], torch.Tensor] = {}

    def step() -> list[torch.Tensor]:
        out = tensors(fn())[0]
        finite = torch.isfinite(out)
        if out.shape not in weights:
            weights[out.shape] = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
        (grad,) = torch.autograd.grad((torch.where(finite, out, 0.0) * weights[out.shape]).sum(), leaf)
        return [out.detach(), grad]

    return step


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--before", required=True, help="git commit (or ref) of the 'before' imatcher_core")
    parser.add_argument("workload", choices=["dense", "matcher"])
    parser.add_argument("--patches", type=int, default=256, help="dense: patch pairs P")
    parser.add_argument("--points", type=int, default=64, help="dense: points per patch K; matcher: M")
    parser.add_argument("--target-points", type=int, default=None, help="matcher: N (default M)")
    parser.add_argument("--batch", type=int, default=1, help="matcher: B")
    parser.add_argument("--dim", type=int, default=256, help="matcher: d")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--backward", action="store_true", help="training steps: forward + backward, train mode")
    add_environment_arguments(parser)
    args = parser.parse_args(argv)
    torch.set_float32_matmul_precision(args.matmul_precision)
    use_allocator(args.allocator, args.threads)
    with tempfile.TemporaryDirectory() as scratch:
        before = import_before(args.before, Path(scratch))
        arms = (dense_arms if args.workload == "dense" else matcher_arms)(args, before)
        with torch.set_grad_enabled(args.backward):
            new, old = tensors(arms["after"]()), tensors(arms["before"]())
            same = len(new) == len(old) and all(torch.equal(a, b) for a, b in zip(new, old))
            worst = max((((a - b).abs().max() / b.abs().clamp_max(1e6).max().clamp_min(1e-30)).item()
                         for a, b in zip(new, old) if a.is_floating_point() and a.numel()), default=0.0)  # fmt: skip
            measured = round_robin_times(list(arms.values()), torch.device("cpu"), args.rounds, backward=False,
                                          alternate=True)  # fmt: skip
            times = dict(zip(arms, measured, strict=True))

    def ratio(a: str, b: str) -> float:
        return statistics.median(x / y for x, y in zip(times[a], times[b]))

    print(f"threads {torch.get_num_threads()}, before = {args.before}, outputs bit-identical: {same} "
          f"(largest relative difference {worst:.2g})")  # fmt: skip
    print("| workload | after ms | before ms | Sinkhorn ms | before / Sinkhorn | after / Sinkhorn | after / before |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    label = (f"dense P={args.patches} K={args.points}" if args.workload == "dense" else
             f"matcher B={args.batch} M={args.points} N={args.target_points or args.points} d={args.dim}")  # fmt: skip
    label += ", forward+backward" if args.backward else ""
    med = {name: statistics.median(t) for name, t in times.items()}
    print(f"| {label} | {med['after']:.1f} | {med['before']:.1f} | {med['sinkhorn']:.1f} | "
          f"{ratio('before', 'sinkhorn'):.2f} | {ratio('after', 'sinkhorn'):.2f} | {ratio('after', 'before'):.2f} |")


if __name__ == "__main__":
    main()
