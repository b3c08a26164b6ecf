"""The fine matching's confidence threshold, per arm: chosen on the validation split, then read once on test.

GeoTransformer's local-to-global registration keeps the mutual top-k dense correspondences whose score is
above ``confidence_threshold`` (upstream's 0.05, set for its Sinkhorn's scores). The iMatcher's scores have
another scale, so the same threshold keeps far fewer of its correspondences. This script takes the trained
models of a ``compare --seeds`` run (``<run>/seed-<s>/train/<arm>/model.pt``), evaluates every arm at each
threshold on the validation split (ours: ``eval_split="val"``, carved from the training rooms), picks each
arm's threshold by registration recall, then by the mean RRE with GT patches (the pose the fine matching
alone gives: at CPU sizes the coarse stage is weak, so the paper protocol's RRE is mostly that of wrong
patches) there, and evaluates that choice once on the test
split, with the paired comparison over seeds and pairs.

``imatcher compare`` now chooses each arm's threshold on validation itself (``--confidence-threshold``, by the
rule of ``imatcher_core/experiments/compare/thresholds.py``); this script reproduces the committed
``confidence_threshold.md``, made before that (its rule: highest RR, then the lowest RRE with GT patches).

    python benchmarks/geotransformer/confidence_threshold.py runs/geotr-cpu-3seeds --seeds 0 1 2 \
        > benchmarks/geotransformer/confidence_threshold.md
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from imatcher_core.experiments.datasets.resolve import resolve_data
from imatcher_core.experiments.evaluate.objects import evaluate
from imatcher_core.experiments.results.tables import seed_paired_table
from imatcher_core.experiments.train.build import load_trained_model
from imatcher_core.experiments.train.config import data_options_for, data_spec_for, load_adapter

THRESHOLDS = (0.05, 0.02, 0.01, 0.005, 0.0)
ARMS = {"sinkhorn": "Sinkhorn", "imatcher": "iMatcher"}


def _evaluate(run: Path, seed: int, arm: str, threshold: float, split: str):
    net, cfg = load_trained_model(run / f"seed-{seed}" / "train" / arm / "model.pt")
    opts = replace(data_options_for(cfg), eval_split=split)
    bundle = resolve_data(data_spec_for(cfg), opts, seed=cfg.seed, cache_dir=cfg.cache_dir)
    net.fine_matching.confidence_threshold = threshold
    return evaluate(net, load_adapter(cfg.adapter), bundle.test, kind=bundle.kind, name=ARMS[arm],
                    progress=False)  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a compare --seeds folder (seed-<s>/train/<arm>/model.pt)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print("# The fine matching's confidence threshold per arm (validation choice, then test)\n")
    print("Validation split (`eval_split=val`), mean over seeds; each arm's pick: highest RR, then lowest mean "
          "RRE with GT patches.\n")
    print("| arm | threshold | correspondences | IR | IR@250 | RR | RRE median (°) | IR, GT patches | "
          "RRE, GT patches (°, mean) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    chosen = {}
    for arm in ARMS:
        scores = []
        for thr in THRESHOLDS:
            res = [_evaluate(args.run, s, arm, thr, "val").summary for s in args.seeds]
            m = {k: float(np.mean([r[k] for r in res])) for k in ("num_corr", "IR", "IR@250", "RR", "RRE_median",
                                                                   "IR_gtc", "RRE_gtc")}  # fmt: skip
            scores.append((thr, m))
            print(f"| {ARMS[arm]} | {thr} | {m['num_corr']:.0f} | {m['IR']:.3f} | {m['IR@250']:.3f} | {m['RR']:.3f} | "
                  f"{m['RRE_median']:.1f} | {m['IR_gtc']:.3f} | {m['RRE_gtc']:.1f} |", flush=True)
        chosen[arm] = max(scores, key=lambda tm: (tm[1]["RR"], -tm[1]["RRE_gtc"], tm[0]))[0]
    print(f"\nChosen on validation: Sinkhorn {chosen['sinkhorn']}, iMatcher {chosen['imatcher']}.\n")
    for label, thresholds in (("upstream's 0.05 for both arms", {a: 0.05 for a in ARMS}),
                              ("each arm's validation choice", chosen)):  # fmt: skip
        per_seed = [[_evaluate(args.run, s, arm, thresholds[arm], "test") for arm in ARMS] for s in args.seeds]
        print(f"## Test split, {label} ({json.dumps(thresholds)})\n")
        means = {a: {k: float(np.mean([ps[i].summary[k] for ps in per_seed])) for k in
                     ("num_corr", "IR", "IR@250", "RR", "RRE_median", "IR_gtc", "RRE_gtc")}
                 for i, a in enumerate(ARMS)}  # fmt: skip
        print("| arm | correspondences | IR | IR@250 | RR | RRE median (°) | IR, GT patches | "
              "RRE, GT patches (°, mean) |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
        for a, m in means.items():
            print(f"| {ARMS[a]} | {m['num_corr']:.0f} | {m['IR']:.3f} | {m['IR@250']:.3f} | {m['RR']:.3f} | "
                  f"{m['RRE_median']:.1f} | {m['IR_gtc']:.3f} | {m['RRE_gtc']:.1f} |")
        print("\nPaired differences, iMatcher − Sinkhorn, pooled over seeds and pairs:\n")
        print(seed_paired_table(per_seed, baseline="Sinkhorn"))
        print(flush=True)


if __name__ == "__main__":
    main()
