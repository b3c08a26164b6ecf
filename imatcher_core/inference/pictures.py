"""Pictures of correspondences: the clouds side by side, each kept correspondence a line.

:func:`draw_matches` draws one panel (inliers and outliers in two colours when a ground truth says which,
otherwise one colour); :func:`plot_registration_result` is ``imatcher register``'s ``registration.png``
(before / after / correspondences) and :func:`plot_match_samples` the ``plots/matches_<arm>.png`` of
``imatcher compare`` (three test pairs of an arm).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["INLIER_COLOUR", "MAX_LINES", "OUTLIER_COLOUR", "draw_matches", "plot_match_samples",
           "plot_registration_result"]  # fmt: skip

INLIER_COLOUR = "tab:green"
OUTLIER_COLOUR = "tab:red"
#: At most this many correspondences are drawn (the best-scored), so that the lines stay readable.
MAX_LINES = 150


def _apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ T[:3, :3].T + T[:3, 3]


def _size(points: np.ndarray) -> float:
    """Marker size: larger for sparse clouds."""
    return 4.0 if len(points) < 300 else 2.0 if len(points) < 3000 else 1.0


def _thin(points: np.ndarray, at_most: int = 4000) -> np.ndarray:
    """At most ``at_most`` evenly spaced rows (large scans draw slowly and blur)."""
    step = max(1, len(points) // at_most)
    return points[::step]


def draw_matches(ax: Any, src: np.ndarray, tgt: np.ndarray, src_pts: np.ndarray, tgt_pts: np.ndarray,
                 inliers: np.ndarray | None = None, max_lines: int = MAX_LINES) -> str:  # fmt: skip
    """Draw the target and, beside it, the source, with a line per correspondence, on a 3-D axes.

    Args:
        ax: a matplotlib ``projection="3d"`` axes.
        src: :math:`(M, 3)` source cloud.
        tgt: :math:`(N, 3)` target cloud.
        src_pts: :math:`(C, 3)` source end of each correspondence (best first).
        tgt_pts: :math:`(C, 3)` target end.
        inliers: :math:`(C,)` bool, or None (no ground truth: one colour).
        max_lines: the first ``max_lines`` correspondences are drawn.

    Returns:
        A short caption (how many lines, and the inlier count when known).
    """
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    extent = max(float(np.ptp(tgt[:, 0])), float(np.ptp(src[:, 0])), 1e-9)
    shift = np.array([tgt[:, 0].max() - src[:, 0].min() + 0.3 * extent, 0.0, 0.0])
    moved = src + shift
    ax.scatter(*_thin(tgt).T, s=_size(tgt), c="0.55", depthshade=False)
    ax.scatter(*_thin(moved).T, s=_size(moved), c="tab:blue", alpha=0.6, depthshade=False)
    c = min(len(src_pts), max_lines)
    segments = np.stack([tgt_pts[:c], src_pts[:c] + shift], axis=1)
    if inliers is None:
        colours: Any = "tab:orange"
    else:
        colours = [INLIER_COLOUR if ok else OUTLIER_COLOUR for ok in inliers[:c]]
    if c:
        ax.add_collection3d(Line3DCollection(segments, colors=colours, linewidths=0.6, alpha=0.8))
    ax.view_init(elev=60, azim=-90)  # the x axis, along which the clouds are side by side, runs across
    ax.set_axis_off()
    shown = f"{c} of {len(src_pts)} correspondences" if c < len(src_pts) else f"{c} correspondences"
    if inliers is not None and len(inliers):
        shown += f", {int(inliers.sum())} inliers (IR {inliers.mean():.2f})"
    return shown


def plot_registration_result(path: str | Path, src: np.ndarray, tgt: np.ndarray, transform: np.ndarray,
                             src_index: np.ndarray, tgt_index: np.ndarray, inliers: np.ndarray | None = None,
                             title: str = "") -> Path:  # fmt: skip
    """``registration.png``: the pair before, after (source moved by ``transform``), and its correspondences.

    Args:
        path: the picture.
        src: :math:`(M, 3)` source cloud as given.
        tgt: :math:`(N, 3)` target cloud.
        transform: :math:`(4, 4)` source -> target.
        src_index: :math:`(C,)` source rows of the correspondences (best first).
        tgt_index: :math:`(C,)` target rows.
        inliers: :math:`(C,)` bool under a ground truth, or None.
        title: the figure's title.
    """
    import mpl_toolkits.mplot3d  # noqa: F401 - registers the 3d projection

    from ..experiments.results.plots import new_figure as _figure
    from ..experiments.results.plots import save_figure

    fig = _figure(13.0, 4.6, layout="constrained")
    panels = (("before", src), ("after", _apply(transform, src)))
    for i, (name, moved) in enumerate(panels):
        ax = fig.add_subplot(1, 3, i + 1, projection="3d")
        ax.scatter(*_thin(tgt).T, s=_size(tgt), c="0.55", label="target", depthshade=False)
        ax.scatter(*_thin(moved).T, s=_size(moved), c="tab:blue", alpha=0.6, label="source", depthshade=False)
        ax.set_title(name, fontsize=10)
        ax.set_axis_off()
        if i == 0:
            ax.legend(loc="upper left", fontsize=8, markerscale=5)
    ax = fig.add_subplot(1, 3, 3, projection="3d")
    caption = draw_matches(ax, src, tgt, src[src_index], tgt[tgt_index], inliers)
    ax.set_title(f"target | source: {caption}" + ("" if inliers is None else "\ngreen: inliers, red: outliers"),
                 fontsize=9)  # fmt: skip
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def plot_match_samples(result: Any, path: str | Path, threshold: float, max_pairs: int = 3) -> Path | None:
    """``plots/matches_<arm>.png``: the kept correspondences of an evaluation's picture pairs, inliers in green.

    Args:
        result: an :class:`~imatcher_core.experiments.evaluate.EvalResult` whose samples carry ``match_src`` /
            ``match_tgt`` (the correspondences' points, source and target frames).
        path: the picture.
        threshold: the inlier radius (the evaluation's IR threshold).
        max_pairs: pairs drawn.

    Returns:
        The path, or None when no sample carries correspondences (nothing is written).
    """
    import mpl_toolkits.mplot3d  # noqa: F401 - registers the 3d projection

    from ..experiments.results.plots import new_figure as _figure
    from ..experiments.results.plots import save_figure

    samples = [s for s in result.samples if "match_src" in s][:max_pairs]
    if not samples:
        return None
    fig = _figure(4.6 * len(samples), 4.4, layout="constrained")
    for i, s in enumerate(samples):
        ax = fig.add_subplot(1, len(samples), i + 1, projection="3d")
        residual = np.linalg.norm(_apply(s["T_gt"], s["match_src"]) - s["match_tgt"], axis=1)
        caption = draw_matches(ax, s["src"], s["tgt"], s["match_src"], s["match_tgt"], residual < threshold)
        ax.set_title(f"pair {s['index']}: {caption}", fontsize=8)
    fig.suptitle(f"{result.name}: correspondences (target | source; green inliers, red outliers, radius "
                 f"{threshold:g})", fontsize=10)  # fmt: skip
    return save_figure(fig, path)
