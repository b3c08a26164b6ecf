"""The run folder of ``imatcher train``: its files, the append-only log and its reconciliation on resume.

A run folder ``out`` holds:

* ``config.json``: the config, the resolved preset values and the backbone fingerprint (:func:`write_run_config`);
* ``metrics.jsonl``: one JSON object per epoch, append-only (:func:`append_record`). A resume keeps
  every valid line and moves damaged lines and the lines the resumed run supersedes to
  ``metrics.jsonl.damaged-<time>`` / ``.superseded-<time>`` (:func:`reconcile_log`); a fresh run in the
  same folder moves the old log to ``metrics.jsonl.previous-<time>`` (:func:`set_aside_previous_log`).
  Nothing is ever deleted;
* ``checkpoints/last.pt``: the resumable checkpoint (:mod:`.checkpoint` writes it atomically);
* ``model.pt``: the final weights and config, once training has finished (:func:`save_final`).

Killed checkpoint or model writes leave temporary files, removed at the next start
(:func:`remove_stale_files`). Every file but the log is written atomically (:mod:`.atomic`); a failed
write, the log's append included, raises an error naming the file.

One run writes a folder at a time (:func:`~.folders.folder_lock`), and a fresh run never replaces a
finished one's files unasked (:func:`check_fresh_start`): it refuses, or with ``overwrite`` moves
them to ``previous-<time>/``.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from pathlib import Path
from typing import Any

from torch import nn

from .atomic import append_text, atomic_write_json, atomic_write_text
from .checkpoint import atomic_torch_save, with_digest
from .folders import OutputExistsError, free_name, move_aside, remove_stale

__all__ = [
    "append_record",
    "check_fresh_start",
    "checkpoint_path",
    "log_path",
    "model_path",
    "reconcile_log",
    "remove_stale_files",
    "save_final",
    "set_aside_previous_log",
    "write_run_config",
]


def checkpoint_path(out: Path) -> Path:
    """``<out>/checkpoints/last.pt``."""
    return out / "checkpoints" / "last.pt"


def log_path(out: Path) -> Path:
    """``<out>/metrics.jsonl``."""
    return out / "metrics.jsonl"


def model_path(out: Path) -> Path:
    """``<out>/model.pt``, written once training has finished."""
    return out / "model.pt"


def write_run_config(out: Path, cfg: dict[str, Any], hp: dict[str, Any], fingerprint: str) -> None:
    """Write ``<out>/config.json``: the config dict, the resolved values and the backbone fingerprint."""
    atomic_write_json(out / "config.json", {"config": cfg, "resolved": hp, "backbone_fingerprint": fingerprint})


def append_record(path: Path, record: dict[str, Any]) -> None:
    """Append one epoch's record to the log ``path`` as one JSON line (a failed append names the file)."""
    append_text(path, json.dumps(record) + "\n")


def save_final(path: Path, net: nn.Module, cfg: dict[str, Any], hp: dict[str, Any], fingerprint: str,
               train_time_s: float | None = None) -> None:  # fmt: skip
    """Write ``model.pt`` atomically: the weights, the config dict, the resolved values, fingerprint and time.

    With the SHA-256 digest of its content (:func:`~.checkpoint.with_digest`), checked when it is loaded.
    """
    atomic_torch_save(with_digest(
        {"model": net.state_dict(), "config": cfg, "resolved": hp, "backbone_fingerprint": fingerprint,
         "train_time_s": train_time_s}), path)  # fmt: skip


def remove_stale_files(out: Path) -> None:
    """Remove the temporaries killed atomic writes (checkpoint, model.pt, config.json, log) left in ``out``, warning.

    :func:`~.folders.remove_stale` of the run's files.
    """
    remove_stale(out, RUN_FILES, "interrupted checkpoint writes")


#: What a run leaves in its folder, relative to it: moved aside together when a fresh run overwrites it.
RUN_FILES = ["model.pt", "checkpoints/last.pt", "config.json", "metrics.jsonl"]


def check_fresh_start(out: Path, resume: bool, overwrite: bool) -> None:
    """Before a fresh run in ``out`` (no ``last.pt`` to resume): refuse to replace a finished or resumable run.

    A folder holding ``model.pt`` or ``checkpoints/last.pt`` raises, unless ``overwrite``: then those
    files, ``config.json`` and ``metrics.jsonl`` are moved to ``<out>/previous-<time>/`` (nothing is
    deleted), with a warning.

    Raises:
        OutputExistsError: ``out`` holds an earlier run's model or checkpoint and ``overwrite`` is False;
            the message says to use ``--resume``, ``--overwrite`` or a new ``--out``.
    """
    found = [name for name in ("model.pt", "checkpoints/last.pt") if (out / name).exists()]
    if not found:
        return
    if not overwrite:
        aside = f"--overwrite to start afresh (its files are moved to {out}/previous-<time>/) or a new --out"
        if resume:  # resume asked, but there is no last.pt to resume from
            raise OutputExistsError(f"{out} holds the model.pt of a finished run but no checkpoints/last.pt to resume "
                                    f"from, and a fresh run would replace it: use {aside}")  # fmt: skip
        raise OutputExistsError(f"{out} holds an earlier run ({', '.join(found)}) that a fresh run would replace: use "
                                f"--resume to continue it, {aside}")  # fmt: skip
    move_aside(out, RUN_FILES, "the earlier run")


def set_aside_previous_log(out: Path) -> None:
    """A new run in ``out``: move an old ``metrics.jsonl`` to ``metrics.jsonl.previous-<time>``, with a warning."""
    log = log_path(out)
    if not log.exists():
        return
    aside = _stamped_sibling(log, "previous")
    os.replace(log, aside)
    warnings.warn(f"{log} of an earlier run in {out} was moved to {aside} (a new run starts "
                  "there; use --resume to continue the earlier one)", stacklevel=3)  # fmt: skip


def _log_record(line: str) -> dict[str, Any] | None:
    """The ``metrics.jsonl`` record of one line, or None for a damaged line (not JSON, no valid ``epoch``)."""
    try:
        rec = json.loads(line)
    except json.JSONDecodeError:  # a line cut by a kill, or edited by hand
        return None
    if not isinstance(rec, dict):
        return None
    epoch = rec.get("epoch")
    if not isinstance(epoch, int) or isinstance(epoch, bool) or epoch < 1:
        return None
    return rec


def _stamped_sibling(path: Path, kind: str) -> Path:
    """A free ``<path>.<kind>-<time>`` (``-<n>`` added when taken) next to ``path``."""
    return free_name(path.parent, f"{path.name}.{kind}-{time.strftime('%Y%m%d-%H%M%S')}")


def _set_aside(path: Path, kind: str, lines: list[str]) -> Path:
    """Write ``lines`` (verbatim) to a new ``<path>.<kind>-<time>`` next to ``path``; returns it."""
    target = _stamped_sibling(path, kind)
    atomic_write_text(target, "".join(line + "\n" for line in lines))
    return target


def _numbers(lines: list[tuple[int, str]]) -> str:
    return ", ".join(str(n) for n, _ in lines)


def reconcile_log(path: Path, epochs_done: int) -> list[dict[str, Any]]:
    """Resume: the records of ``metrics.jsonl`` up to the checkpoint's epoch; nothing is ever deleted.

    Every valid line of an epoch ``<= epochs_done`` stays in the log (one per epoch, in epoch order;
    of two lines of one epoch the later one stays). Lines are set aside, verbatim, in files next to
    the log, with a warning naming their line numbers and the file:

    * a damaged line (not JSON, or no positive integer ``epoch``) -> ``metrics.jsonl.damaged-<time>``;
    * a line of an epoch after the checkpoint (written between the checkpoint and a kill: the resumed
      run trains that epoch again and writes its record anew), or the earlier of two lines of one
      epoch -> ``metrics.jsonl.superseded-<time>``.

    So readers of ``metrics.jsonl`` see at most one record per epoch. The aside files are written
    before the log is replaced (atomically), so a crash in between duplicates lines, never loses them.

    Returns:
        The records kept, in epoch order.
    """
    if not path.exists():
        return []
    text = path.read_text(errors="replace")
    damaged: list[tuple[int, str]] = []
    superseded: list[tuple[int, str]] = []
    by_epoch: dict[int, tuple[int, str, dict[str, Any]]] = {}
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line:
            continue
        rec = _log_record(line)
        if rec is None:
            damaged.append((number, line))
        elif rec["epoch"] > epochs_done:
            superseded.append((number, line))
        else:
            if rec["epoch"] in by_epoch:
                superseded.append(by_epoch[rec["epoch"]][:2])
            by_epoch[rec["epoch"]] = (number, line, rec)
    kept = [by_epoch[e] for e in sorted(by_epoch)]
    changed = bool(damaged or superseded) or [n for n, _, _ in kept] != sorted(n for n, _, _ in kept)
    if not changed and (not text or text.endswith("\n")):
        return [rec for _, _, rec in kept]
    notes = []
    if damaged:
        aside = _set_aside(path, "damaged", [line for _, line in damaged])
        notes.append(f"damaged line(s) {_numbers(damaged)} set aside in {aside}")
    if superseded:
        aside = _set_aside(path, "superseded", [line for _, line in sorted(superseded)])
        notes.append(f"line(s) {_numbers(sorted(superseded))} superseded by the resumed run (epochs after the "
                     f"checkpoint's {epochs_done}, or a second line of one epoch) set aside in {aside}")  # fmt: skip
    absent = [e for e in range(1, epochs_done + 1) if e not in by_epoch]
    if absent:
        notes.append(f"epoch(s) {', '.join(map(str, absent))} have no valid record in the log")
    atomic_write_text(path, "".join(line + "\n" for _, line, _ in kept))
    if notes:
        warnings.warn(f"{path}: " + "; ".join(notes), stacklevel=2)
    return [rec for _, _, rec in kept]
