"""Does iMatcher's matching advantage hold on an object it never saw? (validation data only)

The cpu-preset test on the real TUD-L models (objects the models never saw in training) is the one
place where iMatcher falls below Sinkhorn at IR@250/500/1000. This experiment asks, without reading
any test split, whether that is an unseen-object effect: leave-one-object-out on the procedural
training set.

Seed ``s`` holds out object ``objects[s]``: both arms train on the sweep's training frames of the
other objects (:mod:`sweep`'s validation tail stays out as well) and are evaluated on every
training frame of the held-out object (never seen in training; the fixed test-sampling seed, so
both arms see the same pairs). The held-out object's last 20 % of frames are exactly the pairs the
sweep validates that object on, where the sweep's models *had* seen the object, so the same
pairs give the seen/unseen contrast:

* ``unseen``: iMatcher − Sinkhorn here, on all frames of the held-out object;
* ``seen`` vs ``unseen`` on the tail frames: the sweep's same-seed runs (object seen in training)
  against these runs (not seen), iMatcher − Sinkhorn each, on the same pairs.

Runs live in ``<root>/<adapter>/<change>/seed-<s>/`` with ``eval.json`` (the sweep's record plus
``heldout_object`` and ``tail``, the per-pair flag of the sweep's validation pairs).

    python benchmarks/matching_budgets/unseen_object.py run --adapter dcp --seeds 0 1 2
    python benchmarks/matching_budgets/unseen_object.py report --adapter dcp --sweep-root /work/runs/sweep16 \\
        --out benchmarks/matching_budgets/unseen_object_dcp.md
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import ConcatDataset, Dataset, Subset

from imatcher_core.experiments.datasets.wrappers import LimitedRotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
import sweep  # the sweep's configs, evaluation record and bootstrap

#: the arms per adapter: the sweep's change names (DCP: the paper's d = 256, the quick preset's width now)
ARMS = {"dcp": ("sinkhorn", "d256"), "rpmnet": ("sinkhorn", "default")}


class _EpochSubset(Subset):
    """A ``Subset`` that forwards ``set_epoch`` (the training set redraws its sampling per epoch)."""

    def set_epoch(self, epoch: int) -> None:
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)


def _object_ids(ds: Dataset) -> list[int]:
    """The object id of every item of a ``TUDLPairs`` (or a ``Subset`` or wrapper of one), in item order."""
    if isinstance(ds, Subset):
        ids = _object_ids(ds.dataset)
        return [ids[i] for i in ds.indices]
    if isinstance(ds, ConcatDataset):
        return [o for part in ds.datasets for o in _object_ids(part)]
    if not hasattr(ds, "entries") and hasattr(ds, "base"):  # WithNormals, LimitedRotation
        return _object_ids(ds.base)
    return [int(e.obj_id) for e in ds.entries]  # type: ignore[attr-defined]


def _unwrap(ds: Dataset) -> tuple[Subset, Any]:
    """``(subset, rotation)``: the split's ``Subset`` and its ``LimitedRotation`` wrapper (or None)."""
    rotation = ds if isinstance(ds, LimitedRotation) else None
    inner = ds.base if rotation is not None else ds
    if not isinstance(inner, Subset):
        raise TypeError(f"expected the sweep's validation split (a Subset), got {type(inner).__name__}")
    return inner, rotation


def _rewrap(ds: Dataset, like: Any, seed: int | None = None) -> Dataset:
    """``ds`` under the same pose limit as ``like`` (a ``LimitedRotation`` or None), optionally another seed."""
    if like is None:
        return ds
    return LimitedRotation(ds, like.max_angle, like.seed if seed is None else seed, train=like.train)


def heldout_bundle(bundle, obj: int):
    """The sweep's validation bundle re-split: train without ``obj``, validate on all of ``obj``'s frames.

    The validation set is the sweep's own validation pairs of ``obj`` (bit for bit: same frames,
    same sampling, same re-posing), then ``obj``'s other training frames (re-posed with another
    fixed seed). Both arms of a seed get the same pairs.

    Returns:
        ``(bundle, tail)``: the new bundle, and ``tail (V,)`` bool, True for the sweep's own
        validation pairs (the held-out object's last frames).
    """
    train_sub, train_rot = _unwrap(bundle.train)
    val_sub, val_rot = _unwrap(bundle.test)
    train_ids, all_ids = _object_ids(train_sub), _object_ids(val_sub.dataset)
    if obj not in set(all_ids):
        raise ValueError(f"object {obj} is not in the training data (objects: {sorted(set(all_ids))})")
    keep = [i for i, o in zip(train_sub.indices, train_ids) if o != obj]
    tail_positions = [j for j, o in enumerate(_object_ids(val_sub)) if o == obj]
    in_val = set(val_sub.indices)
    head = [i for i, o in enumerate(all_ids) if o == obj and i not in in_val]
    head_seed = None if val_rot is None else val_rot.seed + 1
    head_pairs = _rewrap(Subset(val_sub.dataset, head), val_rot, head_seed)
    val = ConcatDataset([Subset(bundle.test, tail_positions), head_pairs])
    train = _rewrap(_EpochSubset(train_sub.dataset, keep), train_rot)
    tail = np.arange(len(val)) < len(tail_positions)
    return replace(bundle, train=train, test=val), tail


def run(args: argparse.Namespace) -> None:
    import torch

    from imatcher_core.experiments.datasets.resolve import resolve_data
    from imatcher_core.experiments.train.config import data_options_for
    from imatcher_core.experiments.train.loop import train

    torch.set_num_threads(args.threads)
    root = Path(args.root) / args.adapter
    if len(args.objects) < len(args.seeds):
        raise SystemExit("give one --objects entry per seed")
    for seed, obj in zip(args.seeds, args.objects):
        base = sweep._base_config(args.adapter, seed, args.threads)
        full = resolve_data(base.data, data_options_for(base), seed=seed, cache_dir=base.cache_dir)
        bundle, tail = heldout_bundle(full, obj)
        for change in args.changes or ARMS[args.adapter]:
            folder = root / change / f"seed-{seed}"
            if (folder / "eval.json").exists():
                continue
            cfg = sweep._config(args.adapter, change, seed, args.threads, folder, bundle)
            t0 = time.time()
            res = train(cfg, data=bundle)
            t_train = round(time.time() - t0, 1)
            rec = sweep._write_eval(folder, cfg, bundle, res.model, change, seed, sweep.CHANGES[change][3], t_train)
            rec.update(heldout_object=obj, tail=tail.tolist(), train_pairs=len(bundle.train))
            (folder / "eval.json").write_text(json.dumps(rec))
            s = rec["summary"]
            print(f"[unseen] {args.adapter} {change} seed {seed} (object {obj} held out): trained {t_train:.0f}s; "
                  f"IR {s['IR']:.3f} IR@250 {s['IR@250']:.3f} mutual {s['num_mutual']:.1f}", flush=True)  # fmt: skip


def _sweep_tail(sweep_rec: dict[str, Any], obj: int, args: argparse.Namespace) -> np.ndarray:
    """``(V,)`` bool over the sweep's validation pairs: the pairs of object ``obj``."""
    from imatcher_core.experiments.datasets.resolve import resolve_data
    from imatcher_core.experiments.train.config import data_options_for

    base = sweep._base_config(args.adapter, int(sweep_rec["seed"]), 1)
    full = resolve_data(base.data, data_options_for(base), seed=int(sweep_rec["seed"]), cache_dir=base.cache_dir)
    return np.array(_object_ids(full.test)) == obj


def report(args: argparse.Namespace) -> None:
    s_name, i_name = ARMS[args.adapter]
    here = sweep._load(Path(args.root) / args.adapter)
    there = sweep._load(Path(args.sweep_root) / args.adapter)
    seeds = sorted(set(here.get(s_name, {})) & set(here.get(i_name, {})))
    if not seeds:
        raise SystemExit("no seed has both arms yet")
    objects = {s: here[i_name][s]["heldout_object"] for s in seeds}
    head = "| comparison | seeds | pairs per seed | " + " | ".join(lbl for _, lbl, _ in sweep.METRICS) + " |"
    lines = [f"**{args.adapter.upper()}: iMatcher ({i_name}) − Sinkhorn on a procedural object held out of training** "
             f"(seed → held-out object: {', '.join(f'{s} → {o}' for s, o in objects.items())}; quick preset; "
             "validation data only; 95 % CI: bootstrap over seeds and pairs; *n.s.*: the interval spans zero)",
             "", head, "|" + "---|" * (len(sweep.METRICS) + 3)]  # fmt: skip
    rows: list[tuple[str, dict[int, tuple[dict, dict, np.ndarray]]]] = []
    rows.append(("unseen object, all its frames", {s: (here[i_name][s], here[s_name][s], None) for s in seeds}))
    tails = {s: np.array(here[i_name][s]["tail"]) for s in seeds}
    rows.append(("unseen object, its last 20 % of frames", {s: (here[i_name][s], here[s_name][s], tails[s])
                                                            for s in seeds}))  # fmt: skip
    seen = [s for s in seeds if s in there.get(i_name, {}) and s in there.get(s_name, {})]
    if seen:
        masks = {s: _sweep_tail(there[i_name][s], objects[s], args) for s in seen}
        rows.append(("same pairs, object seen in training (the sweep's runs)",
                     {s: (there[i_name][s], there[s_name][s], masks[s]) for s in seen}))  # fmt: skip
    def effect(rec_i: dict, rec_s: dict, mask: np.ndarray | None, key: str) -> np.ndarray | None:
        a, b = sweep._values(rec_i, key), sweep._values(rec_s, key)
        if a is None or b is None:
            return None
        return a - b if mask is None else (a - b)[mask]

    for label, by_seed in rows:
        cells, n_pairs = [], set()
        for key, _, higher in sweep.METRICS:
            diffs = [d for args3 in by_seed.values() if (d := effect(*args3, key)) is not None]
            n_pairs.update(len(d) for d in diffs)
            cells.append(sweep.effect_cell(diffs, higher) if diffs else "–")
        pairs = "/".join(str(n) for n in sorted(n_pairs))
        lines.append(f"| {label} | {len(by_seed)} | {pairs} | " + " | ".join(cells) + " |")
    if seen:  # the same tail pairs in both rows, in the same order: a paired difference of the two effects
        cells = []
        for key, _, higher in sweep.METRICS:
            diffs = []
            for s in seen:
                unseen_d = effect(here[i_name][s], here[s_name][s], tails[s], key)
                seen_d = effect(there[i_name][s], there[s_name][s], masks[s], key)
                if unseen_d is not None and seen_d is not None and len(unseen_d) == len(seen_d):
                    diffs.append(unseen_d - seen_d)
            cells.append(sweep.effect_cell(diffs, higher) if diffs else "–")
        n_tail = int(tails[seen[0]].sum())
        row = f"| unseen − seen (the last two rows, paired) | {len(seen)} | {n_tail} | "
        lines.append(row + " | ".join(cells) + " |")
    lines += ["", "✓: iMatcher significantly better than Sinkhorn (last row: the iMatcher's advantage larger when "
              "the object was not seen), ✗: significantly worse."]  # fmt: skip
    text = "\n".join(lines) + "\n"
    if args.out:
        Path(args.out).write_text(text)
    print(text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--adapter", default="dcp", choices=list(ARMS))
    r.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    r.add_argument("--objects", type=int, nargs="+", default=[1, 2, 3], help="the held-out object of each seed")
    r.add_argument("--changes", nargs="+", default=None, choices=list(sweep.CHANGES),
                   help="the sweep changes to train (default: the adapter's two arms)")  # fmt: skip
    r.add_argument("--root", default="runs/unseen16")
    r.add_argument("--threads", type=int, default=1)
    q = sub.add_parser("report")
    q.add_argument("--adapter", default="dcp", choices=list(ARMS))
    q.add_argument("--root", default="runs/unseen16")
    q.add_argument("--sweep-root", default="runs/sweep16", help="the sweep's runs (the seen-object contrast)")
    q.add_argument("--out", default=None)
    args = p.parse_args(argv)
    run(args) if args.cmd == "run" else report(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
