"""Host synchronisations of one IMatcher forward + backward, and a CUDA-graph capture of the eval forward.

* Syncs: on CUDA, ``torch.cuda.set_sync_debug_mode("warn")`` around one training forward + backward
  (and one eval forward), counting the warnings; on the CPU (a dry run), the operators that would
  synchronise on a GPU (``.item()``/``bool()``, ``nonzero``, boolean indexing), counted by a
  dispatch mode. ``validate=False`` must give 0 on a GPU; ``validate=True`` one read per call. (On
  the CPU the eval forward also reads the GCNN's fold check, a CPU-only path: no device to sync.)
* CUDA graph (CUDA only): the eval forward captured with ``torch.cuda.graph`` on static inputs,
  replayed on new values, compared with eager; its replay time against eager's.

Prints a markdown table. Example::

    python benchmarks/gpu_readiness/sync_and_graphs.py --device cuda
    python benchmarks/gpu_readiness/sync_and_graphs.py --device cpu --points 48 --dim 32 --k 6   # dry run
"""

from __future__ import annotations

import argparse
import time
import warnings

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from imatcher_core import IMatcher, IMatcherConfig


class _HostReads(TorchDispatchMode):
    """Counts the operators that read a tensor on the host."""

    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[override]
        name = str(func.overloadpacket)
        boolean_index = name == "aten.index" and any(
            isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in (args[1] if len(args) > 1 else [])
        )
        self.count += name in ("aten._local_scalar_dense", "aten.nonzero", "aten.masked_select") or boolean_index
        return func(*args, **(kwargs or {}))


def _inputs(b: int, m: int, d: int, device: torch.device, masked: bool) -> tuple[list[torch.Tensor], dict]:
    gen = torch.Generator().manual_seed(0)
    xs = [torch.randn(b, m, c, generator=gen).to(device) for c in (3, 3, d, d)]
    kwargs = {}
    if masked:
        mask = torch.ones(b, m, dtype=torch.bool)
        mask[-1, m - m // 8 :] = False
        kwargs = {"src_mask": mask.to(device), "tgt_mask": mask.flip(0).to(device)}
    return xs, kwargs


def count_syncs(matcher: IMatcher, xs: list[torch.Tensor], kwargs: dict, train: bool) -> int:
    """Syncs (CUDA: sync-debug warnings; CPU: host reads) of one forward (+ backward in training)."""
    matcher.train(train)
    feats = xs[2].detach().requires_grad_(train)

    def step() -> None:
        with torch.set_grad_enabled(train):
            out = matcher(xs[0], xs[1], feats, xs[3], **kwargs)
            if train:
                (out.log_scores.exp().sum() + out.src_matchability.sum()).backward()

    step()  # warm-up (lazy initialisation syncs once)
    if xs[0].device.type != "cuda":
        with _HostReads() as mode:
            step()
        return mode.count
    torch.cuda.synchronize()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            step()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return sum("synchroniz" in str(w.message) for w in caught)


def cuda_graph(matcher: IMatcher, xs: list[torch.Tensor], kwargs: dict, repeats: int) -> tuple[float, float, float]:
    """Capture the eval forward, replay it on new inputs: (max rel diff to eager, eager ms, replay ms)."""
    matcher.eval()
    static = [x.clone() for x in xs]
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with torch.no_grad(), torch.cuda.stream(side):
        for _ in range(3):  # warm-up on a side stream, as torch.cuda.graphs recommends
            matcher(*static, **kwargs)
    torch.cuda.current_stream().wait_stream(side)
    graph = torch.cuda.CUDAGraph()
    with torch.no_grad(), torch.cuda.graph(graph):
        out = matcher(*static, **kwargs).log_scores
    for x, s in zip(xs, static, strict=True):
        s.copy_(x + 0.01 * torch.randn_like(x))
    graph.replay()
    with torch.no_grad():
        want = matcher(*static, **kwargs).log_scores
    diff = float((out - want).abs().max() / want.abs().max())

    def timed(fn) -> float:
        fn()
        torch.cuda.synchronize()
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        torch.cuda.synchronize()
        return (time.perf_counter() - start) / repeats * 1e3

    with torch.no_grad():
        eager_ms = timed(lambda: matcher(*static, **kwargs))
    return diff, eager_ms, timed(graph.replay)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--points", type=int, default=256)
    parser.add_argument("--dim", type=int, default=256)
    parser.add_argument("--k", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    kind = "sync-debug warnings" if device.type == "cuda" else "host reads (CPU dry run)"
    print(f"device: {device}{' (' + torch.cuda.get_device_name(device) + ')' if device.type == 'cuda' else ''}, "
          f"B={args.batch}, M=N={args.points}, d={args.dim}, k={args.k}, torch {torch.__version__}")
    print(f"| validate | masks | mode | {kind} |")
    print("|---|---|---|---|")
    for validate in (False, True):
        torch.manual_seed(0)
        matcher = IMatcher(IMatcherConfig(feature_dim=args.dim, k=args.k, validate=validate)).to(device)
        for masked in (False, True):
            xs, kwargs = _inputs(args.batch, args.points, args.dim, device, masked)
            for train in (False, True):
                n = count_syncs(matcher, xs, kwargs, train)
                print(f"| {validate} | {masked} | {'forward+backward' if train else 'forward'} | {n} |")
    if device.type != "cuda":
        print("\nOn the CPU the eval forward's reads are the GCNN's CPU-only fold check (fused.scale_out_offset: "
              "free on a CPU, never taken on a GPU or under torch.compile).")
        print("CUDA graph: skipped (not a CUDA device)")
        return
    matcher = IMatcher(IMatcherConfig(feature_dim=args.dim, k=args.k, validate=False)).to(device)
    print("\n| CUDA graph of the eval forward | masks | max rel diff to eager | eager ms | replay ms | speed-up |")
    print("|---|---|---|---|---|---|")
    for masked in (False, True):
        xs, kwargs = _inputs(args.batch, args.points, args.dim, device, masked)
        try:
            diff, eager_ms, replay_ms = cuda_graph(matcher, xs, kwargs, args.repeats)
            speedup = eager_ms / replay_ms
            print(f"| captured | {masked} | {diff:.1e} | {eager_ms:.2f} | {replay_ms:.2f} | {speedup:.2f} |")
        except Exception as error:  # report the failure in the table, keep the other row
            print(f"| FAILED: {type(error).__name__}: {str(error).splitlines()[0][:150]} | {masked} | | | | |")


if __name__ == "__main__":
    main()
