"""Markdown tables with the paper's "Improvement (%)" rows, and the comparison figures.

Figures are drawn on ``matplotlib.figure.Figure`` objects with the Agg canvas (no pyplot state,
no global backend switch), so this works headless and inside other programs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .evaluate import EvalResult

__all__ = [
    "METRICS",
    "improvement",
    "markdown_table",
    "paired_stats",
    "paired_table",
    "plot_cumulative_errors",
    "plot_ir_vs_correspondences",
    "plot_registration",
]

#: (summary key, column header, higher is better, format) per dataset kind.
METRICS: dict[str, list[tuple[str, str, bool, str]]] = {
    "tudl": [
        ("IR", "IR ↑", True, "{:.3f}"),
        ("RRE", "RRE (°) ↓", False, "{:.2f}"),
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
        ("time_ms", "Time/pair (ms) ↓", False, "{:.1f}"),
    ],
    "mvp": [
        ("IR", "IR ↑", True, "{:.3f}"),
        ("RRE", "RRE (°) ↓", False, "{:.2f}"),
        ("RTE", "RTE ↓", False, "{:.4f}"),
        ("L_RMSE", "L_RMSE ↓", False, "{:.4f}"),
        ("RR", "RR ↑", True, "{:.2f}"),
        ("time_ms", "Time/pair (ms) ↓", False, "{:.1f}"),
    ],
}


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
            imp = improvement(base.summary.get(key, float("nan")), r.summary.get(key, float("nan")), higher)
            cells.append("–" if math.isnan(imp) else f"{imp:+.1f}")
        label = "Improvement (%)" if len(results) == 2 else f"Improvement (%) {r.name} vs {base.name}"
        lines.append(f"| *{label}* | " + ("| " if pose else "") + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


#: Per-pair values compared pairwise: (per_pair key, label, higher is better).
PAIRED = {
    "tudl": [("ir", "IR", True), ("rre", "RRE (°)", False), ("tudl_trans_cm", "RTE (cm)", False)],
    "mvp": [("ir", "IR", True), ("rre", "RRE (°)", False), ("rte", "RTE", False), ("l_rmse", "L_RMSE", False)],
}


def paired_stats(base: EvalResult, new: EvalResult, key: str, higher_is_better: bool,
                 resamples: int = 2000, seed: int = 0) -> dict[str, float]:  # fmt: skip
    """Paired comparison over the same test pairs.

    The mean of ``new - base``, a 95 % bootstrap interval (seeded, over pairs), and the share of
    pairs where ``new`` is better / worse (ties excluded).

    Non-finite values (failed estimates) are dropped pairwise.
    """
    a = np.asarray(base.per_pair[key], dtype=np.float64)
    b = np.asarray(new.per_pair[key], dtype=np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    d = b[ok] - a[ok]
    if len(d) == 0:
        return {"pairs": 0, "mean_diff": float("nan"), "ci_low": float("nan"), "ci_high": float("nan"),
                "better": float("nan"), "worse": float("nan")}  # fmt: skip
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), size=(resamples, len(d)))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    better = (d > 0) if higher_is_better else (d < 0)
    worse = (d < 0) if higher_is_better else (d > 0)
    return {"pairs": len(d), "mean_diff": float(d.mean()), "ci_low": float(lo), "ci_high": float(hi),
            "better": float(better.mean()), "worse": float(worse.mean())}  # fmt: skip


def paired_table(results: Sequence[EvalResult], baseline: str | None = None) -> str:
    """Markdown: per-pair differences of each method against the baseline on the same test pairs."""
    base = next((r for r in results if r.name == baseline), results[0])
    lines = ["| Comparison | Metric | mean diff. | 95% CI (bootstrap) | pairs better | pairs worse |",
             "|---|---|---:|---:|---:|---:|"]  # fmt: skip
    for r in results:
        if r is base:
            continue
        for key, label, higher in PAIRED[base.kind]:
            st = paired_stats(base, r, key, higher)
            lines.append(f"| {r.name} − {base.name} | {label} {'↑' if higher else '↓'} | {st['mean_diff']:+.3f} | "
                         f"[{st['ci_low']:+.3f}, {st['ci_high']:+.3f}] | {100 * st['better']:.0f}% | "
                         f"{100 * st['worse']:.0f}% |")  # fmt: skip
    return "\n".join(lines) + "\n"


def _figure(width: float, height: float, **kwargs: Any):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), **kwargs)
    FigureCanvasAgg(fig)
    return fig


def plot_ir_vs_correspondences(results: Sequence[EvalResult], path: str | Path) -> Path:
    """Inlier ratio against the number of correspondences kept (the paper's figure)."""
    fig = _figure(5.0, 3.6, layout="constrained")
    ax = fig.add_subplot()
    for r in results:
        ks = sorted(r.ir_vs_k)
        if ks:
            ax.plot(ks, [r.ir_vs_k[k] for k in ks], marker="o", label=r.name)
    ax.set_xscale("log")
    ks_all = sorted({k for r in results for k in r.ir_vs_k})
    if ks_all:
        ax.set_xticks(ks_all, [str(k) for k in ks_all])
        ax.xaxis.set_minor_formatter("")
    ax.set_xlabel("number of correspondences kept (top-scoring)")
    ax.set_ylabel("inlier ratio")
    thr = results[0].settings.get("ir_threshold") if results else None
    ax.set_title(f"Inlier ratio vs. correspondences (radius {thr})" if thr is not None else "Inlier ratio")
    ax.grid(True, alpha=0.3)
    ax.legend()
    path = Path(path)
    fig.savefig(path, dpi=130)
    return path


def _cdf(ax, values: Sequence[float], label: str, xmax: float) -> None:
    v = np.sort(np.asarray(values, dtype=np.float64))
    v = np.where(np.isfinite(v), v, np.inf)
    y = np.arange(1, len(v) + 1) / max(len(v), 1)
    ax.step(np.minimum(v, xmax * 1.01), y, where="post", label=label)


def plot_cumulative_errors(results: Sequence[EvalResult], path: str | Path) -> Path:
    """Cumulative distributions of the rotation and translation errors (and L_RMSE on MVP-RG)."""
    kind = results[0].kind
    panels = [("rre", "rotation error (°)")]
    panels.append(("tudl_trans_cm", "translation error (cm, Euclidean)") if kind == "tudl" else ("rte", "RTE"))
    if kind == "mvp":
        panels.append(("l_rmse", "L_RMSE"))
    fig = _figure(4.2 * len(panels), 3.4, layout="constrained")
    for i, (key, label) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        finite = [x for r in results for x in r.per_pair.get(key, []) if math.isfinite(x)]
        xmax = float(np.percentile(finite, 95)) if finite else 1.0
        xmax = max(xmax, 1e-6)
        for r in results:
            _cdf(ax, r.per_pair.get(key, []), r.name, xmax)
        ax.set_xlim(0, xmax)
        ax.set_ylim(0, 1)
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of pairs")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right")
    path = Path(path)
    fig.savefig(path, dpi=130)
    return path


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
    path = Path(path)
    fig.savefig(path, dpi=130)
    return path
