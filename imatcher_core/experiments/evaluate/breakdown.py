"""Per-object (TUD-L) or per-category (MVP-RG) breakdown of an A/B comparison.

A pooled mean can hide an effect whose sign changes between objects: TUD-L has three objects, and
BOP-style results are read per object. This module splits each arm's per-pair values by a per-pair
label that :func:`~.evaluate.evaluate` records (``EvalResult.labels``: TUD-L ``obj_id``, MVP-RG
``cat_label``) and gives, per label value, both arms' means and the paired difference with the
seeds × pairs bootstrap of :func:`~..results.stats.seed_pair_bootstrap`, restricted to that label's pairs.

Conventions (ours):

* An arm's mean on one label is the mean over seeds of the per-seed means over that label's pairs
  with a finite value, as the pooled table's seed means.
* Both arms of a seed must carry the same labels in the same order (the same test pairs); anything
  else is refused, since the differences would not be paired.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..results.stats import by_name, seed_pair_bootstrap, verdict
from .objects import EvalResult

__all__ = [
    "BREAKDOWN_LABEL",
    "BREAKDOWN_METRICS",
    "breakdown_label",
    "breakdown_markdown",
    "breakdown_record",
    "breakdown_stats",
    "breakdown_table",
]

#: Per kind: (the label the breakdown splits by, what one value of it is called in the table).
BREAKDOWN_LABEL: dict[str, tuple[str, str]] = {"tudl": ("obj_id", "object"), "mvp": ("cat_label", "category")}

#: (per_pair key, column label, higher is better; None: neither, then "n.s." still applies).
BREAKDOWN_METRICS: list[tuple[str, str, bool | None]] = [
    ("ir@250", "IR@250", True), ("ir@500", "IR@500", True), ("ir@1000", "IR@1000", True),
    ("ir", "IR (mutual top-1)", True), ("num_mutual", "mutual pairs", None), ("rre", "RRE (°)", False),
]  # fmt: skip

#: At most this many label values make a table (MVP-RG has 16 categories); more are left out.
MAX_GROUPS = 32


def breakdown_label(results: Sequence[EvalResult]) -> str | None:
    """The label to split ``results`` by, or None.

    The kind's :data:`BREAKDOWN_LABEL`, when every result records it and it takes between 2 and
    :data:`MAX_GROUPS` values (``-1``, "no label", ignored).
    """
    if not results:
        return None
    key = BREAKDOWN_LABEL.get(results[0].kind, (None, ""))[0]
    if key is None or any(key not in r.labels for r in results):
        return None
    values = {v for r in results for v in r.labels[key] if v >= 0}
    return key if 2 <= len(values) <= MAX_GROUPS else None


def _labels(per_seed_base: Sequence[EvalResult], per_seed_new: Sequence[EvalResult], key: str) -> list[np.ndarray]:
    """Each seed's labels :math:`(P_s,)`, checked equal between the arms and against the pair counts."""
    out = []
    for s, (b, n) in enumerate(zip(per_seed_base, per_seed_new)):
        for r in (b, n):
            if key not in r.labels:
                raise ValueError(f"seed {s}: {r.name!r} records no {key!r} label per pair")
        lb, ln = np.asarray(b.labels[key], dtype=np.int64), np.asarray(n.labels[key], dtype=np.int64)
        if lb.shape != ln.shape or not np.array_equal(lb, ln):
            raise ValueError(f"seed {s}: {n.name!r} and {b.name!r} have different {key!r} labels: not the same pairs")
        out.append(lb)
    return out


def _values(r: EvalResult, metric: str, n: int) -> np.ndarray:
    v = np.asarray(r.per_pair[metric], dtype=np.float64)
    if v.shape != (n,):
        raise ValueError(f"{r.name!r} has {len(v)} values of {metric!r} for {n} labelled pairs")
    return v


def _seed_mean(arrays: Sequence[np.ndarray]) -> float:
    means = [float(a[np.isfinite(a)].mean()) for a in arrays if np.isfinite(a).any()]
    return float(np.mean(means)) if means else float("nan")


def breakdown_stats(per_seed_base: Sequence[EvalResult], per_seed_new: Sequence[EvalResult], metric: str,
                    key: str, resamples: int = 2000, seed: int = 0) -> dict[int, dict[str, Any]]:  # fmt: skip
    """Per label value: both arms' means and the paired difference ``new - base`` on its pairs.

    Args:
        per_seed_base: the baseline's result of every seed.
        per_seed_new: the other arm's result of the same seeds (same test pairs, same labels).
        metric: a ``per_pair`` key (``"ir@250"``, ``"rre"``, ...).
        key: the label (``"obj_id"``, ``"cat_label"``).
        resamples: bootstrap replicates.
        seed: seed of the resampling.

    Returns:
        ``{label value: {"base", "new", "mean_diff", "ci_low", "ci_high", "seeds", "pairs"}}``, the
        values in increasing order, ``-1`` ("no label") left out; ``pairs`` counts the finite
        differences over all seeds.

    Raises:
        ValueError: different numbers of seeds, a result without the label, arms of one seed with
            other labels, or a metric with another number of values than labels.
    """
    if len(per_seed_base) != len(per_seed_new) or not per_seed_base:
        raise ValueError(f"{len(per_seed_base)} seeds of the baseline but {len(per_seed_new)} of the other arm")
    labels = _labels(per_seed_base, per_seed_new, key)
    base = [_values(r, metric, len(lab)) for r, lab in zip(per_seed_base, labels)]
    new = [_values(r, metric, len(lab)) for r, lab in zip(per_seed_new, labels)]
    out: dict[int, dict[str, Any]] = {}
    for value in sorted({int(v) for lab in labels for v in lab if v >= 0}):
        sel = [lab == value for lab in labels]
        b = [a[m] for a, m in zip(base, sel)]
        n = [a[m] for a, m in zip(new, sel)]
        diffs = [np.where(np.isfinite(x) & np.isfinite(y), y - x, np.nan) for x, y in zip(b, n)]
        st = seed_pair_bootstrap(diffs, n_boot=resamples, seed=seed)
        out[value] = {"base": _seed_mean(b), "new": _seed_mean(n), "mean_diff": st["mean"], "ci_low": st["lo"],
                      "ci_high": st["hi"], "seeds": st["seeds"], "pairs": st["pairs"]}  # fmt: skip
    return out


def _cell(st: dict[str, Any], fmt: str) -> str:
    if not st["pairs"]:
        return "–"
    lo, hi = st["ci_low"], st["ci_high"]
    said = verdict(lo, hi, None, pairs=st["pairs"])
    ns = " n.s." if said == "not significant" else "" if said.startswith("significant") else f" ({said})"
    f = "{:+" + fmt[2:]
    return (f"{fmt.format(st['base'])} → {fmt.format(st['new'])}, {f.format(st['mean_diff'])} "
            f"[{f.format(lo)}, {f.format(hi)}]{ns}")  # fmt: skip


def _fmt_of(metric: str) -> str:
    return {"num_mutual": "{:.1f}", "rre": "{:.2f}"}.get(metric, "{:.3f}")


def breakdown_record(per_seed: Sequence[Sequence[EvalResult]], baseline: str | None = None,
                     key: str | None = None) -> dict[str, Any] | None:  # fmt: skip
    """Every arm against the baseline, split by ``key``: what ``results.json`` keeps and the table shows.

    Args:
        per_seed: one list of results per seed (the same methods in the same order); one seed is
            ``[results]``.
        baseline: name of the reference method (default: the first).
        key: the label to split by (default: :func:`breakdown_label`).

    Returns:
        ``{"label", "baseline", "pairs": {value: labelled pairs over all seeds}, "arms": {name: {metric:
        {value: breakdown_stats' entry}}}}`` (values as strings, in increasing order; the metrics of
        :data:`BREAKDOWN_METRICS` every result has), or None when there is nothing to split by.
    """
    names, maps = by_name(per_seed)
    flat = [m[n] for m in maps for n in names]
    key = key or breakdown_label(flat)
    if key is None:
        return None
    base = baseline if baseline in names else names[0]
    bs = [m[base] for m in maps]
    metrics = [m for m, _, _ in BREAKDOWN_METRICS if all(m in r.per_pair for r in flat)]
    arms = {name: {metric: {str(v): st for v, st in breakdown_stats(bs, [m[name] for m in maps], metric,
                                                                     key).items()}
                   for metric in metrics}
            for name in names if name != base}  # fmt: skip
    values = sorted({int(v) for r in bs for v in r.labels[key] if v >= 0})
    pairs = {str(v): sum(int(np.sum(np.asarray(r.labels[key]) == v)) for r in bs) for v in values}
    return {"label": key, "baseline": base, "pairs": pairs, "arms": arms}


def breakdown_markdown(record: dict[str, Any] | None) -> str:
    """Markdown of a :func:`breakdown_record`: one row per arm and label value; "" for None.

    Each cell of a metric reads ``base → new, diff [95 % CI]``, with "n.s." when the interval spans
    zero and "(too few pairs ...)" below :data:`~..results.stats.MIN_PAIRS` pairs. The pairs column counts the
    label's pairs over all seeds.
    """
    if record is None:
        return ""
    key, base = record["label"], record["baseline"]
    noun = next((noun for k, noun in BREAKDOWN_LABEL.values() if k == key), key)
    labels = {m: lab for m, lab, _ in BREAKDOWN_METRICS}
    metrics = list(next(iter(record["arms"].values()), {}))
    lines = [f"| Comparison | {noun} | pairs | " + " | ".join(labels[m] for m in metrics) + " |",
             "|---|---|---:|" + "---|" * len(metrics)]  # fmt: skip
    for name, stats in record["arms"].items():
        for value, count in record["pairs"].items():
            cells = [_cell(stats[metric][value], _fmt_of(metric)) for metric in metrics]
            lines.append(f"| {base} → {name} | {value} | {count} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def breakdown_table(per_seed: Sequence[Sequence[EvalResult]], baseline: str | None = None,
                    key: str | None = None) -> str:  # fmt: skip
    """Markdown: :func:`breakdown_markdown` of :func:`breakdown_record` ("" when there is nothing to split by)."""
    return breakdown_markdown(breakdown_record(per_seed, baseline, key))
