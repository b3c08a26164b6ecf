"""Per-pair evaluation time of DCP and RPMNet with iMatcher against their own Sinkhorn, as in ``compare --quick``.

Both arms are the adapter's model built from the same seed with ``compare --quick``'s settings
(:data:`imatcher_core.experiments.train.QUICK`: DCP ``emb_dims=64``, iMatcher ``feature_dim=64``,
192 points per cloud; RPMNet ``num_neighbors=32``, iMatcher ``feature_dim=96``, 128 source and 256
target points, 5 RPMNet iterations in eval), patched with ``"sinkhorn"`` and ``"imatcher"``
(:func:`imatcher_core.experiments.train.build_patched_model`), in eval mode under ``no_grad``, one
pair per call (``compare``'s ``--eval-batch-size 1``). The inputs are random object-like clouds
(an ellipsoid's surface with normals, the target rotated and shifted), the weights untrained: the
time per call does not depend on them. Timed round-robin as ``imatcher bench`` (each timed call
after an untimed call of the same arm), ratio = median of the per-round ratios iMatcher / Sinkhorn.

    python benchmarks/issue19/bench_pipelines.py --threads 1 --repeats 15
"""

from __future__ import annotations

import argparse
import math
import statistics
from collections.abc import Callable

import torch

from imatcher_core.experiments.bench import _paired_ratios, _round_robin_times, add_environment_arguments, use_allocator
from imatcher_core.experiments.train import QUICK, TrainConfig, build_patched_model, load_adapter


def _cloud(n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` points on an ellipsoid (semi-axes 0.1, 0.06, 0.03 m) and their normals, ``(1, n, 3)`` each."""
    axes = torch.tensor([0.1, 0.06, 0.03])
    d = torch.randn(n, 3, generator=gen)
    pts = d / d.norm(dim=-1, keepdim=True) * axes
    normals = pts / axes**2
    return pts[None], (normals / normals.norm(dim=-1, keepdim=True))[None]


def _arms(name: str, seed: int) -> list[Callable[[], torch.Tensor]]:
    """``[iMatcher, Sinkhorn]`` estimate calls of adapter ``name`` on one fixed pair."""
    adapter = load_adapter(name)
    quick = QUICK[name]
    data = quick["data"]
    gen = torch.Generator().manual_seed(seed)
    src, src_n = _cloud(data["num_src"], gen)
    tgt, tgt_n = _cloud(data.get("num_tgt", data["num_src"]), gen)
    angle = math.radians(30.0)
    rot = torch.tensor([[math.cos(angle), -math.sin(angle), 0.0], [math.sin(angle), math.cos(angle), 0.0],
                        [0.0, 0.0, 1.0]])  # fmt: skip
    tgt, tgt_n = tgt @ rot.T + torch.tensor([0.02, -0.01, 0.8]), tgt_n @ rot.T
    kwargs = {"src_normals": src_n, "tgt_normals": tgt_n} if name == "rpmnet" else {}
    arms = []
    for matcher in ("imatcher", "sinkhorn"):
        cfg = TrainConfig(adapter=name, matcher=matcher, seed=seed, **{
            k: v for k, v in quick["train"].items() if k in ("model_overrides", "matcher_config")})
        net, _ = build_patched_model(cfg, adapter)
        net.eval()
        arms.append(lambda net=net: adapter.estimate(net, src, tgt, **kwargs))
    return arms


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--adapters", nargs="+", default=["dcp", "rpmnet"], choices=["dcp", "rpmnet"])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--seed", type=int, default=0)
    add_environment_arguments(parser)
    args = parser.parse_args(argv)
    torch.set_float32_matmul_precision(args.matmul_precision)
    allocator = use_allocator(args.allocator, args.threads)
    print(f"threads {torch.get_num_threads()}, allocator {allocator}, float32 matmul precision {args.matmul_precision}")
    print("| pipeline | iMatcher ms/pair | Sinkhorn ms/pair | iMatcher / Sinkhorn (median of paired ratios) |")
    print("|---|---:|---:|---:|")
    for name in args.adapters:
        arms = _arms(name, args.seed)
        with torch.no_grad():
            times = _round_robin_times(arms, torch.device("cpu"), args.repeats, backward=False)
        ratio = _paired_ratios(times)[1]
        print(f"| {name} | {statistics.median(times[0]):.1f} | {statistics.median(times[1]):.1f} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
