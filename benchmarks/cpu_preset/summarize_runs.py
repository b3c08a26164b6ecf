"""The A/B criteria table of multi-seed ``imatcher compare`` folders (``cpu_preset.md``).

Reads each folder's ``results.json`` (``--seeds``, pooled over seeds and pairs) and prints one
markdown row per run: the paired iMatcher − Sinkhorn differences at IR@250/500/1000 and RRE with
their 95 % CIs (the two-level seeds × pairs bootstrap of ``report.seed_pair_bootstrap``), the
mutual-top-1 IR of both arms and its relative change, the mutual pairs, the median RRE (per seed,
then the mean over seeds) and the RTE, then the three A/B criteria, each "met" or not:

* IR@250, IR@500 and IR@1000: iMatcher >= Sinkhorn (paired mean difference >= 0; its CI is given);
* mutual-top-1 IR at least 15 % higher (ratio of the means over seeds);
* RRE: the paired 95 % CI below zero.

    python benchmarks/cpu_preset/summarize_runs.py "DCP, synthetic=runs/final16/dcp" \\
        "DCP, real models=runs/final16/dcp-real" --out benchmarks/cpu_preset/cpu_preset_summary.md

``--cross LABEL=A:B`` adds a row pairing the iMatcher arm of folder ``A`` with the Sinkhorn arm of
folder ``B`` (the same trainings evaluated twice, e.g. each arm under its own best pose estimator);
the two folders must hold the same seeds and test pairs.

``--contrast LABEL=A:B`` adds a second table: for each arm, folder ``A``'s arm − folder ``B``'s arm
on the same test pairs (e.g. the same test set after training on other data), with the same
bootstrap. Both ``--cross`` and ``--contrast`` refuse folders whose test sets differ.

``--per-object`` adds a third table: the runs' iMatcher − Sinkhorn differences per test object, from the
``pooled.breakdown`` that ``imatcher compare`` writes (folders evaluated before it existed have none: re-run
them with ``--load-dir``, which re-evaluates the same trainings).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def _ci(mean: float, lo: float, hi: float, digits: int) -> str:
    """``mean [lo, hi]``, with " n.s." when the interval spans zero."""
    ns = "" if lo > 0 or hi < 0 else " n.s."
    return f"{mean:+.{digits}f} [{lo:+.{digits}f}, {hi:+.{digits}f}]{ns}"


def _diff(paired: dict[str, Any], key: str, digits: int = 3) -> str:
    p = paired[key]
    return _ci(p["mean_diff"], p["ci_low"], p["ci_high"], digits)


def row(label: str, folder: Path) -> str:
    """The markdown row of one multi-seed compare folder, with its three criteria (met or not)."""
    rec = json.loads((folder / "results.json").read_text())
    if "pooled" not in rec:
        raise SystemExit(f"{folder} is a single-seed compare folder; this table wants --seeds")
    summary, paired = rec["pooled"]["summary"], rec["pooled"]["paired"]["iMatcher"]
    sink, imat = summary["Sinkhorn"], summary["iMatcher"]
    ir_s, ir_i = sink["IR"]["mean"], imat["IR"]["mean"]
    budgets_met = all(paired[f"ir@{n}"]["mean_diff"] >= 0 for n in (250, 500, 1000))
    ir_met = ir_i >= 1.15 * ir_s
    rre_met = paired["rre"]["ci_high"] < 0
    estimator = rec.get("estimator_option", "default")
    cells = [
        label, str(len(rec["seeds"])), estimator,
        *(_diff(paired, f"ir@{n}") for n in (250, 500, 1000)),
        f"{ir_s:.3f} → {ir_i:.3f} ({100 * (ir_i / ir_s - 1):+.0f} %)",
        f"{sink['num_mutual']['mean']:.1f} / {imat['num_mutual']['mean']:.1f}",
        _diff(paired, "rre", 2),
        f"{sink['RRE_median']['mean']:.2f} / {imat['RRE_median']['mean']:.2f}",
        _diff(paired, "tudl_trans_cm", 2) if "tudl_trans_cm" in paired else "–",
        " ".join("met" if ok else "**not met**" for ok in (budgets_met, ir_met, rre_met)),
    ]  # fmt: skip
    return "| " + " | ".join(cells) + " |"


def _per_seed(folder: Path, arm: str) -> dict[str, dict[str, Any]]:
    rec = json.loads((folder / "results.json").read_text())
    return {s: next(r for r in v["results"] if r["name"] == arm) for s, v in rec["per_seed"].items()}


def _test_roots(folder: Path) -> dict[str, str]:
    """Per seed, the test set's root folder (the generated set's cache key names its content)."""
    rec = json.loads((folder / "results.json").read_text())
    return {s: v["data"]["roots"]["test"] for s, v in rec["per_seed"].items()}


def _check_same_pairs(a: Path, b: Path) -> None:
    """Refuse two folders that do not hold the same seeds and the same test set."""
    roots_a, roots_b = _test_roots(a), _test_roots(b)
    if set(roots_a) != set(roots_b):
        raise SystemExit(f"{a} and {b} hold different seeds")
    if roots_a != roots_b:
        raise SystemExit(f"{a} and {b} were evaluated on different test sets: {roots_a} against {roots_b}")


def _paired_diff(new: dict[str, dict[str, Any]], base: dict[str, dict[str, Any]], key: str) -> dict[str, float]:
    """The seeds x pairs bootstrap of ``new - base`` per pair of metric ``key``."""
    import numpy as np

    from imatcher_core.experiments.results.stats import seed_pair_bootstrap

    d = [np.array(new[s]["per_pair"][key], dtype=float) - np.array(base[s]["per_pair"][key], dtype=float)
         for s in sorted(new)]  # fmt: skip
    return seed_pair_bootstrap(d)


def _mean(arms: dict[str, dict[str, Any]], key: str) -> float:
    """The mean over seeds of one arm's summary metric ``key``."""
    return sum(a["summary"][key] for a in arms.values()) / len(arms)


def cross_row(label: str, imatcher_folder: Path, sinkhorn_folder: Path) -> str:
    """A row pairing the iMatcher of one folder with the Sinkhorn of another (same seeds and pairs)."""
    _check_same_pairs(imatcher_folder, sinkhorn_folder)
    new, base = _per_seed(imatcher_folder, "iMatcher"), _per_seed(sinkhorn_folder, "Sinkhorn")

    def diff(key: str, digits: int) -> tuple[str, bool]:
        r = _paired_diff(new, base, key)
        return _ci(r["mean"], r["lo"], r["hi"], digits), r["hi"] < 0

    rre, rre_met = diff("rre", 2)
    estimators = f"iMatcher {new[next(iter(new))]['settings']['estimator']}, Sinkhorn " \
                 f"{base[next(iter(base))]['settings']['estimator']}"  # fmt: skip
    ir_s, ir_i = _mean(base, "IR"), _mean(new, "IR")
    cells = [label, str(len(new)), estimators, *(diff(f"ir@{n}", 3)[0] for n in (250, 500, 1000)),
             f"{ir_s:.3f} → {ir_i:.3f} ({100 * (ir_i / ir_s - 1):+.0f} %)",
             f"{_mean(base, 'num_mutual'):.1f} / {_mean(new, 'num_mutual'):.1f}", rre,
             f"{_mean(base, 'RRE_median'):.2f} / {_mean(new, 'RRE_median'):.2f}", diff("tudl_trans_cm", 2)[0],
             "RRE CI < 0: " + ("met" if rre_met else "**not met**")]  # fmt: skip
    return "| " + " | ".join(cells) + " |"


PER_OBJECT_METRICS = [("ir@250", 3), ("ir@500", 3), ("ir@1000", 3), ("ir", 3), ("num_mutual", 1), ("rre", 2)]


def per_object_rows(label: str, folder: Path) -> list[str]:
    """One row per test object of a multi-seed folder: iMatcher − Sinkhorn on that object's pairs.

    The pose estimator is its own column: a folder evaluated with ``--estimator native`` differs from
    the default one in the RRE only, and its rows would otherwise read as duplicates.
    """
    rec = json.loads((folder / "results.json").read_text())
    breakdown = rec.get("pooled", {}).get("breakdown")
    if not breakdown:
        raise SystemExit(f"{folder} has no per-object breakdown (re-evaluate it: imatcher compare --load-dir)")
    arm = breakdown["arms"]["iMatcher"]
    estimator = rec.get("estimator_option", "default")
    rows = []
    for value in sorted(arm["rre"], key=int):
        cells = [f"{label}, {breakdown['label']} {value}", estimator, str(arm["rre"][value]["pairs"])]
        for key, digits in PER_OBJECT_METRICS:
            st = arm[key][value]
            cells.append(_ci(st["mean_diff"], st["ci_low"], st["ci_high"], digits))
        rows.append("| " + " | ".join(cells) + " |")
    return rows


CONTRAST_HEADER = [
    "| arm: A − B | seeds | IR@250 | IR@500 | IR@1000 | IR (mutual top-1) | mutual pairs | RRE (°) | "
    "median RRE (°) B → A | RTE (cm) |",
    "|---|---:|---|---|---|---|---|---|---|---|",
]  # fmt: skip


def contrast_rows(label: str, folder_a: Path, folder_b: Path) -> list[str]:
    """One row per arm: folder ``a``'s arm − folder ``b``'s on the same seeds and test pairs."""
    _check_same_pairs(folder_a, folder_b)
    rows = []
    for arm in ("Sinkhorn", "iMatcher"):
        new, base = _per_seed(folder_a, arm), _per_seed(folder_b, arm)

        def diff(key: str, digits: int, new=new, base=base) -> str:
            r = _paired_diff(new, base, key)
            return _ci(r["mean"], r["lo"], r["hi"], digits)

        medians = f"{_mean(base, 'RRE_median'):.2f} → {_mean(new, 'RRE_median'):.2f}"
        cells = [f"{label}, {arm}", str(len(new)), *(diff(f"ir@{n}", 3) for n in (250, 500, 1000)), diff("ir", 3),
                 diff("num_mutual", 1), diff("rre", 2), medians, diff("tudl_trans_cm", 2)]  # fmt: skip
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def main(argv: list[str] | None = None) -> None:
    """Print (and optionally write) the table for ``LABEL=FOLDER`` arguments."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", metavar="LABEL=FOLDER")
    ap.add_argument("--cross", nargs="*", default=[], metavar="LABEL=IMATCHER_FOLDER:SINKHORN_FOLDER")
    ap.add_argument("--contrast", nargs="*", default=[], metavar="LABEL=FOLDER_A:FOLDER_B")
    ap.add_argument("--per-object", action="store_true", help="add the per-object differences of each run")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    lines = [
        "| run | seeds | pose (--estimator) | IR@250 diff [95 % CI] | IR@500 diff | IR@1000 diff | IR (mutual top-1) "
        "Sinkhorn → iMatcher | mutual pairs S / I | RRE diff (°) | median RRE (°) S / I | RTE diff (cm) | "
        "criteria: budgets, IR +15 %, RRE CI < 0 |",
        "|---|---:|---|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for spec in args.runs:
        label, _, folder = spec.partition("=")
        lines.append(row(label, Path(folder)))
    for spec in args.cross:
        label, _, folders = spec.partition("=")
        a, _, b = folders.partition(":")
        lines.append(cross_row(label, Path(a), Path(b)))
    lines += ["", "Differences are iMatcher − Sinkhorn on the same test pairs, pooled over seeds and pairs; "
              "n.s.: the 95 % interval spans zero. Median RRE: the median over a seed's pairs, then the mean "
              "over seeds."]  # fmt: skip
    if args.contrast:
        lines += ["", *CONTRAST_HEADER]
        for spec in args.contrast:
            label, _, folders = spec.partition("=")
            a, _, b = folders.partition(":")
            lines += contrast_rows(label, Path(a), Path(b))
        lines += ["", "Contrasts: each arm of folder A − the same arm of folder B, per test pair (same seeds "
                  "and pairs), the same bootstrap."]  # fmt: skip
    if args.per_object:
        lines += ["", "| run, object | pose (--estimator) | pairs (all seeds) | IR@250 | IR@500 | IR@1000 "
                  "| IR (mutual top-1) | mutual pairs | RRE (°) |",
                  "|---|---|---:|---|---|---|---|---|---|"]  # fmt: skip
        for spec in args.runs:
            label, _, folder = spec.partition("=")
            lines += per_object_rows(label, Path(folder))
        lines += ["", "Per object: iMatcher − Sinkhorn on that object's test pairs, the same bootstrap."]
    text = "\n".join(lines) + "\n"
    if args.out:
        Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
