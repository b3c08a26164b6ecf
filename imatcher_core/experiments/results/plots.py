"""The comparison's figures: IR vs correspondences, cumulative error curves, registration pictures.

Figures are drawn on ``matplotlib.figure.Figure`` objects with the Agg canvas (no pyplot state,
no global backend switch), so this works headless and inside other programs; matplotlib is imported
only when a figure is drawn.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..evaluate.objects import EvalResult
from ..io.atomic import atomic_write
from .stats import by_name

__all__ = [
    "new_figure",
    "plot_cumulative_errors",
    "plot_ir_vs_correspondences",
    "plot_registration",
    "save_figure",
]


def save_figure(fig: Any, path: str | Path, dpi: int = 130) -> Path:
    """Save the matplotlib figure ``fig`` to ``path`` atomically (its format from the suffix; :mod:`..io.atomic`)."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    return atomic_write(path, lambda fh: fig.savefig(fh, format=fmt, dpi=dpi))


def new_figure(width: float, height: float, **kwargs: Any) -> Any:
    """A ``matplotlib.figure.Figure`` of ``width`` x ``height`` inches on the Agg canvas (no pyplot state)."""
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
    names, maps = by_name(results)  # type: ignore[arg-type]
    return [(name, [m[name] for m in maps]) for name in names]


def plot_ir_vs_correspondences(results: Sequence[EvalResult] | Sequence[Sequence[EvalResult]],
                               path: str | Path) -> Path:  # fmt: skip
    """Inlier ratio against the number of correspondences kept (the paper's figure).

    ``results``: one seed's methods (one line each), or one list of methods per seed (the mean
    over seeds as a line, the min-max range over seeds as a band, at the counts every seed has).
    """
    groups = _groups(results)
    fig = new_figure(5.0, 3.6, layout="constrained")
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
    fig = new_figure(4.2 * len(panels), 3.4, layout="constrained")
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
    fig = new_figure(4.0 * n, 4.2, layout="constrained")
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
