"""Atomic, ``weights_only``-loadable training checkpoints with everything an exact resume needs.

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts (nothing pickled as a
class), so :func:`load_checkpoint` can always use ``torch.load(..., weights_only=True)``:

* ``model``, ``optimizer``, ``scheduler``: the ``state_dict()`` of each;
* ``epoch`` (epochs fully done), ``step_in_epoch`` (batches of the current epoch done, 0 at an
  epoch boundary), ``global_step``;
* ``rng``: the torch (CPU and every CUDA device), numpy and python ``random`` generator states,
  encoded as tensors and lists (:func:`capture_rng_state` / :func:`restore_rng_state`); a
  distributed run stores one such state per rank under ``rng_per_rank``;
* ``config``: the training configuration as a JSON-compatible dict, plus any ``extra`` entries.

Saving writes a temporary file next to the target, flushes and fsyncs it, then ``os.replace``-s it
over the target: a crash or an exception while saving leaves the previous checkpoint intact.
"""

from __future__ import annotations

import os
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "atomic_torch_save",
    "capture_rng_state",
    "load_checkpoint",
    "restore_rng_state",
    "save_checkpoint",
    "state_fingerprint",
]

FORMAT_VERSION = 1


def atomic_torch_save(obj: Any, path: str | os.PathLike[str]) -> Path:
    """``torch.save(obj, path)`` through a temporary file and ``os.replace`` (atomic on POSIX).

    The temporary file lives in the target's folder (same file system, so the rename is atomic) and
    is removed when anything fails; the previous file at ``path``, if any, is then untouched.

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp_name, path)
    except BaseException:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        raise
    try:  # make the rename itself durable; not available everywhere (e.g. Windows)
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)
    return path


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
    return atomic_torch_save(ckpt, path)


def load_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device | None = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` with ``weights_only=True``.

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: the file is not a checkpoint of this format.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    ckpt = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(ckpt, dict) or "model" not in ckpt:
        raise ValueError(f"{path} is not an imatcher checkpoint (expected a dict with a 'model' entry)")
    return ckpt


def state_fingerprint(state: dict[str, torch.Tensor], prefix: str = "") -> str:
    """A short SHA-256 of the tensors of a state dict whose keys start with ``prefix``.

    Used to show that two models start from the same weights (key order does not matter).
    """
    import hashlib

    h = hashlib.sha256()
    for key in sorted(k for k in state if k.startswith(prefix)):
        t = state[key].detach().to("cpu").contiguous()
        h.update(key.encode())
        h.update(str(t.dtype).encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:16]
