"""Markdown tables with the paper's "Improvement (%)" rows, paired statistics, and the comparison figures.

Paired differences (iMatcher arm minus Sinkhorn, on the same test pairs) get 95 % bootstrap
intervals: over pairs for one seed (:func:`paired_stats`), over seeds and pairs for several
(:func:`seed_pair_bootstrap`, :func:`seed_paired_stats`); an interval that contains zero is
reported as "not significant", and one over fewer than :data:`MIN_PAIRS` finite pairs as "too few
pairs" (ours: a percentile bootstrap over so few pairs covers far less than 95 %, and over one pair
its interval has zero width).

Figures are drawn on ``matplotlib.figure.Figure`` objects with the Agg canvas (no pyplot state,
no global backend switch), so this works headless and inside other programs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import atomic_write
from .evaluate import EvalResult
from .scene_metrics import SCENE_COLUMNS

__all__ = [
    "METRICS",
    "MIN_PAIRS",
    "improvement",
    "markdown_table",
    "paired_stats",
    "paired_table",
    "plot_cumulative_errors",
    "plot_ir_vs_correspondences",
    "plot_registration",
    "save_figure",
    "seed_pair_bootstrap",
    "seed_paired_stats",
    "seed_paired_table",
    "seed_table",
    "verdict",
]

#: The columns next to the IR in every table: IR of the n best-scoring entries and the number of
#: mutual top-1 pairs (no better direction: its "Improvement" cell is left empty).
_IR_COLUMNS: list[tuple[str, str, bool | None, str]] = [
    ("IR", "IR ↑", True, "{:.3f}"),
    ("IR@250", "IR@250 ↑", True, "{:.3f}"),
    ("IR@500", "IR@500 ↑", True, "{:.3f}"),
    ("IR@1000", "IR@1000 ↑", True, "{:.3f}"),
    ("num_mutual", "mutual pairs", None, "{:.1f}"),
]

#: (summary key, column header, higher is better (None: neither), format) per dataset kind.
METRICS: dict[str, list[tuple[str, str, bool | None, str]]] = {
    "tudl": [
        *_IR_COLUMNS,
        ("RRE", "RRE (°) ↓", False, "{:.2f}"),
        ("RRE_median", "RRE median (°) ↓", False, "{:.2f}"),
        ("RTE_cm", "RTE (cm) ↓", False, "{:.2f}"),
        ("DR/mAP_R@5", "mAP 5°", True, "{:.2f}"),
        ("DR/mAP_R@10", "mAP 10°", True, "{:.2f}"),
        ("DR/mAP_R@20", "mAP 20°", True, "{:.2f}"),
        ("DR/mAP_t@1cm", "mAP 1cm (DR)", True, "{:.2f}"),
        ("DR/mAP_t@2cm", "mAP 2cm (DR)", True, "{:.2f}"),
        ("DR/mAP_t@5cm", "mAP 5cm (DR)", True, "{:.2f}"),
        ("EU/mAP_t@1cm", "mAP 1cm (Eucl.)", True, "{:.2f}"),
        ("EU/mAP_t@2cm", "mAP 2cm (Eucl.)", True, "{:.2f}"),
        ("EU/mAP_t@5cm", "mAP 5cm (Eucl.)", True, "{:.2f}"),
        ("RR", "RR ↑", True, "{:.2f}"),
        ("fallback_poses", "fallback poses", None, "{:.0f}"),
        ("time_ms", "Time/pair (ms) ↓", False, "{:.1f}"),
    ],
    "mvp": [
        *_IR_COLUMNS,
        ("RRE", "RRE (°) ↓", False, "{:.2f}"),
        ("RRE_median", "RRE median (°) ↓", False, "{:.2f}"),
        ("RTE", "RTE ↓", False, "{:.4f}"),
        ("L_RMSE", "L_RMSE ↓", False, "{:.4f}"),
        ("RR", "RR ↑", True, "{:.2f}"),
        ("fallback_poses", "fallback poses", None, "{:.0f}"),
        ("time_ms", "Time/pair (ms) ↓", False, "{:.1f}"),
    ],
}

#: Scene-level kinds (3DMatch, KITTI; :mod:`.scene_eval`): FMR, IR, IR@n, RR, RRE, RTE.
_SCENE_COLUMNS = SCENE_COLUMNS
METRICS["3dmatch"] = _SCENE_COLUMNS
METRICS["kitti"] = _SCENE_COLUMNS


#: The fewest finite paired differences (over all seeds) an interval is given a verdict for.
MIN_PAIRS = 10


def improvement(base: float, new: float, higher_is_better: bool) -> float:
    """Relative improvement of ``new`` over ``base`` in percent (positive = better), as the paper's rows.

    ``(new - base) / |base|`` for higher-is-better metrics, ``(base - new) / |base|`` otherwise;
    NaN when ``base`` is 0 (unless both are 0: 0) or either is not finite.
    """
    if not (math.isfinite(base) and math.isfinite(new)):
        return float("nan")
    if base == 0:
        return 0.0 if new == 0 else float("nan")
    delta = (new - base) if higher_is_better else (base - new)
    return 100.0 * delta / abs(base)


def _fmt(value: float | None, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–" if value is None or math.isnan(value) else "inf"
    return fmt.format(value)


def markdown_table(results: Sequence[EvalResult], baseline: str | None = None, kind: str | None = None) -> str:
    """One row per method, then one "Improvement (%)" row per non-baseline method.

    When the results say which pose estimator they used (``settings["estimator_label"]``, set by
    :func:`~.evaluate.evaluate`), a "Pose from" column after the method names it.

    Args:
        results: the evaluated methods (the first one is the baseline unless ``baseline`` names it).
        baseline: name of the reference method.
        kind: ``"tudl"``/``"mvp"`` (default: the first result's).
    """
    if not results:
        raise ValueError("no results to tabulate")
    kind = kind or results[0].kind
    cols = METRICS[kind]
    base = next((r for r in results if r.name == baseline), results[0])
    pose = any(r.settings.get("estimator_label") for r in results)
    head, rule = ("| Method | Pose from | ", "|---|---|") if pose else ("| Method | ", "|---|")
    lines = [head + " | ".join(c[1] for c in cols) + " |", rule + "---:|" * len(cols)]
    for r in results:
        label = f"{r.settings.get('estimator_label') or '–'} | " if pose else ""
        lines.append(f"| {r.name} | {label}" + " | ".join(_fmt(r.summary.get(k), f) for k, _, _, f in cols) + " |")
    for r in results:
        if r is base:
            continue
        cells = []
        for key, _, higher, _ in cols:
            if higher is None:
                cells.append("–")
                continue
            imp = improvement(base.summary.get(key, float("nan")), r.summary.get(key, float("nan")), higher)
            cells.append("–" if math.isnan(imp) else f"{imp:+.1f}")
        label = "Improvement (%)" if len(results) == 2 else f"Improvement (%) {r.name} vs {base.name}"
        lines.append(f"| *{label}* | " + ("| " if pose else "") + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


_PAIRED_IR = [("ir", "IR", True), ("ir@250", "IR@250", True), ("ir@500", "IR@500", True),
              ("ir@1000", "IR@1000", True), ("num_mutual", "mutual pairs", None)]

#: Per-pair values compared pairwise: (per_pair key, label, higher is better; None: neither, then the
#: "better"/"worse" shares count pairs with more/fewer). Keys a result lacks are skipped.
PAIRED: dict[str, list[tuple[str, str, bool | None]]] = {
    "tudl": [*_PAIRED_IR, ("rre", "RRE (°)", False), ("tudl_trans_cm", "RTE (cm)", False)],
    "mvp": [*_PAIRED_IR, ("rre", "RRE (°)", False), ("rte", "RTE", False), ("l_rmse", "L_RMSE", False)],
}
_PAIRED_SCENE: list[tuple[str, str, bool | None]] = [
    ("fmr", "FMR", True), ("ir", "IR", True),
    *[(f"ir@{n}", f"IR@{n}", True) for n in (250, 500, 1000, 2500, 5000)],
    ("num_corr", "correspondences", None), ("rr", "RR", True), ("rre", "RRE (°)", False), ("rte", "RTE (m)", False),
    ("ir_gtc", "IR, GT patches", True), ("ir@250_gtc", "IR@250, GT patches", True),
    ("fmr_gtc", "FMR, GT patches", True), ("rre_gtc", "RRE, GT patches (°)", False),
]
_SCENE_KINDS = ("3dmatch", "kitti")
_SCENE_NOTE = ("\ncorrespondences has no better direction: its \"better\" / \"worse\" columns count pairs with more / "
               "fewer. IR@n: the n best-scoring correspondences, all of them when a pair has fewer.\n")
PAIRED["3dmatch"] = _PAIRED_SCENE
PAIRED["kitti"] = _PAIRED_SCENE


def seed_pair_bootstrap(diffs: Sequence[np.ndarray], n_boot: int = 2000, seed: int = 0) -> dict[str, float]:
    """Two-level (hierarchical) bootstrap of a mean paired difference over seeds and test pairs.

    Each replicate draws the seeds with replacement, then, independently for every drawn seed, that
    seed's pairs with replacement; its statistic is the mean over the drawn seeds of the mean over
    their drawn pairs. The point estimate weighs the seeds equally: the mean of the per-seed means.
    The interval is the 2.5 / 97.5 percentiles of the replicates. Both sources of variation (which
    seeds, which pairs) are in the interval. With one seed no seed is drawn and the replicates are
    exactly :func:`paired_stats`' bootstrap over pairs (same draws for the same ``seed``).

    Args:
        diffs: one 1-D array per training seed: the per-pair differences (new - base) on that seed's
            test pairs. Non-finite entries (failed estimates) are dropped; a seed left empty is dropped.
        n_boot: bootstrap replicates (>= 1).
        seed: seed of the resampling.

    Returns:
        ``{"mean", "lo", "hi", "seeds", "pairs"}`` (``seeds``: used seeds, ``pairs``: their pairs in
        all); NaN statistics when no finite difference is left.
    """
    if isinstance(n_boot, bool) or not isinstance(n_boot, int) or n_boot < 1:
        raise ValueError(f"n_boot must be an integer >= 1, got {n_boot!r}")
    if isinstance(diffs, np.ndarray) and diffs.ndim == 1:
        raise ValueError("diffs must be a list of per-seed 1-D arrays, got one 1-D array (wrap it: [d])")
    kept = []
    for i, d in enumerate(diffs):
        a = np.asarray(d, dtype=np.float64)
        if a.ndim != 1:
            raise ValueError(f"diffs[{i}] must be 1-D (the per-pair differences of one seed), got shape {a.shape}")
        a = a[np.isfinite(a)]
        if len(a):
            kept.append(a)
    nan = float("nan")
    if not kept:
        return {"mean": nan, "lo": nan, "hi": nan, "seeds": 0, "pairs": 0}
    rng = np.random.default_rng(seed)
    n_seeds = len(kept)
    # which seed fills each of the n_seeds slots of each replicate (one seed: always it, no draw)
    slots = rng.integers(0, n_seeds, size=(n_boot, n_seeds)) if n_seeds > 1 else np.zeros((n_boot, 1), dtype=np.int64)
    slot_means = np.empty(slots.shape, dtype=np.float64)
    for i, a in enumerate(kept):
        where = slots == i
        count = int(where.sum())
        if count:
            slot_means[where] = a[rng.integers(0, len(a), size=(count, len(a)))].mean(axis=1)
    reps = slot_means.mean(axis=1)
    lo, hi = np.percentile(reps, [2.5, 97.5])
    mean = float(np.mean([a.mean() for a in kept]))
    return {"mean": mean, "lo": float(lo), "hi": float(hi), "seeds": n_seeds, "pairs": int(sum(len(a) for a in kept))}


def _paired_diffs(base: EvalResult, new: EvalResult, key: str) -> np.ndarray:
    """``new - base`` per test pair, NaN where either is not finite."""
    a = np.asarray(base.per_pair[key], dtype=np.float64)
    b = np.asarray(new.per_pair[key], dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"{new.name!r} and {base.name!r} have {len(b)} and {len(a)} pairs of {key!r}: not paired")
    return np.where(np.isfinite(a) & np.isfinite(b), b - a, np.nan)


def _shares(d: np.ndarray, higher_is_better: bool | None) -> tuple[float, float]:
    """Shares of the finite differences that favour ``new`` / the base (more / fewer when no direction)."""
    d = d[np.isfinite(d)]
    if not len(d):
        return float("nan"), float("nan")
    up, down = float((d > 0).mean()), float((d < 0).mean())
    return (down, up) if higher_is_better is False else (up, down)


def verdict(lo: float, hi: float, higher_is_better: bool | None, new: str = "new", base: str = "base",
            pairs: int | None = None) -> str:  # fmt: skip
    """Who the interval ``[lo, hi]`` favours.

    ``"too few pairs (n < MIN_PAIRS)"`` when ``pairs`` (the finite differences behind it, None: not
    checked) is below :data:`MIN_PAIRS`; ``"not significant"`` when it contains 0 (or is NaN).
    """
    if pairs is not None and pairs < MIN_PAIRS:
        return f"too few pairs ({pairs} < {MIN_PAIRS})"
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo <= 0.0 <= hi:
        return "not significant"
    if higher_is_better is None:
        return f"significant: {new} has {'more' if lo > 0 else 'fewer'}"
    return f"significant: {new if (lo > 0) == higher_is_better else base} better"


def _significant(st: dict[str, Any], higher_is_better: bool | None) -> bool:
    """Whether a :func:`seed_pair_bootstrap` result gets a verdict for one arm (enough pairs, 0 outside)."""
    return verdict(st["lo"], st["hi"], higher_is_better, pairs=st["pairs"]).startswith("significant")


def paired_stats(base: EvalResult, new: EvalResult, key: str, higher_is_better: bool | None,
                 resamples: int = 2000, seed: int = 0) -> dict[str, Any]:  # fmt: skip
    """Paired comparison over the same test pairs.

    The mean of ``new - base``, a 95 % bootstrap interval (seeded, over pairs:
    :func:`seed_pair_bootstrap` with one seed), whether it is significant (the interval excludes 0,
    :func:`verdict`), and the share of pairs where ``new`` is better / worse (ties excluded; more /
    fewer when ``higher_is_better`` is None).

    Non-finite values (failed estimates, undefined IR@n) are dropped pairwise.
    """
    d = _paired_diffs(base, new, key)
    st = seed_pair_bootstrap([d], n_boot=resamples, seed=seed)
    better, worse = _shares(d, higher_is_better)
    return {"pairs": st["pairs"], "mean_diff": st["mean"], "ci_low": st["lo"], "ci_high": st["hi"],
            "significant": _significant(st, higher_is_better),
            "better": better, "worse": worse}  # fmt: skip


def _arrow(higher: bool | None) -> str:
    return "" if higher is None else (" ↑" if higher else " ↓")


def _pct(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{100 * x:.0f}%"


def _diff_cells(st: dict[str, Any], higher: bool | None, new: str, base: str) -> str:
    """``mean diff. | [lo, hi] | verdict`` cells; dashes and "no pairs" when no pair had finite values."""
    if not st["pairs"]:
        return "– | – | no pairs"
    return (f"{st['mean_diff']:+.3f} | [{st['ci_low']:+.3f}, {st['ci_high']:+.3f}] | "
            f"{verdict(st['ci_low'], st['ci_high'], higher, new, base, st['pairs'])}")  # fmt: skip


def _has(results: Sequence[EvalResult], key: str) -> bool:
    return all(key in r.per_pair for r in results)


def paired_table(results: Sequence[EvalResult], baseline: str | None = None) -> str:
    """Markdown: per-pair differences of each method against the baseline on the same test pairs."""
    base = next((r for r in results if r.name == baseline), results[0])
    lines = ["| Comparison | Metric | mean diff. | 95% CI (bootstrap) | verdict | pairs better | pairs worse |",
             "|---|---|---:|---:|---|---:|---:|"]  # fmt: skip
    for r in results:
        if r is base:
            continue
        for key, label, higher in PAIRED[base.kind]:
            if not _has([base, r], key):
                continue
            st = paired_stats(base, r, key, higher)
            cells = _diff_cells(st, higher, r.name, base.name)
            lines.append(f"| {r.name} − {base.name} | {label}{_arrow(higher)} | {cells} | {_pct(st['better'])} | "
                         f"{_pct(st['worse'])} |")  # fmt: skip
    note = ("\nmutual pairs has no better direction: its \"better\" / \"worse\" columns count pairs with more / "
            "fewer. IR@n is left out of a pair whose matrix has fewer than n entries.\n")
    return "\n".join(lines) + "\n" + (_SCENE_NOTE if base.kind in _SCENE_KINDS else note)


# ------------------------------------------------------------------------------------ several seeds


def _by_name(per_seed: Sequence[Sequence[EvalResult]]) -> tuple[list[str], list[dict[str, EvalResult]]]:
    if not per_seed or not per_seed[0]:
        raise ValueError("per_seed must hold one non-empty list of results per seed")
    names = [r.name for r in per_seed[0]]
    maps = []
    for i, rs in enumerate(per_seed):
        if [r.name for r in rs] != names:
            raise ValueError(f"per_seed[{i}] has methods {[r.name for r in rs]}, expected {names}")
        maps.append({r.name: r for r in rs})
    return names, maps


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=np.float64)
    if not len(v):
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


def seed_summary(per_seed: Sequence[Sequence[EvalResult]]) -> dict[str, dict[str, dict[str, Any]]]:
    """Per method and summary key: ``{"mean", "std", "values"}`` over seeds (sample std, ddof 1)."""
    names, maps = _by_name(per_seed)
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for name in names:
        keys = sorted(set().union(*(m[name].summary for m in maps)))
        out[name] = {}
        for key in keys:
            vals = [float(m[name].summary.get(key, float("nan"))) for m in maps]
            mean, std = _mean_std(vals)
            out[name][key] = {"mean": mean, "std": std, "values": [v if math.isfinite(v) else None for v in vals]}
    return out


def seed_table(per_seed: Sequence[Sequence[EvalResult]], baseline: str | None = None) -> str:
    """Markdown: mean ± std over seeds of every column of :func:`markdown_table`, one row per method.

    Then one "Improvement (%)" row per non-baseline method, computed from the means.

    Args:
        per_seed: one list of results per seed, the same methods in the same order.
        baseline: name of the reference method (default: the first).
    """
    names, maps = _by_name(per_seed)
    first = maps[0][names[0]]
    cols = METRICS[first.kind]
    stats = seed_summary(per_seed)
    base = baseline if baseline in names else names[0]
    pose = any(m[n].settings.get("estimator_label") for m in maps for n in names)
    head, rule = ("| Method | Pose from | ", "|---|---|") if pose else ("| Method | ", "|---|")
    lines = [head + " | ".join(c[1] for c in cols) + " |", rule + "---:|" * len(cols)]

    def cell(name: str, key: str, fmt: str) -> str:
        st = stats[name].get(key)
        if st is None or not math.isfinite(st["mean"]):
            return "–"
        return f"{_fmt(st['mean'], fmt)} ± {_fmt(st['std'], fmt)}"

    for name in names:
        label = f"{maps[0][name].settings.get('estimator_label') or '–'} | " if pose else ""
        lines.append(f"| {name} | {label}" + " | ".join(cell(name, k, f) for k, _, _, f in cols) + " |")
    for name in names:
        if name == base:
            continue
        cells = []
        for key, _, higher, _ in cols:
            b, n = stats[base].get(key), stats[name].get(key)
            ok = higher is not None and b is not None and n is not None
            imp = improvement(b["mean"], n["mean"], bool(higher)) if ok else float("nan")
            cells.append("–" if math.isnan(imp) else f"{imp:+.1f}")
        label = "Improvement (%) of the means" if len(names) == 2 else f"Improvement (%) {name} vs {base}"
        lines.append(f"| *{label}* | " + ("| " if pose else "") + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def seed_paired_stats(per_seed_base: Sequence[EvalResult], per_seed_new: Sequence[EvalResult], key: str,
                      higher_is_better: bool | None, resamples: int = 2000,
                      seed: int = 0) -> dict[str, Any]:  # fmt: skip
    """Paired comparison over several seeds: :func:`seed_pair_bootstrap` of the per-pair differences.

    Also the number of seeds whose mean difference favours ``new`` / the base / neither (``seeds_new``,
    ``seeds_base``, ``seeds_tied``; for a metric without a better direction: more / fewer), the
    per-seed mean differences and the pooled shares of better / worse pairs.
    """
    if len(per_seed_base) != len(per_seed_new):
        raise ValueError(f"{len(per_seed_base)} seeds of the baseline but {len(per_seed_new)} of the other arm")
    diffs = [_paired_diffs(b, n, key) for b, n in zip(per_seed_base, per_seed_new)]
    st = seed_pair_bootstrap(diffs, n_boot=resamples, seed=seed)
    seed_means = [float(np.mean(d[np.isfinite(d)])) if np.isfinite(d).any() else float("nan") for d in diffs]
    sign = -1.0 if higher_is_better is False else 1.0
    favour = [sign * m for m in seed_means if math.isfinite(m)]
    better, worse = _shares(np.concatenate(diffs) if diffs else np.zeros(0), higher_is_better)
    return {"seeds": st["seeds"], "pairs": st["pairs"], "mean_diff": st["mean"], "ci_low": st["lo"],
            "ci_high": st["hi"],
            "significant": _significant(st, higher_is_better),
            "seed_mean_diffs": [m if math.isfinite(m) else None for m in seed_means],
            "seeds_new": sum(f > 0 for f in favour), "seeds_base": sum(f < 0 for f in favour),
            "seeds_tied": sum(f == 0 for f in favour), "better": better, "worse": worse}  # fmt: skip


def seed_paired_table(per_seed: Sequence[Sequence[EvalResult]], baseline: str | None = None) -> str:
    """Markdown: paired differences of each method against the baseline, pooled over seeds and pairs.

    95 % intervals from :func:`seed_pair_bootstrap`; "seeds favouring" counts the seeds whose mean
    difference favours each arm (for mutual pairs: more / fewer).
    """
    names, maps = _by_name(per_seed)
    base = baseline if baseline in names else names[0]
    kind = maps[0][base].kind
    lines = [f"| Comparison | Metric | mean diff. | 95% CI (seeds × pairs bootstrap) | verdict "
             f"| seeds favouring the arm | seeds favouring {base} | pairs better | pairs worse |",
             "|---|---|---:|---:|---|---:|---:|---:|---:|"]  # fmt: skip
    for name in names:
        if name == base:
            continue
        bs, ns = [m[base] for m in maps], [m[name] for m in maps]
        for key, label, higher in PAIRED[kind]:
            if not _has(bs + ns, key):
                continue
            st = seed_paired_stats(bs, ns, key, higher)
            lines.append(f"| {name} − {base} | {label}{_arrow(higher)} | {_diff_cells(st, higher, name, base)} | "
                         f"{st['seeds_new']}/{st['seeds']} | {st['seeds_base']}/{st['seeds']} | "
                         f"{_pct(st['better'])} | {_pct(st['worse'])} |")  # fmt: skip
    note = ("\nmutual pairs has no better direction: its \"favouring\" / \"better\" / \"worse\" columns count more "
            "(first) / fewer (second). IR@n is left out of a pair whose matrix has fewer than n entries.\n")
    return "\n".join(lines) + "\n" + (_SCENE_NOTE if kind in _SCENE_KINDS else note)


def save_figure(fig: Any, path: str | Path, dpi: int = 130) -> Path:
    """Save the matplotlib figure ``fig`` to ``path`` atomically (its format from the suffix; :mod:`.atomic`)."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    return atomic_write(path, lambda fh: fig.savefig(fh, format=fmt, dpi=dpi))


def _figure(width: float, height: float, **kwargs: Any):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), **kwargs)
    FigureCanvasAgg(fig)
    return fig


def _groups(results: Sequence[EvalResult] | Sequence[Sequence[EvalResult]]) -> list[tuple[str, list[EvalResult]]]:
    """``(method, its results over seeds)``: from one seed's results or one list of results per seed."""
    if not results:
        raise ValueError("no results to plot")
    if isinstance(results[0], EvalResult):
        return [(r.name, [r]) for r in results]  # type: ignore[list-item]
    names, maps = _by_name(results)  # type: ignore[arg-type]
    return [(name, [m[name] for m in maps]) for name in names]


def plot_ir_vs_correspondences(results: Sequence[EvalResult] | Sequence[Sequence[EvalResult]],
                               path: str | Path) -> Path:  # fmt: skip
    """Inlier ratio against the number of correspondences kept (the paper's figure).

    ``results``: one seed's methods (one line each), or one list of methods per seed (the mean
    over seeds as a line, the min-max range over seeds as a band, at the counts every seed has).
    """
    groups = _groups(results)
    fig = _figure(5.0, 3.6, layout="constrained")
    ax = fig.add_subplot()
    for name, rs in groups:
        ks = sorted(set.intersection(*(set(r.ir_vs_k) for r in rs)))
        if not ks:
            continue
        values = np.asarray([[r.ir_vs_k[k] for k in ks] for r in rs], dtype=np.float64)  # (seeds, ks)
        label = name if len(rs) == 1 else f"{name} (mean, min-max of {len(rs)} seeds)"
        (line,) = ax.plot(ks, values.mean(axis=0), marker="o", label=label)
        if len(rs) > 1:
            ax.fill_between(ks, values.min(axis=0), values.max(axis=0), color=line.get_color(), alpha=0.2)
    ax.set_xscale("log")
    ks_all = sorted({k for _, rs in groups for r in rs for k in r.ir_vs_k})
    if ks_all:
        ax.set_xticks(ks_all, [str(k) for k in ks_all])
        ax.xaxis.set_minor_formatter("")
    ax.set_xlabel("number of correspondences kept (top-scoring)")
    ax.set_ylabel("inlier ratio")
    thr = groups[0][1][0].settings.get("ir_threshold")
    ax.set_title(f"Inlier ratio vs. correspondences (radius {thr})" if thr is not None else "Inlier ratio")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7 if len(groups[0][1]) > 1 else None)
    return save_figure(fig, path)


def _cdf(ax, values: Sequence[float], label: str | None, xmax: float, **style: Any) -> None:
    v = np.sort(np.asarray(values, dtype=np.float64))
    v = np.where(np.isfinite(v), v, np.inf)
    y = np.arange(1, len(v) + 1) / max(len(v), 1)
    ax.step(np.minimum(v, xmax * 1.01), y, where="post", label=label, **style)


def plot_cumulative_errors(results: Sequence[EvalResult] | Sequence[Sequence[EvalResult]],
                           path: str | Path) -> Path:  # fmt: skip
    """Cumulative distributions of the rotation and translation errors (and L_RMSE on MVP-RG).

    ``results``: one seed's methods, or one list of methods per seed (then one thin line per seed,
    one colour per method).
    """
    groups = _groups(results)
    kind = groups[0][1][0].kind
    panels = [("rre", "rotation error (°)")]
    panels.append(("tudl_trans_cm", "translation error (cm, Euclidean)") if kind == "tudl" else ("rte", "RTE"))
    if kind == "mvp":
        panels.append(("l_rmse", "L_RMSE"))
    fig = _figure(4.2 * len(panels), 3.4, layout="constrained")
    for i, (key, label) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        finite = [x for _, rs in groups for r in rs for x in r.per_pair.get(key, []) if math.isfinite(x)]
        xmax = float(np.percentile(finite, 95)) if finite else 1.0
        xmax = max(xmax, 1e-6)
        for j, (name, rs) in enumerate(groups):
            style = {"color": f"C{j}", "linewidth": 0.8, "alpha": 0.8} if len(rs) > 1 else {}
            for s, r in enumerate(rs):
                tag = name if len(rs) == 1 else f"{name} ({len(rs)} seeds)"
                _cdf(ax, r.per_pair.get(key, []), tag if s == 0 else None, xmax, **style)
        ax.set_xlim(0, xmax)
        ax.set_ylim(0, 1)
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of pairs")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right")
    return save_figure(fig, path)


def _apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


def plot_registration(result: EvalResult, path: str | Path, max_pairs: int = 3) -> Path:
    """The target and the source moved by the estimate (and, faint, by the GT) for the kept pairs."""
    import mpl_toolkits.mplot3d  # noqa: F401 - registers the 3d projection

    samples = result.samples[:max_pairs] or []
    n = max(len(samples), 1)
    fig = _figure(4.0 * n, 4.2, layout="constrained")
    for i, s in enumerate(samples):
        ax = fig.add_subplot(1, n, i + 1, projection="3d")
        tgt, src = s["tgt"], s["src"]
        est = _apply(s["T_est"], src) if np.isfinite(s["T_est"]).all() else None
        ax.scatter(*tgt.T, s=1, c="0.6", label="target", depthshade=False)
        ax.scatter(*_apply(s["T_gt"], src).T, s=1, c="tab:green", alpha=0.25, label="source (GT)", depthshade=False)
        if est is not None:
            ax.scatter(*est.T, s=2, c="tab:red", label="source (estimate)", depthshade=False)
        rte = s["rte"] * (result.settings.get("length_unit_mm") or 0) / 10 if result.kind == "tudl" else s["rte"]
        unit = "cm" if result.kind == "tudl" else ""
        ax.set_title(f"pair {s['index']}: RRE {s['rre']:.1f}°, RTE {rte:.2f}{unit}", fontsize=9)
        ax.set_axis_off()
        if i == 0:
            ax.legend(loc="upper left", fontsize=7, markerscale=4)
    fig.suptitle(result.name)
    return save_figure(fig, path)
