"""Per-pair evaluation time of DCP and RPMNet with iMatcher against their own Sinkhorn, as in ``compare --quick``.

Both arms are the adapter's model built from the same seed with ``compare --quick``'s settings
(each adapter's ``SIZES["quick"]``, gathered by :func:`imatcher_core.experiments.train.config.size_presets`,
read at run time; at 0.2: DCP ``emb_dims=64``, iMatcher ``feature_dim=256`` (the paper's d; 64 before the
matching-budget sweep), 192 points per cloud; RPMNet
``num_neighbors=32``, iMatcher ``feature_dim=96``, 128 source and 256 target points, 5 RPMNet
iterations in eval), patched with ``"sinkhorn"`` and ``"imatcher"``
(:func:`imatcher_core.experiments.train.build.build_patched_model`), in eval mode under ``no_grad``, one
pair per call (``compare``'s ``--eval-batch-size 1``). The inputs are random object-like clouds
(an ellipsoid's surface with normals, the target rotated and shifted), the weights untrained: the
time per call does not depend on them. Timed round-robin as ``imatcher bench`` (each timed call
after an untimed call of the same arm), ratio = median of the per-round ratios iMatcher / Sinkhorn.

Where the time goes: each arm's matching layer (the patched ``MatchingLayer``; RPMNet calls it once
per iteration) is timed in every call of the arm, the warm-up left out, and one profiled iMatcher
call gives the GEMM self time inside it. The **GEMM floor** is the ratio the iMatcher arm would
reach if everything in its matching layer but the GEMMs took no time:
``(T_sinkhorn - layer_sinkhorn + GEMMs_imatcher) / T_sinkhorn``. No change outside the matcher's
GEMMs can take the pipeline ratio below it.

    python benchmarks/cpu_speed/bench_pipelines.py --threads 1 --repeats 15
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable

import torch
from profile_breakdown import CATEGORIES
from torch import nn
from torch.profiler import ProfilerActivity, profile, record_function

from imatcher_core.experiments.bench.matcher import add_environment_arguments, use_allocator
from imatcher_core.experiments.bench.timing import paired_ratios, round_robin_times
from imatcher_core.experiments.train.build import build_patched_model
from imatcher_core.experiments.train.config import TrainConfig, load_adapter, size_presets

QUICK = size_presets()["quick"]


def _cloud(n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` points on an ellipsoid (semi-axes 0.1, 0.06, 0.03 m) and their normals, ``(1, n, 3)`` each."""
    axes = torch.tensor([0.1, 0.06, 0.03])
    d = torch.randn(n, 3, generator=gen)
    pts = d / d.norm(dim=-1, keepdim=True) * axes
    normals = pts / axes**2
    return pts[None], (normals / normals.norm(dim=-1, keepdim=True))[None]


class LayerTimer:
    """Wall time (ms) of each of one matching layer's ``match`` calls, in ``calls``; each call a profiler region.

    Wraps the method on this instance only (the class and other instances are untouched).
    """

    LABEL = "matching_layer"

    def __init__(self, layer: nn.Module) -> None:
        self.calls: list[float] = []
        match = layer.match

        def timed_match(*args: object, **kwargs: object) -> object:
            start = time.perf_counter()
            with record_function(self.LABEL):
                out = match(*args, **kwargs)
            self.calls.append((time.perf_counter() - start) * 1e3)
            return out

        layer.match = timed_match

    def take(self) -> float:
        """The summed time of the calls so far; starts over."""
        total = sum(self.calls)
        self.calls.clear()
        return total

    def per_pipeline_call(self, pipeline_calls: int) -> list[float]:
        """The layer's time in each of the last ``pipeline_calls`` pipeline calls (RPMNet matches once per
        iteration), the first (warm-up) call left out; starts over."""
        calls, self.calls = self.calls, []
        per = len(calls) // pipeline_calls
        if per * pipeline_calls != len(calls):
            raise RuntimeError(f"{len(calls)} match calls in {pipeline_calls} pipeline calls")
        return [sum(calls[i * per : (i + 1) * per]) for i in range(1, pipeline_calls)]


def gemm_ms_inside(events: list, label: str) -> float:
    """Self time (ms) of the GEMM operators that run inside a ``label`` region, over profiler ``events``."""
    total = 0.0
    for e in events:
        if e.name not in CATEGORIES["GEMM"]:
            continue
        parent = e.cpu_parent
        while parent is not None and parent.name != label:
            parent = parent.cpu_parent
        if parent is not None:
            total += e.self_cpu_time_total / 1e3
    return total


def _arms(name: str, seed: int) -> tuple[list[Callable[[], torch.Tensor]], list[LayerTimer]]:
    """``[iMatcher, Sinkhorn]`` estimate calls of adapter ``name`` on one fixed pair, and their layers' timers."""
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
    arms, timers = [], []
    for matcher in ("imatcher", "sinkhorn"):
        cfg = TrainConfig(adapter=name, matcher=matcher, seed=seed, **{
            k: v for k, v in quick["train"].items() if k in ("model_overrides", "matcher_config")})
        net, _ = build_patched_model(cfg, adapter)
        net.eval()
        layers = [m for m in net.modules() if type(m).__name__ == "MatchingLayer"]
        if len(layers) != 1:
            raise RuntimeError(f"{name}: expected one MatchingLayer in the patched model, found {len(layers)}")
        timers.append(LayerTimer(layers[0]))
        arms.append(lambda net=net: adapter.estimate(net, src, tgt, **kwargs))
    return arms, timers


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
    print("| pipeline | iMatcher ms/pair | Sinkhorn ms/pair | iMatcher / Sinkhorn (median of paired ratios) "
          "| matching layer ms/pair, iMatcher / Sinkhorn | GEMMs in the iMatcher layer ms/pair | GEMM floor |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name in args.adapters:
        arms, timers = _arms(name, args.seed)
        with torch.no_grad():
            times = round_robin_times(arms, torch.device("cpu"), args.repeats, backward=False)
            layer = [timer.per_pipeline_call(1 + 2 * args.repeats) for timer in timers]  # every call of the arm
            calls = 3
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                for _ in range(calls):
                    arms[0]()
        timers[0].take()
        gemm = gemm_ms_inside(prof.events(), LayerTimer.LABEL) / calls
        ratio = paired_ratios(times)[1]
        t_sk, l_im, l_sk = (statistics.median(v) for v in (times[1], layer[0], layer[1]))
        floor = (t_sk - l_sk + gemm) / t_sk
        print(f"| {name} | {statistics.median(times[0]):.1f} | {t_sk:.1f} | {ratio:.2f} | {l_im:.1f} / {l_sk:.1f} "
              f"| {gemm:.1f} | {floor:.2f} |")


if __name__ == "__main__":
    main()
