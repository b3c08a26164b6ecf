"""Markdown tables of a comparison: the metrics with the paper's "Improvement (%)" rows, and the paired differences.

One seed: :func:`markdown_table` and :func:`paired_table`; several: :func:`seed_table` (mean ± std over
seeds) and :func:`seed_paired_table` (intervals over seeds and pairs, :mod:`.stats`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from ..evaluate.objects import EvalResult
from ..evaluate.scene_metrics import SCENE_COLUMNS
from .stats import PAIRED, by_name, paired_stats, seed_paired_stats, seed_summary, verdict

__all__ = [
    "METRICS",
    "improvement",
    "markdown_table",
    "paired_table",
    "seed_paired_table",
    "seed_table",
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

#: Scene-level kinds (3DMatch, KITTI; :mod:`..evaluate.scenes`): FMR, IR, IR@n, RR, RRE, RTE.
_SCENE_COLUMNS = SCENE_COLUMNS
METRICS["3dmatch"] = _SCENE_COLUMNS
METRICS["kitti"] = _SCENE_COLUMNS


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
_SCENE_KINDS = ("3dmatch", "kitti")
_SCENE_NOTE = ("\ncorrespondences has no better direction: its \"better\" / \"worse\" columns count pairs with more / "
               "fewer. IR@n: the n best-scoring correspondences, all of them when a pair has fewer.\n")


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


def seed_table(per_seed: Sequence[Sequence[EvalResult]], baseline: str | None = None) -> str:
    """Markdown: mean ± std over seeds of every column of :func:`markdown_table`, one row per method.

    Then one "Improvement (%)" row per non-baseline method, computed from the means.

    Args:
        per_seed: one list of results per seed, the same methods in the same order.
        baseline: name of the reference method (default: the first).
    """
    names, maps = by_name(per_seed)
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


def seed_paired_table(per_seed: Sequence[Sequence[EvalResult]], baseline: str | None = None) -> str:
    """Markdown: paired differences of each method against the baseline, pooled over seeds and pairs.

    95 % intervals from :func:`seed_pair_bootstrap`; "seeds favouring" counts the seeds whose mean
    difference favours each arm (for mutual pairs: more / fewer).
    """
    names, maps = by_name(per_seed)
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
