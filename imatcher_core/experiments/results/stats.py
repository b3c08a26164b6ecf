"""Paired statistics of a comparison: bootstrap intervals over pairs and seeds, and their verdicts.

Paired differences (iMatcher arm minus Sinkhorn, on the same test pairs) get 95 % bootstrap
intervals: over pairs for one seed (:func:`paired_stats`), over seeds and pairs for several
(:func:`seed_pair_bootstrap`, :func:`seed_paired_stats`); an interval that contains zero is
reported as "not significant", and one over fewer than :data:`MIN_PAIRS` finite pairs as "too few
pairs" (ours: a percentile bootstrap over so few pairs covers far less than 95 %, and over one pair
its interval has zero width).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..evaluate.objects import EvalResult

__all__ = [
    "COUNTED_ONLY",
    "MIN_PAIRS",
    "PAIRED",
    "by_name",
    "paired_stats",
    "seed_pair_bootstrap",
    "seed_paired_stats",
    "seed_summary",
    "verdict",
]


#: The fewest finite paired differences (over all seeds) an interval is given a verdict for.
MIN_PAIRS = 10


_PAIRED_IR = [("ir", "IR", True), ("ir@250", "IR@250", True), ("ir@500", "IR@500", True),
              ("ir@1000", "IR@1000", True), ("num_mutual", "mutual pairs", None)]

#: Per-pair values compared pairwise: (per_pair key, label, higher is better; None: neither, then the
#: "better"/"worse" shares count pairs with more/fewer). Keys a result lacks are skipped.
PAIRED: dict[str, list[tuple[str, str, bool | None]]] = {
    "tudl": [*_PAIRED_IR, ("rre", "RRE (°)", False), ("tudl_trans_cm", "RTE (cm)", False)],
    "mvp": [*_PAIRED_IR, ("rre", "RRE (°)", False), ("rte", "RTE", False), ("l_rmse", "L_RMSE", False)],
}
_PAIRED_SCENE: list[tuple[str, str, bool | None]] = [
    ("pir", "PIR", True), ("fmr", "FMR", True), ("ir", "IR", True),
    *[(f"ir@{n}", f"IR@{n}", True) for n in (250, 500, 1000, 2500, 5000)],
    ("num_corr", "correspondences", None), ("rr", "RR", True), ("rre", "RRE (°)", False), ("rte", "RTE (m)", False),
    ("ir_gtc", "IR, GT patches", True), ("ir@250_gtc", "IR@250, GT patches", True),
    ("fmr_gtc", "FMR, GT patches", True), ("rre_gtc", "RRE, GT patches (°)", False),
]
PAIRED["3dmatch"] = _PAIRED_SCENE
PAIRED["kitti"] = _PAIRED_SCENE
#: Per-pair values upstream's evaluator reads on its counted pairs only (``per_pair["counted"]``: 3DMatch's RR on
#: the non-consecutive fragment pairs): their paired differences leave the other pairs out.
COUNTED_ONLY = frozenset({"rr"})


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
    """``new - base`` per test pair, NaN where either is not finite (or, for :data:`COUNTED_ONLY`, not counted)."""
    a = np.asarray(base.per_pair[key], dtype=np.float64)
    b = np.asarray(new.per_pair[key], dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"{new.name!r} and {base.name!r} have {len(b)} and {len(a)} pairs of {key!r}: not paired")
    keep = np.isfinite(a) & np.isfinite(b)
    counted = base.per_pair.get("counted")
    if key in COUNTED_ONLY and counted is not None:
        keep &= np.asarray(counted, dtype=np.float64) > 0
    return np.where(keep, b - a, np.nan)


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


def by_name(per_seed: Sequence[Sequence[EvalResult]]) -> tuple[list[str], list[dict[str, EvalResult]]]:
    """The methods' names and, per seed, name -> result; every seed must hold the same methods in the same order."""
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
    names, maps = by_name(per_seed)
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for name in names:
        keys = sorted(set().union(*(m[name].summary for m in maps)))
        out[name] = {}
        for key in keys:
            vals = [float(m[name].summary.get(key, float("nan"))) for m in maps]
            mean, std = _mean_std(vals)
            out[name][key] = {"mean": mean, "std": std, "values": [v if math.isfinite(v) else None for v in vals]}
    return out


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
