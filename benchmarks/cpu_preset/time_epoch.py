"""One training epoch of each arm at a size preset (``--size``), to check its per-arm time budget.

Prints, per adapter and arm, the wall time and the process CPU time of one epoch (1 thread; the
synthetic sets are generated before timing) and the extrapolation to the preset's epochs. On a
shared machine the CPU time is the better estimate of an unloaded 1-thread run; 2 cores only make
it shorter.

    python benchmarks/cpu_preset/time_epoch.py --size cpu --adapters dcp rpmnet
    python benchmarks/cpu_preset/time_epoch.py --size cpu --pairs 32 --matcher-d 256   # extra train options
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch

from imatcher_core.experiments.cli import build_parser
from imatcher_core.experiments.datasets.resolve import resolve_data
from imatcher_core.experiments.train.command import config_from_args
from imatcher_core.experiments.train.config import data_options_for
from imatcher_core.experiments.train.loop import train


def main() -> None:
    """Time one epoch per adapter and arm; print a markdown table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="cpu")
    ap.add_argument("--adapters", nargs="+", default=["dcp", "rpmnet"])
    ap.add_argument("--cache-dir", default=None)
    ap.add_argument("--pairs", type=int, default=None,
                    help="time only the first N training pairs and extrapolate to the epoch (on a slow machine)")
    a, extra = ap.parse_known_args()  # anything else goes to ``imatcher train`` (e.g. --matcher-d 256)
    torch.set_num_threads(1)
    print(f"load average before: {os.getloadavg()}, cores {os.cpu_count()}, torch threads 1", flush=True)
    print("| adapter | arm | train pairs | epoch wall (s) | epoch CPU (s) | epochs | CPU at the preset epochs (min) |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for adapter in a.adapters:
        for matcher in ("sinkhorn", "imatcher"):
            argv = ["train", "--adapter", adapter, "--matcher", matcher, "--size", a.size, "--threads", "1",
                    "--no-progress", *extra] + (["--cache-dir", a.cache_dir] if a.cache_dir else [])
            cfg = config_from_args(build_parser().parse_args(argv))
            epochs = cfg.epochs
            bundle = resolve_data(cfg.data, data_options_for(cfg), seed=cfg.seed, cache_dir=cfg.cache_dir)
            full = len(bundle.train)
            if a.pairs and a.pairs < full:
                cfg.data_options.max_train_pairs = a.pairs
                bundle = resolve_data(cfg.data, data_options_for(cfg), seed=cfg.seed, cache_dir=cfg.cache_dir)
            scale = full / len(bundle.train)
            with tempfile.TemporaryDirectory() as out:
                cfg.out_dir, cfg.epochs = out, 1
                w0, c0 = time.perf_counter(), time.process_time()
                train(cfg, data=bundle)
                wall, cpu = (time.perf_counter() - w0) * scale, (time.process_time() - c0) * scale
            print(f"| {adapter} | {matcher} | {full} ({len(bundle.train)} timed) | {wall:.1f} | {cpu:.1f} | {epochs} | "
                  f"{cpu * epochs / 60:.1f} |", flush=True)
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
