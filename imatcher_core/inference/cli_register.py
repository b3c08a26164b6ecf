"""``imatcher register``: a trained model (a ``train`` or ``compare`` folder) on the user's own clouds.

``imatcher register SRC TGT --model RUN [--arm imatcher|sinkhorn|...] [--seed S] [--estimator ...] [--gt FILE]
[--out DIR]`` prints the 4×4 pose (source -> target), the number of correspondences kept with their score range
and the time; ``--out`` writes ``transform.txt``, ``correspondences.csv`` (rows of the input files) and
``registration.png``; ``--gt`` (a 4×4 text or ``.npy``) adds RRE / RTE and the inlier ratio (IR) of the kept
correspondences, and colours them in the picture. ``--batch LIST`` registers every ``SRC TGT [GT]`` line of a
text file (relative paths from the file's folder), with a progress bar and one results table (``--out``: one
``pair-<i>/`` folder per pair and ``results.md``).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..data.errors import format_error
from ..experiments.argtypes import float_in, seed_value
from ..experiments.io.atomic import atomic_write_text
from .readers import read_cloud, read_transform
from .registrar import ESTIMATORS, Registrar, Registration, load

__all__ = ["add_arguments", "inlier_mask", "pose_errors", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``imatcher register``."""
    p.add_argument("src", nargs="?", help="source cloud (.ply, .pcd, .npy, .npz, .xyz, .txt, .csv, KITTI .bin)")
    p.add_argument("tgt", nargs="?", help="target cloud (same formats); the pose maps the source onto it")
    p.add_argument("--model", required=True, metavar="RUN",
                   help="a folder of imatcher train (its model.pt) or imatcher compare (train/<arm>/model.pt)")
    p.add_argument("--arm", default=None, help="the arm of a compare folder: imatcher (default), sinkhorn, "
                   "imatcher-a..e (ablations); ignored for a train folder")
    p.add_argument("--seed", type=seed_value, default=None, help="the seed of a multi-seed compare folder")
    p.add_argument("--estimator", choices=ESTIMATORS, default="default",
                   help="the pose, as imatcher compare: default (the arm's), mutual_top1 or native")
    p.add_argument("--gt", default=None, metavar="FILE", help="ground-truth 4x4 (text or .npy): adds RRE, RTE, IR")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write transform.txt, correspondences.csv and registration.png there")
    p.add_argument("--batch", default=None, metavar="LIST", help="a text file of 'SRC TGT [GT]' lines to register")
    p.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda, cuda:1, ...")
    p.add_argument("--ir-threshold", type=float_in(0.0), default=None,
                   help="inlier radius of the IR with --gt (default: the training data's, e.g. 0.1 TUD-L units)")
    p.add_argument("--sampling-seed", type=seed_value, default=0,
                   help="seed of the random draw down to the training point counts")


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """``(RRE in degrees, RTE)`` of an estimate (:func:`imatcher_core.metrics.registration_errors`)."""
    from ..metrics import registration_errors

    err = registration_errors(torch.as_tensor(T_est, dtype=torch.float64)[None],
                              torch.as_tensor(T_gt, dtype=torch.float64)[None])  # fmt: skip
    return float(err["rre"][0]), float(err["rte"][0])


def inlier_mask(src: np.ndarray, tgt: np.ndarray, reg: Registration, T_gt: np.ndarray, radius: float) -> np.ndarray:
    """:math:`(C,)` bool: the kept correspondences whose residual under the GT is below ``radius``."""
    moved = src[reg.src_index] @ T_gt[:3, :3].T + T_gt[:3, 3]
    return np.linalg.norm(moved - tgt[reg.tgt_index], axis=1) < radius


def _ir_radius(registrar: Registrar, given: float | None) -> float:
    from ..experiments.evaluate.objects import DEFAULT_IR_THRESHOLD
    from ..experiments.evaluate.scenes import SCENE_IR_THRESHOLD

    return float(given if given is not None else {**DEFAULT_IR_THRESHOLD, **SCENE_IR_THRESHOLD}[registrar.plan.kind])


def _write_outputs(out: Path, src_path: str, tgt_path: str, src: np.ndarray, tgt: np.ndarray, reg: Registration,
                   inliers: np.ndarray | None, title: str) -> None:  # fmt: skip
    from .pictures import plot_registration_result

    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "transform.txt", "\n".join(" ".join(f"{v: .12f}" for v in row) for row in reg.transform)
                      + "\n")  # fmt: skip
    sampled = (f"the model saw {len(reg.src_used)} of the {len(src)} source and {len(reg.tgt_used)} of the {len(tgt)}"
               " target points" if (len(reg.src_used), len(reg.tgt_used)) != (len(src), len(tgt))
               else "the model saw every point")  # fmt: skip
    lines = [f"# indices are rows of the original input files ({src_path}, {tgt_path}); {sampled}; best first",
             "source_index,target_index,score" + (",inlier" if inliers is not None else "")]  # fmt: skip
    for k, (i, j, s) in enumerate(zip(reg.src_index, reg.tgt_index, reg.scores)):
        lines.append(f"{i},{j},{s:.6g}" + (f",{int(inliers[k])}" if inliers is not None else ""))
    atomic_write_text(out / "correspondences.csv", "\n".join(lines) + "\n")
    plot_registration_result(out / "registration.png", src, tgt, reg.transform, reg.src_index, reg.tgt_index,
                             inliers, title)  # fmt: skip


def _score_range(reg: Registration) -> str:
    return f"{reg.scores.min():.4g} .. {reg.scores.max():.4g}" if len(reg.scores) else "-"


def _register_one(registrar: Registrar, src_path: str, tgt_path: str, gt_path: str | None,
                  radius: float) -> tuple[Registration, dict[str, Any], np.ndarray, np.ndarray, np.ndarray | None]:
    """Read, register and measure one pair: ``(registration, row of numbers, src, tgt, inlier mask)``."""
    src, tgt = read_cloud(src_path), read_cloud(tgt_path)
    T_gt = read_transform(gt_path) if gt_path else None
    reg = registrar.register_pairs([(src.points, tgt.points)], [(src.normals, tgt.normals)],
                                   [(src_path, tgt_path)])[0]  # fmt: skip
    row: dict[str, Any] = {"source": src_path, "target": tgt_path, "correspondences": len(reg.scores),
                           "scores": _score_range(reg), "time_ms": reg.time_s * 1000.0}  # fmt: skip
    inliers = None
    if T_gt is not None:
        row["RRE"], row["RTE"] = pose_errors(reg.transform, T_gt)
        inliers = inlier_mask(src.points, tgt.points, reg, T_gt, radius)
        row["IR"] = float(inliers.mean()) if len(inliers) else 0.0
    return reg, row, src.points, tgt.points, inliers


def _describe(registrar: Registrar) -> str:
    cfg, plan = registrar.config, registrar.plan
    return (f"model: {registrar.model_path} ({cfg.adapter}, {cfg.matcher} arm, estimator {registrar.estimator}, "
            f"trained on {plan.kind} data; device {registrar.device})")


def _run_single(args: argparse.Namespace, registrar: Registrar) -> int:
    radius = _ir_radius(registrar, args.ir_threshold)
    reg, row, src, tgt, inliers = _register_one(registrar, args.src, args.tgt, args.gt, radius)
    for note in reg.notes:
        print(f"note: {note}")
    print("transform (source -> target):")
    for r in reg.transform:
        print("  " + " ".join(f"{v: .6f}" for v in r))
    print(f"correspondences kept: {row['correspondences']} (scores {row['scores']})")
    print(f"time: {row['time_ms']:.1f} ms (forward and pose)")
    if "RRE" in row:
        print(f"RRE {row['RRE']:.4f} deg, RTE {row['RTE']:.6g}, IR {row['IR']:.3f} (inlier radius {radius:g})")
    if args.out:
        title = f"{Path(args.src).name} -> {Path(args.tgt).name} ({registrar.config.adapter}, {registrar.arm})"
        if "RRE" in row:
            title += f": RRE {row['RRE']:.2f} deg, RTE {row['RTE']:.3g}, IR {row['IR']:.2f}"
        _write_outputs(Path(args.out), args.src, args.tgt, src, tgt, reg, inliers, title)
        print(f"wrote {args.out}/transform.txt, correspondences.csv, registration.png")
    return 0


def _batch_lines(path: Path) -> list[tuple[str, str, str | None]]:
    if not path.is_file():
        raise format_error(path, "no such batch list")
    pairs = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split("#", 1)[0].split()
        if not parts:
            continue
        if len(parts) not in (2, 3):
            raise format_error(path, f"line {number}: expected 'SRC TGT [GT]', got {len(parts)} field(s)")
        full = [str(p if Path(p).is_absolute() else path.parent / p) for p in parts]
        pairs.append((full[0], full[1], full[2] if len(full) == 3 else None))
    if not pairs:
        raise format_error(path, "no 'SRC TGT [GT]' line")
    return pairs


def _table(rows: list[dict[str, Any]]) -> str:
    keys = ["#", "source", "target", "correspondences", "scores", "time_ms"]
    keys += [k for k in ("RRE", "RTE", "IR") if any(k in r for r in rows)]
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for i, r in enumerate(rows):
        cells = []
        for k in keys:
            v = i if k == "#" else r.get(k, "")
            cells.append(f"{v:.4g}" if isinstance(v, float) and math.isfinite(v) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _run_batch(args: argparse.Namespace, registrar: Registrar) -> int:
    from tqdm.auto import tqdm

    radius = _ir_radius(registrar, args.ir_threshold)
    rows = []
    for i, (s, t, g) in enumerate(tqdm(_batch_lines(Path(args.batch)), desc="register", dynamic_ncols=True)):
        reg, row, src, tgt, inliers = _register_one(registrar, s, t, g, radius)
        rows.append(row)
        if args.out:
            _write_outputs(Path(args.out) / f"pair-{i}", s, t, src, tgt, reg, inliers, f"{Path(s).name} -> "
                           f"{Path(t).name}")  # fmt: skip
    table = _table(rows)
    print(table)
    if any("RRE" in r for r in rows):
        rre = [r["RRE"] for r in rows if "RRE" in r]
        print(f"mean RRE {np.mean(rre):.4f} deg over {len(rre)} pair(s) with a ground truth")
    if args.out:
        atomic_write_text(Path(args.out) / "results.md", table)
        print(f"wrote {args.out}/results.md and pair-<i>/ folders")
    return 0


def run(args: argparse.Namespace) -> int:
    """Run ``imatcher register`` with parsed arguments; returns the exit status."""
    if args.batch is None and (args.src is None or args.tgt is None):
        raise ValueError("give SRC and TGT, or --batch LIST")
    if args.batch is not None and args.src is not None:
        raise ValueError("give either SRC TGT or --batch LIST, not both")
    t0 = time.time()
    registrar = load(args.model, args.arm, seed=args.seed, device=args.device, estimator=args.estimator,
                     sampling_seed=args.sampling_seed)  # fmt: skip
    print(_describe(registrar))
    status = _run_batch(args, registrar) if args.batch else _run_single(args, registrar)
    print(f"wall time {time.time() - t0:.1f} s")
    return status
