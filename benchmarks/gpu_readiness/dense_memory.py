"""Training memory of GeoTransformer's dense (fine) stage: iMatcher against the 100-iteration Sinkhorn.

One forward + backward of the stage on random patches (``P`` patch pairs of ``K`` points, ``C = 256``
features, 10 % padded slots; ``benchmarks/bench_dense_matching.random_patches``), each arm in a
fresh subprocess so that no arm inherits another's allocator state:

* ``sinkhorn``: GeoTransformer's ``einsum / sqrt(C)`` + ``LearnableLogOptimalTransport(100)``;
* ``imatcher-keep``: :func:`imatcher_geotransformer.imatcher_dense_matching` keeping every edge map
  for the backward (``recompute=False``, the former training path);
* ``imatcher``: the same with the edge maps recomputed per chunk in the backward (``recompute=True``,
  the training default).

Peak: the high-water mark of the tensors created in the call (``PeakMemory``; on CUDA the
allocator's ``max_memory_allocated``) and the growth of the process's peak RSS during it
(``ru_maxrss``). The loss is ``sum(clamp(out, -30))``, the same for every arm.

Example::

    python benchmarks/gpu_readiness/dense_memory.py               # both configurations, CPU
    python benchmarks/gpu_readiness/dense_memory.py --device cuda
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time

import torch

CONFIGS = ((128, 64, 12), (32, 128, 32))  # (P, K, k): 3DMatch's patches and k, KITTI's
ARMS = ("sinkhorn", "imatcher-keep", "imatcher")


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(arm: str, p: int, k_pts: int, k: int, channels: int, device: str) -> dict:
    """One forward + backward of ``arm`` in this process: peaks (MiB) and wall time (s)."""
    from bench_dense_matching import random_patches
    from imatcher_geotransformer import imatcher_dense_matching, sinkhorn_dense_matching

    from imatcher_core.experiments.bench.matcher import PeakMemory
    from imatcher_core.matcher import IMatcher, IMatcherConfig
    from imatcher_core.sinkhorn import LearnableLogOptimalTransport

    dev = torch.device(device)
    ref, src, ref_f, src_f, ref_m, src_m = (t.to(dev) for t in random_patches(p, k_pts, channels))
    ref_f.requires_grad_(True)
    src_f.requires_grad_(True)
    if arm == "sinkhorn":
        ot = LearnableLogOptimalTransport(100).to(dev)

        def call() -> torch.Tensor:
            scores = torch.einsum("bnd,bmd->bnm", ref_f, src_f) / math.sqrt(channels)
            return sinkhorn_dense_matching(ot, scores, ref_m, src_m)
    else:
        matcher = IMatcher(IMatcherConfig(feature_dim=256, input_dim=channels, k=k)).to(dev).train()

        def call() -> torch.Tensor:
            return imatcher_dense_matching(matcher, ref, src, ref_f, src_f, ref_m, src_m,
                                           recompute=arm == "imatcher")  # fmt: skip

    def step() -> None:
        call().clamp_min(-30).sum().backward()
        ref_f.grad = src_f.grad = None

    rss_before = _rss_mib()
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
        torch.cuda.reset_peak_memory_stats(dev)
        base = torch.cuda.memory_allocated(dev)
    start = time.perf_counter()
    with PeakMemory() as tracker:
        step()
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
        tensors = (torch.cuda.max_memory_allocated(dev) - base) / 2**20
    else:
        tensors = tracker.peak / 2**20
    seconds = time.perf_counter() - start
    return {"arm": arm, "P": p, "K": k_pts, "k": k, "tensors_mib": tensors, "rss_mib": _rss_mib() - rss_before,
            "seconds": seconds}


def run(configs: tuple[tuple[int, int, int], ...], channels: int, device: str) -> list[dict]:
    """Every (configuration, arm), one subprocess each."""
    here = os.path.dirname(os.path.abspath(__file__))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(here), os.environ.get("PYTHONPATH", "")]))
    rows = []
    for p, k_pts, k in configs:
        for arm in ARMS:
            cmd = [sys.executable, os.path.abspath(__file__), "--arm", arm, "--config", f"{p},{k_pts},{k}",
                   "--channels", str(channels), "--device", device]
            out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout
            rows.append(json.loads(out.strip().splitlines()[-1]))
    return rows


def format_table(rows: list[dict]) -> str:
    """Markdown: per configuration and arm, the peaks and their ratio to the Sinkhorn's."""
    lines = ["| P | K | k | arm | tensors peak MiB | x Sinkhorn | RSS growth MiB | x Sinkhorn | fwd+bwd s |",
             "|---|---|---|---|---|---|---|---|---|"]
    base = {(r["P"], r["K"]): r for r in rows if r["arm"] == "sinkhorn"}
    for r in rows:
        b = base[(r["P"], r["K"])]
        lines.append(f"| {r['P']} | {r['K']} | {r['k']} | {r['arm']} | {r['tensors_mib']:.0f} "
                     f"| {r['tensors_mib'] / b['tensors_mib']:.2f} | {r['rss_mib']:.0f} "
                     f"| {r['rss_mib'] / max(b['rss_mib'], 1e-9):.2f} | {r['seconds']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--channels", type=int, default=256)
    parser.add_argument("--config", action="append", default=None,
                        help="P,K,k of a configuration, repeatable (default: those of CONFIGS)")
    parser.add_argument("--arm", choices=ARMS, default=None, help="measure one arm in this process (JSON line)")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    configs = CONFIGS if args.config is None else tuple(tuple(int(v) for v in c.split(",")) for c in args.config)
    if args.arm is not None:
        print(json.dumps(measure(args.arm, *configs[0], args.channels, args.device)))
        return
    rows = run(configs, args.channels, args.device)
    print(f"dense stage, training step (forward + backward), C={args.channels}, device={args.device}, "
          f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(format_table(rows))


if __name__ == "__main__":
    main()
