"""Atomic, ``weights_only``-loadable training checkpoints with everything an exact resume needs.

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts (nothing pickled as a
class), so :func:`load_checkpoint` can always use ``torch.load(..., weights_only=True)``:

* ``model``, ``optimizer``, ``scheduler``: the ``state_dict()`` of each;
* ``epoch`` (epochs fully done), ``step_in_epoch`` (batches of the current epoch done, 0 at an
  epoch boundary), ``global_step``;
* ``rng``: the torch (CPU and every CUDA device), numpy and python ``random`` generator states,
  encoded as tensors and lists (:func:`capture_rng_state` / :func:`restore_rng_state`); a
  distributed run stores one such state per rank under ``rng_per_rank``;
* ``config``: the training configuration as a JSON-compatible dict, plus any ``extra`` entries;
* ``sha256``: the SHA-256 of everything else (:func:`payload_digest`: every tensor's dtype, shape and
  bytes, every key and plain value), checked by :func:`load_checkpoint`.

Saving writes a temporary file next to the target (``.<name>.<random>.tmp``), flushes and fsyncs
it, then ``os.replace``-s it over the target: a crash or an exception while saving leaves the
previous checkpoint intact. A failed write raises :class:`CheckpointWriteError` (an ``OSError``)
saying ``could not write <file>: no space left on the device`` when the disk is full. A process
killed while saving leaves its temporary file behind; :func:`~.folders.remove_stale` removes
them (the trainer calls it when a run starts).

Loading: a file that is not a readable checkpoint (empty, truncated, random bytes, another
format), or whose content does not match its digest, raises :class:`CheckpointError` naming the file
and what to do. A digest mismatch is told apart where the file allows it: a file whose zip records
fail their CRC-32 is *corrupted* (flipped bytes: a damaged disk or copy); an intact file whose
content differs from what was signed was *edited* (re-saved after a change: an optimizer stripped,
a config relabelled), and the message says how to re-sign it if the edit was meant
(:func:`resign_checkpoint`). Files of format 1 (no digest) still load.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import random
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .atomic import FileWriteError, atomic_write, is_no_space

__all__ = [
    "CheckpointError",
    "CheckpointWriteError",
    "atomic_torch_save",
    "capture_rng_state",
    "load_checkpoint",
    "payload_digest",
    "resign_checkpoint",
    "restore_rng_state",
    "save_checkpoint",
    "state_fingerprint",
    "with_digest",
]

FORMAT_VERSION = 2  # 2: a SHA-256 digest of the content (``sha256``); 1 had none (still loads)

#: The entry holding the SHA-256 of everything else in the file (:func:`payload_digest`).
DIGEST_KEY = "sha256"

#: What to do about an unreadable checkpoint, appended to :class:`CheckpointError` messages.
ADVICE = "use another checkpoint, or start afresh (without --resume / resume=False, or with a new output folder)"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file, the reason and what to do."""


class _CheckpointUnpicklingError(CheckpointError, pickle.UnpicklingError):
    """A :class:`CheckpointError` whose cause is an unpickling failure (``weights_only`` refusal, random bytes)."""


class CheckpointWriteError(FileWriteError):
    """A checkpoint (or final model) that could not be written; the previous file at that path is intact."""


_is_no_space = is_no_space  # the name from before :mod:`.atomic`


def atomic_torch_save(obj: Any, path: str | os.PathLike[str]) -> Path:
    """``torch.save(obj, path)`` through a temporary file and ``os.replace`` (atomic on POSIX).

    The temporary file lives in the target's folder (same file system, so the rename is atomic) and
    is removed when anything fails; the previous file at ``path``, if any, is then untouched
    (:func:`.atomic.atomic_write`).

    Returns:
        The path written.

    Raises:
        CheckpointWriteError: the file could not be written (``could not write <path>: no space
            left on the device`` for a full disk); the previous file at ``path`` is intact.
    """
    return atomic_write(path, lambda fh: torch.save(obj, fh), error_cls=CheckpointWriteError)


def capture_rng_state() -> dict[str, Any]:
    """The torch, CUDA, numpy and python generator states, as ``weights_only``-safe values."""
    np_state = np.random.get_state()  # noqa: NPY002 - the legacy global stream is what needs saving
    py_version, py_internal, py_gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "algorithm": str(np_state[0]),
            "keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": {"version": int(py_version), "internal": list(py_internal), "gauss_next": py_gauss},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state` (CUDA states are restored when CUDA is in use)."""
    torch.set_rng_state(state["torch"].to("cpu", torch.uint8))
    npd = state["numpy"]
    np.random.set_state(  # noqa: NPY002
        (npd["algorithm"], npd["keys"].numpy().astype(np.uint32), npd["pos"], npd["has_gauss"], npd["cached_gaussian"])
    )
    py = state["python"]
    random.setstate((py["version"], tuple(int(v) for v in py["internal"]), py["gauss_next"]))
    cuda = state.get("cuda")
    if cuda is not None and torch.cuda.is_available():
        n = min(len(cuda), torch.cuda.device_count())
        for i in range(n):
            torch.cuda.set_rng_state(cuda[i].to("cpu", torch.uint8), i)


def _feed(h: Any, obj: Any) -> None:
    """Add ``obj`` (tensors, dicts, lists, tuples and plain values, recursively) to the hash ``h``, unambiguously."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach().to("cpu").contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)};".encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy().data)
    elif isinstance(obj, dict):
        h.update(f"{{{len(obj)};".encode())
        for key in sorted(obj, key=lambda k: (type(k).__name__, repr(k))):
            _feed(h, key)
            _feed(h, obj[key])
    elif isinstance(obj, (list, tuple)):
        h.update(f"[{len(obj)};".encode())
        for item in obj:
            _feed(h, item)
    elif isinstance(obj, str):
        data = obj.encode("utf-8", "surrogatepass")
        h.update(f"s{len(data)};".encode() + data)
    elif isinstance(obj, bool) or obj is None:
        h.update(f"c{obj};".encode())
    elif isinstance(obj, int):
        h.update(f"i{obj};".encode())
    elif isinstance(obj, float):
        h.update(f"f{obj.hex()};".encode())
    else:  # torch.dtype, torch.Size, ...: their text
        h.update(f"o{type(obj).__name__}:{obj!r};".encode())


def payload_digest(obj: dict[str, Any]) -> str:
    """The SHA-256 (hex) of a checkpoint's content, its ``sha256`` entry left out.

    Independent of the device the tensors are on and of the order of dict keys.
    """
    h = hashlib.sha256()
    _feed(h, {k: v for k, v in obj.items() if k != DIGEST_KEY})
    return h.hexdigest()


def with_digest(obj: dict[str, Any]) -> dict[str, Any]:
    """``obj`` plus its :func:`payload_digest` under ``sha256`` (what :func:`load_checkpoint` verifies)."""
    return {**{k: v for k, v in obj.items() if k != DIGEST_KEY}, DIGEST_KEY: payload_digest(obj)}


def save_checkpoint(
    path: str | os.PathLike[str],
    *,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any | None = None,
    epoch: int = 0,
    step_in_epoch: int = 0,
    global_step: int = 0,
    config: dict[str, Any] | None = None,
    rng: dict[str, Any] | None = None,
    rng_per_rank: list[dict[str, Any]] | None = None,
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a training checkpoint atomically (see the module docstring for its contents).

    Args:
        path: target file; its folder is created.
        model: the (unwrapped) model whose ``state_dict`` is stored.
        optimizer: optional, stored by ``state_dict``.
        scheduler: optional, stored by ``state_dict``.
        epoch: number of epochs completed.
        step_in_epoch: batches of epoch ``epoch`` already done (0 at an epoch boundary).
        global_step: optimisation steps done in total.
        config: JSON-compatible training configuration.
        rng: generator states (default: :func:`capture_rng_state` of this process).
        rng_per_rank: in a distributed run, the state of every rank (index = rank).
        extra: more ``weights_only``-safe entries (e.g. the best metric so far).
    """
    ckpt: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "model": model.state_dict(),
        "epoch": int(epoch),
        "step_in_epoch": int(step_in_epoch),
        "global_step": int(global_step),
        "config": dict(config or {}),
        "rng": rng if rng is not None else capture_rng_state(),
    }
    if optimizer is not None:
        ckpt["optimizer"] = optimizer.state_dict()
    if scheduler is not None:
        ckpt["scheduler"] = scheduler.state_dict()
    if rng_per_rank is not None:
        ckpt["rng_per_rank"] = list(rng_per_rank)
    if extra:
        ckpt["extra"] = dict(extra)
    return atomic_torch_save(with_digest(ckpt), path)


def load_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device | None = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` with ``weights_only=True``, its digest verified.

    Returns:
        The checkpoint's entries (without ``sha256``). A file written without a digest (format 1)
        loads unchecked.

    Raises:
        FileNotFoundError: no file at ``path``.
        CheckpointError: (a ``ValueError``) the file is empty, truncated, not a torch file, not a
            checkpoint of this format, or its content does not match the digest written with it; the
            message names the file and says what to do.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes; a write that was cut?): {ADVICE}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # zip "central directory", EOFError, UnpicklingError, "Unsupported operand", ...
        reason = " ".join(re.sub(r"\x1b\[[0-9;]*m", "", str(err)).split())[:200] or type(err).__name__
        if "Weights only load failed" in reason:
            reason = "it holds objects other than tensors and plain values, which weights_only loading refuses"
        cls = _CheckpointUnpicklingError if isinstance(err, pickle.UnpicklingError) else CheckpointError
        raise cls(f"checkpoint {path} is unreadable (truncated, or not an imatcher checkpoint: {reason}): "
                  f"{ADVICE}") from err  # fmt: skip
    if not isinstance(ckpt, dict) or "model" not in ckpt:
        raise CheckpointError(f"{path} is not an imatcher checkpoint (expected a dict with a 'model' entry): {ADVICE}")
    stored = ckpt.pop(DIGEST_KEY, None)
    if stored is not None and stored != payload_digest(ckpt):
        damaged = _damaged_record(path)
        if damaged is not None:
            raise CheckpointError(f"checkpoint {path} is corrupted: its content does not match the digest written "
                                  f"with it (damaged on disk or in a copy: {damaged}): {ADVICE}")  # fmt: skip
        raise CheckpointError(
            f"checkpoint {path} was edited: the file is intact (every record passes its CRC-32) but its content does "
            f"not match the digest written with it (changed and saved again after it was written, e.g. an optimizer "
            f"stripped or a config relabelled). If that edit was yours, re-sign it: python -c \"from "
            f"imatcher_core.experiments.checkpoint import resign_checkpoint; resign_checkpoint('{path}')\"; "
            f"otherwise {ADVICE}"
        )
    return ckpt


def _damaged_record(path: Path) -> str | None:
    """What of the zip file ``path`` fails its CRC-32 check (torch writes one per record), or None when all pass."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, RuntimeError) as err:  # a damaged zip directory
        return f"its zip structure is damaged ({' '.join(str(err).split())[:120]})"
    return None if bad is None else f"its record {bad} fails its CRC-32 check"


def resign_checkpoint(path: str | os.PathLike[str], out: str | os.PathLike[str] | None = None) -> Path:
    """Write the digest of a checkpoint's current content into it: accept an edit made on purpose.

    For a checkpoint or ``model.pt`` changed and saved again by hand (an optimizer stripped, a config
    relabelled), which :func:`load_checkpoint` then reports as edited. The file is read with
    ``weights_only=True`` and written atomically (to ``out``, default ``path`` itself) with the SHA-256
    of its content under ``sha256``.

    Returns:
        The path written.

    Raises:
        CheckpointError: the file is corrupted (a zip record fails its CRC-32: re-signing would make
            damage look intact), unreadable, or not a checkpoint (no ``model`` entry).
    """
    path = Path(path)
    damaged = _damaged_record(path)
    if damaged is not None:
        raise CheckpointError(f"checkpoint {path} is corrupted ({damaged}): re-signing it would hide the damage; "
                              f"{ADVICE}")  # fmt: skip
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise CheckpointError(f"checkpoint {path} is unreadable ({' '.join(str(err).split())[:200]})") from err
    if not isinstance(ckpt, dict) or "model" not in ckpt:
        raise CheckpointError(f"{path} is not an imatcher checkpoint (expected a dict with a 'model' entry)")
    return atomic_torch_save(with_digest(ckpt), path if out is None else out)


def state_fingerprint(state: dict[str, torch.Tensor], prefix: str = "") -> str:
    """A short SHA-256 of the tensors of a state dict whose keys start with ``prefix``.

    Used to show that two models start from the same weights (key order does not matter).
    """
    h = hashlib.sha256()
    for key in sorted(k for k in state if k.startswith(prefix)):
        t = state[key].detach().to("cpu").contiguous()
        h.update(key.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:16]
