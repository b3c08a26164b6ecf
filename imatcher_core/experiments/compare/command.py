"""``imatcher compare``: the A/B runner, Sinkhorn vs iMatcher inside the same model.

Both variants share everything but the matcher: the seed, the backbone's initial weights (built
under the same seed before the matcher is patched in; their fingerprints are checked and
reported), the training data and its order (same datasets object, same seeded per-epoch
permutation), the optimiser recipe and the test pairs. Each variant is trained (or loaded from a
previous run's ``model.pt``; an interrupted run resumes) and evaluated with
:func:`imatcher_core.experiments.evaluate.objects.evaluate`.

Without ``--data`` the built-in synthetic TUD-L-style set is used (generated once into the cache).
``--size quick`` (alias ``--quick``) shrinks clouds, set and epochs to finish in minutes on 2 CPU
cores, ``--size cpu`` is a larger CPU run (<= 15 min per arm on 2 cores, the paper's d), see
:func:`imatcher_core.experiments.train.config.size_presets` (each adapter's ``SIZES``); without one the paper's
preset is used (for GPUs).
``--ablation`` runs the paper's ablation rows (a)-(e) of the iMatcher next to the Sinkhorn.

Several seeds (``--seeds 0 1 2``): every arm is trained and evaluated once per seed, each seed's
arms from the same backbone weights (checked per seed); ``seed-<s>/`` holds that seed's complete
single-seed outputs (the layout below), so ``--load-dir`` and resuming work per seed (a
single-seed folder also serves as ``--load-dir`` for the seed it was run with). The top-level
``table.md`` gives mean ± std over seeds of every metric and the paired differences (each
iMatcher arm minus Sinkhorn, per test pair) with 95 % intervals from a bootstrap over seeds and
pairs (:func:`~..results.stats.seed_pair_bootstrap`) and the number of seeds favouring each arm;
``results.json`` keeps every seed's record (every per-pair value) and the pooled statistics;
``plots/`` shows the spread over seeds. One seed (``--seed N`` or ``--seeds N``) keeps the
single-seed layout.

Pose estimators (``--estimator``, both arms): ``default`` evaluates the iMatcher with the paper's
mutual top-1 selection + weighted Procrustes (score weights, ours) and the Sinkhorn arm with the
adapter's choice (ours; the paper gives no pose rule for the Sinkhorn arms; each adapter's
``DEFAULT_ESTIMATORS`` and README say which); ``mutual_top1`` or ``native``
puts both arms under one estimator for an A/B of the matcher alone. ``table.md`` (its header and
"Pose from" column) and ``results.json`` (``estimators``, each run's ``estimator``) say which ran.

Evaluation selection (``--selection``, ``--budget-ranking``; ours): what the mutual top-1 pairs and
the IR@n ranking use, the final S (``S``, the paper's, default), the iMatcher's tau-free dual softmax
(``dual_softmax``; the Sinkhorn arm keeps its S), or S after one row-then-column normalisation
(``balanced``; both arms, so the A/B stays like for like); see :mod:`..evaluate.objects`. ``results.json``
records them (``selection``, each result's ``settings``).

Per object: when the test pairs carry several object ids (TUD-L ``obj_id``; MVP-RG ``cat_label``),
``table.md`` ends with the A/B split by object (both arms' means and the paired difference with its
interval, per object; :mod:`..evaluate.breakdown`) and ``results.json`` keeps it (``breakdown``, and every
result's per-pair ``labels``).

Outputs (``--out``, default ``runs/compare-<adapter>-<time>/``): ``table.md``, ``results.json``
(every number, per-pair values and the exact configuration of each variant), ``plots/`` (IR vs.
number of correspondences, cumulative error curves, one registration picture per method) and
``train/<variant>/`` (each training run's logs and checkpoints). Every file is written atomically
(:mod:`..io.atomic`; a full disk leaves the previous file intact and the error names the file).

One compare writes a folder at a time (:func:`~..io.folders.folder_lock`; a multi-seed compare holds the
top folder and each ``seed-<s>/`` in turn). A folder holding a finished ``table.md`` / ``results.json``
is not tabulated again unless ``--overwrite`` (or ``--load-dir`` is that same folder: re-tabulating
its trainings); the old tables and plots are then moved to ``previous-<time>/``, and finished
trainings are reused. A single-seed compare never writes into a multi-seed folder.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

from ...plugin.layer import SELECTIONS
from ..argtypes import MAX_SEED, float_in, int_at_least, seed_value
from ..io.folders import OutputExistsError, folder_lock, move_aside, remove_stale
from ..train.build import build_patched_model
from ..train.command import add_data_arguments, add_model_arguments, config_from_args, size_of
from ..train.config import TrainConfig, size_presets
from .arms import compare_seed, variants
from .record import CompareResult
from .seeds import pool_seeds, seed_load_dir
from .thresholds import SceneRunOptions, add_scene_arguments, scene_run_options

__all__ = ["RESULT_FILES", "add_arguments", "compare", "run"]


def _check_load_dir(load_dir: str | Path | None, seeds: list[int]) -> None:
    """A ``--load-dir`` must be a compare folder: ``train/<variant>/model.pt`` (one seed) or ``seed-<s>/`` folders.

    What it lacks, a seed or an arm, is trained, with a warning naming it (:func:`_compare_seed`).
    """
    if load_dir is None:
        return
    root = Path(load_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"--load-dir {root}: no such folder")
    if not (root / "train").is_dir() and not any(p.is_dir() for p in root.glob("seed-*")):
        plain = (root / "model.pt").exists()
        hint = " (a train folder: pass its compare folder, the one holding train/)" if plain else ""
        raise ValueError(f"--load-dir {root}: not a compare folder, it has neither train/ nor seed-<s>/ folders "
                         f"(seeds asked: {seeds}){hint}")


def _check_size(size: str | None, quick: bool) -> str | None:
    if size is not None and size not in size_presets():
        raise ValueError(f"size must be one of {sorted(size_presets())} or None, got {size!r}")
    if quick and size not in (None, "quick"):
        raise ValueError(f"quick=True is size='quick'; it contradicts size={size!r}")
    return "quick" if quick else size


def _check_variants(base: TrainConfig, ablation: bool) -> None:
    """Build every variant's model once, before anything trains: a bad option fails now, not after an arm."""
    for label, _, cfg in variants(base, ablation):
        try:
            net, _ = build_patched_model(cfg)
        except (TypeError, ValueError) as err:
            raise type(err)(f"the {label} arm: {err}") from None
        del net


def _check_seeds(seeds: list[int] | tuple[int, ...] | None, default: int) -> list[int]:
    if seeds is None:
        return [int(default)]
    seeds = list(seeds)
    if not seeds or any(isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= MAX_SEED for s in seeds):
        raise ValueError(f"seeds must be a non-empty list of integers in [0, {MAX_SEED}], got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must not repeat, got {seeds!r}")
    return seeds


def compare(
    base: TrainConfig,
    *,
    seeds: list[int] | tuple[int, ...] | None = None,
    ablation: bool = False,
    out_dir: str | Path | None = None,
    load_dir: str | Path | None = None,
    eval_batch_size: int = 1,
    ir_threshold: float | None = None,
    quick: bool = False,
    size: str | None = None,
    plots: bool = True,
    selection: str = "S",
    budget_ranking: str | None = None,
    overwrite: bool = False,
    scene: SceneRunOptions | None = None,
) -> CompareResult:
    """Train (or load) and evaluate every variant of :func:`variants`; write table, JSON and plots.

    Args:
        base: the shared training configuration (its ``matcher``/``ablation``/``out_dir`` are
            replaced per variant, its ``seed`` per seed).
        seeds: training seeds; several: one complete A/B per seed in ``<out>/seed-<s>/`` and the
            pooled statistics at the top (see the module docstring). ``None``: ``base.seed``.
            One seed writes the single-seed layout.
        ablation: run the ablation rows (a)-(e) instead of the full iMatcher only.
        out_dir: output folder (default ``runs/compare-<adapter>-<time>``); re-running with the
            same folder resumes unfinished trainings and reuses finished ones.
        load_dir: a previous compare folder whose ``train/<variant>/model.pt`` are loaded instead
            of training (several seeds: ``<load_dir>/seed-<s>/train/<variant>/model.pt``). A seed or an
            arm it lacks is trained, with a warning naming it.
        eval_batch_size: pairs per forward pass at test time (1: true per-pair latency).
        ir_threshold: inlier radius of the IR (default per dataset, see :mod:`..evaluate.objects`).
        quick: the same as ``size="quick"`` (kept for compatibility).
        size: name of the size preset (:func:`~..train.config.size_presets`) the caller has applied to ``base``;
            only recorded (``None``: the adapter's paper preset).
        plots: draw ``plots/`` (False: tables and JSON only, e.g. in tests; the figures cost seconds each).
        selection: ``evaluate(selection=...)`` of the iMatcher variants (``"S"``, or ours
            ``"dual_softmax"`` or ``"balanced"``); the Sinkhorn variant is evaluated with ``"S"``
            unless it is ``"balanced"``.
        budget_ranking: ``evaluate(budget_ranking=...)`` of the iMatcher variants (None: as ``selection``),
            of every variant when ``"balanced"``.
        overwrite: tabulate afresh in a folder holding a finished ``table.md`` / ``results.json``: they
            and ``plots/`` are moved to ``<out>/previous-<time>/`` (finished trainings are reused). Not
            needed when ``load_dir`` is ``out_dir`` itself (re-tabulating its trainings).
        scene: the scene kinds' thresholds and pose estimator (:mod:`.thresholds`; default: its defaults).

    Raises:
        FolderInUseError: another run writes the output folder.
        OutputExistsError: the folder holds finished tables (without ``overwrite``), or a single-seed
            compare was pointed at a multi-seed folder.
    """
    size = _check_size(size, quick)
    seeds = _check_seeds(seeds, base.seed)
    _check_load_dir(load_dir, seeds)
    _check_variants(base, ablation)
    out = Path(out_dir or f"runs/compare-{base.adapter}-{time.strftime('%Y%m%d-%H%M%S')}")
    if len(seeds) == 1:  # a multi-seed load_dir serves its seed-<s>/ here too
        root = None if load_dir is None else Path(load_dir)
        if root is not None and ((root / f"seed-{seeds[0]}").is_dir() or not (root / "train").is_dir()):
            load_dir = root / f"seed-{seeds[0]}"  # a multi-seed folder (without that seed: trained, with a notice)
        with folder_lock(out, "imatcher compare"):
            _check_out(out, overwrite=overwrite, load_dir=load_dir, seeds=seeds)
            return compare_seed(replace(base, seed=seeds[0]), ablation=ablation, out_dir=out, load_dir=load_dir,
                                 eval_batch_size=eval_batch_size, ir_threshold=ir_threshold, size=size,
                                 plots=plots, selection=selection, budget_ranking=budget_ranking,
                                 overwrite=overwrite, scene=scene)  # fmt: skip
    t0 = time.time()
    with folder_lock(out, "imatcher compare"):
        seed_loads = {s: seed_load_dir(load_dir, s) for s in seeds}  # before the tables are moved aside
        _check_out(out, overwrite=overwrite, load_dir=load_dir, seeds=seeds)
        if plots:
            (out / "plots").mkdir(parents=True, exist_ok=True)
        per_seed: dict[int, CompareResult] = {}
        for s in seeds:
            print(f"[compare] seed {s} ({seeds.index(s) + 1} of {len(seeds)})", flush=True)
            with folder_lock(out / f"seed-{s}", "imatcher compare"):  # this run's own: its tables are re-made
                _check_out(out / f"seed-{s}", overwrite=True, load_dir=seed_loads[s], seeds=[s])
                per_seed[s] = compare_seed(replace(base, seed=s), ablation=ablation, out_dir=out / f"seed-{s}",
                                            load_dir=seed_loads[s], eval_batch_size=eval_batch_size,
                                            ir_threshold=ir_threshold, size=size, plots=plots, selection=selection,
                                            budget_ranking=budget_ranking, overwrite=overwrite,
                                           scene=scene)  # fmt: skip
        return pool_seeds(base, per_seed, out, ablation, size, time.time() - t0, plots)


#: The finished outputs of a compare folder, moved aside together when it is tabulated again.
RESULT_FILES = ["table.md", "results.json", "plots"]


def _is_multi_seed(out: Path) -> bool:
    """Whether ``out`` is (or is becoming) the folder of a multi-seed compare."""
    if any(out.glob("seed-*/results.json")) or any(out.glob("seed-*/train")):
        return True
    try:
        return "seeds" in json.loads((out / "results.json").read_text())
    except (OSError, ValueError, TypeError):
        return False


def _check_out(out: Path, *, overwrite: bool, load_dir: str | Path | None, seeds: list[int]) -> None:
    """Before a compare writes ``out``: refuse to replace finished tables, or move them aside.

    Raises:
        OutputExistsError: ``out`` holds a finished ``table.md`` / ``results.json`` and neither
            ``overwrite`` nor ``load_dir`` is ``out``; or one seed is asked into a multi-seed folder.
    """
    if len(seeds) == 1 and _is_multi_seed(out):
        raise OutputExistsError(
            f"{out} is the folder of a compare of several seeds (seed-<s>/ and the pooled table.md / results.json); "
            f"a single-seed compare there would replace its pooled tables: use --out {out / f'seed-{seeds[0]}'} "
            "(that seed's own folder) or a new --out")  # fmt: skip
    remove_stale(out, RESULT_FILES[:2], "a compare killed while writing them")
    found = [name for name in RESULT_FILES[:2] if (out / name).exists()]
    if not found:
        return
    same = load_dir is not None and Path(load_dir).resolve() == out.resolve()
    if not (overwrite or same):
        raise OutputExistsError(
            f"{out} holds the finished results of an earlier compare ({', '.join(found)}): use --overwrite to "
            f"tabulate afresh (they and plots/ are moved to {out}/previous-<time>/; finished trainings are reused), "
            f"--load-dir {out} to re-tabulate its trainings, or a new --out")  # fmt: skip
    move_aside(out, RESULT_FILES, "an earlier compare")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``imatcher compare`` (those of ``train`` but the matcher's)."""
    p.add_argument("--ablation", action="store_true", help="run the paper's ablation rows (a)-(e) of the iMatcher")
    p.add_argument("--seeds", type=seed_value, nargs="+", default=None, metavar="SEED",
                   help="several training seeds: one A/B per seed in <out>/seed-<s>/, mean ± std and paired CIs over "
                   "seeds and pairs at the top (overrides --seed; one seed keeps the single-seed layout)")
    p.add_argument("--out", default=None, help="output folder (default runs/compare-<adapter>-<time>)")
    p.add_argument("--overwrite", action="store_true",
                   help="tabulate afresh in an --out holding a finished table.md / results.json: they and plots/ are "
                   "moved to <out>/previous-<time>/ (finished trainings are reused); without it such a compare refuses")
    p.add_argument("--load-dir", default=None, help="a previous compare folder to load trained variants from "
                   "(several seeds: its seed-<s>/ per seed, also with one --seeds value); a seed or an arm it lacks is "
                   "trained, with a warning naming it")
    p.add_argument("--eval-batch-size", type=int_at_least(1), default=1)
    p.add_argument("--no-plots", action="store_true", help="write table.md and results.json only (no plots/)")
    p.add_argument("--ir-threshold", type=float_in(0.0), default=None,
                   help="inlier radius (default 0.1 TUD-L, 0.05 MVP)")
    p.add_argument("--selection", choices=SELECTIONS, default="S",
                   help="mutual top-1 pairs (pose, IR) on the final S (the paper, default), on the iMatcher's "
                   "tau-free dual softmax (ours), or on S normalised over rows then cols (balanced, ours, both arms)")
    p.add_argument("--budget-ranking", choices=SELECTIONS, default=None,
                   help="what ranks the IR@n budgets (default: as --selection)")
    add_scene_arguments(p)
    add_model_arguments(p)
    add_data_arguments(p)


def run(args: argparse.Namespace) -> int:
    """Run ``imatcher compare`` with parsed arguments; returns the exit status."""
    base = config_from_args(args, matcher="imatcher", ablation=None)
    result = compare(
        base, seeds=args.seeds, ablation=args.ablation, out_dir=args.out, load_dir=args.load_dir,
        eval_batch_size=args.eval_batch_size, ir_threshold=args.ir_threshold, size=size_of(args),
        plots=not args.no_plots, selection=args.selection, budget_ranking=args.budget_ranking,
        overwrite=args.overwrite, scene=scene_run_options(args),
    )  # fmt: skip
    print()
    print((result.out_dir / "table.md").read_text())
    parts = ["table.md", "results.json"] + (["plots/"] if not args.no_plots else [])
    parts += ["seed-<s>/"] if result.per_seed else []
    print(f"outputs: {result.out_dir} ({', '.join(parts)}); wall time {result.wall_time_s / 60:.1f} min")
    return 0
