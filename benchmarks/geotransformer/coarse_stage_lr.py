"""How fast does the mini GeoTransformer's coarse stage learn, per learning rate? (a CPU benchmark)

The coarse stage alone (the backbone's coarse branch, the superpoint descriptor and the geometric transformer),
trained by L_oc only (:func:`imatcher_geotransformer.overlap_circle_loss`) on the ``--size cpu`` training pairs of
``synthetic-3dmatch``, one pair per step, Adam (weight decay 1e-6, no decay of the rate), from one
initialisation per run. Every ``--every`` steps: upstream's PIR (the share of the ``num_correspondences`` best
superpoint pairs of the coarse matching whose patches overlap under the GT) on ``--test-pairs`` test pairs spread
over the 3DMatch-like test split, and on as many training pairs. The first row is the PIR of the untrained
stage; a last line gives the PIR of the hand-made multi-scale PPF histograms alone (no learning), the floor a
learned descriptor should clear.

    python benchmarks/geotransformer/coarse_stage_lr.py --lrs 1e-3 3e-4 1e-4 --steps 900 > coarse_stage_lr.md

One thread per run (``OMP_NUM_THREADS=1``); about 0.8 s per step on one core of a 2-core CPU.
"""

from __future__ import annotations

import argparse
import random
import time
from dataclasses import replace

import torch
from imatcher_geotransformer.loss import overlap_circle_loss
from imatcher_geotransformer.mini import MiniGeoTransformer, build_data_dict, superpoint_overlaps
from imatcher_geotransformer.mini_backbone import oriented_normals, superpoint_histograms
from imatcher_geotransformer.training import LOSSES, MODEL_CONFIGS, SIZES
from torch.nn import functional as F

from imatcher_core.experiments.datasets.options import DataOptions
from imatcher_core.experiments.datasets.resolve import resolve_data

CPU = SIZES["cpu"]


def _prepared(item, cfg):
    """``(data_dict, GT superpoint pairs (G, 2), overlaps (G,), reference superpoints)`` of one dataset item."""
    ref, src, transform = item["tgt"].float(), item["src"].float(), item["transform"].float()
    data = build_data_dict(ref, src, transform, cfg)
    lvl = cfg.fine_level
    n_f, n_c = int(data["lengths"][lvl][0]), int(data["lengths"][-1][0])
    fine, coarse = data["points"][lvl], data["points"][-1]
    pairs, overlaps = superpoint_overlaps(fine[:n_f], fine[n_f:], coarse[:n_c], coarse[n_c:], transform,
                                          cfg.ground_truth_matching_radius)  # fmt: skip
    return data, pairs, overlaps, n_c


def _coarse_features(net, data, n_c):
    feats = net.backbone(data["features"], data)[-1]
    points = data["points"][-1]
    ref, src = net.transformer(points[:n_c], points[n_c:], feats[:n_c], feats[n_c:])
    return F.normalize(ref, dim=1), F.normalize(src, dim=1)


def _pir(match, ref_feats, src_feats, pairs, overlaps) -> float:
    ones = torch.ones(ref_feats.shape[0], dtype=torch.bool), torch.ones(src_feats.shape[0], dtype=torch.bool)
    ref_i, src_i, _ = match(ref_feats, src_feats, *ones)
    overlap = torch.zeros(ref_feats.shape[0], src_feats.shape[0])
    overlap[pairs[:, 0], pairs[:, 1]] = overlaps
    return float((overlap[ref_i, src_i] > 0).float().mean())


@torch.no_grad()
def _mean_pir(net, prepared) -> float:
    net.eval()
    values = [_pir(net.coarse_matching, *_coarse_features(net, d, n), p, o) for d, p, o, n in prepared]
    net.train()
    return sum(values) / len(values)


def _descriptor(cfg, levels: list) -> torch.Tensor:
    """The square roots of the superpoints' PPF histograms of one cloud's levels (fine first)."""
    _, normals, _ = oriented_normals(levels[0], cfg.num_neighbors)
    return superpoint_histograms(levels, normals, cfg).sqrt()


@torch.no_grad()
def _histogram_pir(net, prepared) -> float:
    """PIR of the superpoints' PPF histograms alone (unit square roots: the Hellinger distance)."""
    cfg, values = net.config, []
    for data, pairs, overlaps, _ in prepared:
        points, lengths = data["points"][cfg.fine_level:], data["lengths"][cfg.fine_level:]
        ref = _descriptor(cfg, [p[: int(n[0])] for p, n in zip(points, lengths)])
        src = _descriptor(cfg, [p[int(n[0]):] for p, n in zip(points, lengths)])
        values.append(_pir(net.coarse_matching, F.normalize(ref, dim=1), F.normalize(src, dim=1), pairs, overlaps))
    return sum(values) / len(values)


def _spread(n_items: int, count: int) -> list[int]:
    return list(range(0, n_items, max(1, n_items // count)))[:count]


def run_one(lr: float, steps: int, every: int, train_set, train_eval, test_eval, cfg) -> list[tuple[int, float, float]]:
    """``[(step, test PIR, train PIR)]`` of one learning rate."""
    torch.manual_seed(0)
    order_rng = random.Random(0)
    net = MiniGeoTransformer(cfg).train()
    opt = torch.optim.Adam(net.parameters(), lr=lr, weight_decay=1e-6)
    rows = [(0, _mean_pir(net, test_eval), _mean_pir(net, train_eval))]
    order: list[int] = []
    for step in range(1, steps + 1):
        if not order:
            order = list(range(len(train_set)))
            order_rng.shuffle(order)
        data, pairs, overlaps, n_c = _prepared(train_set[order.pop()], cfg)
        ref, src = _coarse_features(net, data, n_c)
        loss = overlap_circle_loss({"ref_feats_c": ref, "src_feats_c": src, "gt_node_corr_indices": pairs,
                                    "gt_node_corr_overlaps": overlaps}, **vars(LOSSES["3dmatch"]))  # fmt: skip
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % every == 0:
            rows.append((step, _mean_pir(net, test_eval), _mean_pir(net, train_eval)))
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--lrs", type=float, nargs="+", default=[1e-3, 3e-4, 1e-4])
    p.add_argument("--steps", type=int, default=900)
    p.add_argument("--every", type=int, default=300)
    p.add_argument("--test-pairs", type=int, default=20)
    args = p.parse_args()
    torch.set_num_threads(1)
    cfg = replace(MODEL_CONFIGS["3dmatch"], **CPU["train"]["model_overrides"])
    data = CPU["data"]
    opts = DataOptions(scene_point_limit=data["scene_point_limit"], synth_scene_rooms=data["synth_scene_rooms"],
                       synth_scene_fragments=data["synth_scene_fragments"])  # fmt: skip
    bundle = resolve_data("synthetic-3dmatch", opts, seed=0)
    test_eval = [_prepared(bundle.test[i], cfg) for i in _spread(len(bundle.test), args.test_pairs)]
    train_eval = [_prepared(bundle.train[i], cfg) for i in _spread(len(bundle.train), args.test_pairs)]
    print(f"# Coarse stage alone (L_oc), `--size cpu` settings: test PIR (train PIR), {args.test_pairs} pairs each\n")
    results = {}
    for lr in args.lrs:
        t0 = time.perf_counter()
        results[lr] = run_one(lr, args.steps, args.every, bundle.train, train_eval, test_eval, cfg)
        print(f"<!-- lr {lr:g}: {(time.perf_counter() - t0) / args.steps:.2f} s per step -->")
    print("| step | " + " | ".join(f"Adam {lr:g}" for lr in args.lrs) + " |")
    print("|---:|" + "---:|" * len(args.lrs))
    for i, (step, *_) in enumerate(results[args.lrs[0]]):
        cells = [f"{rows[i][1]:.3f} ({rows[i][2]:.3f})" for rows in results.values()]
        print(f"| {step} | " + " | ".join(cells) + " |")
    net = MiniGeoTransformer(cfg)
    print(f"\nPPF histograms alone (no learning): test PIR {_histogram_pir(net, test_eval):.3f}")


if __name__ == "__main__":
    main()
