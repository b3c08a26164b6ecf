"""Writing result files so that a crash, a kill or a full disk never leaves a half-written one.

:func:`atomic_write` writes a temporary file next to the target (``.<name>.<random>.tmp``, the same
file system, so the final rename is atomic), flushes and fsyncs it, then ``os.replace``-s it over the
target and fsyncs the folder. When anything fails the temporary file is removed and the previous file
at the target, if any, is intact. :func:`atomic_write_text`, :func:`atomic_write_bytes` and
:func:`atomic_write_json` are the usual cases; :func:`append_text` is the one non-atomic write (an
append-only log), whose failure also names the file.

A failed write raises :class:`FileWriteError` (an ``OSError``) naming the file: ``could not write
<path>: no space left on the device (the previous file there, if any, is intact)`` for a full disk.

File modes are those ``open()`` would give: a new file gets ``0o666`` less the umask (``0o644``
under the usual ``022``, so others can read the results of a shared runs folder), and a file
written over keeps the mode it had.
"""

from __future__ import annotations

import errno
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

__all__ = [
    "FileWriteError",
    "append_text",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "is_no_space",
    "write_error",
]


class FileWriteError(OSError):
    """A result file that could not be written; the previous file at that path, if any, is intact."""


def is_no_space(err: BaseException) -> bool:
    """True for the errors a full disk gives: ``OSError(ENOSPC/EDQUOT)``, or torch's zip writer ``unexpected pos``."""
    if isinstance(err, OSError) and err.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)):
        return True
    text = str(err)
    return isinstance(err, RuntimeError) and ("unexpected pos" in text or "No space left" in text)


def write_error(path: Path, err: BaseException, cls: type[OSError] = FileWriteError,
                intact: str = " (the previous file there, if any, is intact)") -> OSError | None:  # fmt: skip
    """The one-line ``cls`` error naming ``path`` for a failed write, or None when ``err`` is no write error."""
    if is_no_space(err):
        return cls(errno.ENOSPC, f"could not write {path}: no space left on the device{intact}")
    if isinstance(err, OSError):
        return cls(err.errno, f"could not write {path}: {err.strerror or err}{intact}")
    return None


def _umask() -> int:
    """The process's umask (read from ``/proc`` where it is there, so that it is never changed, even briefly)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _mode_for(path: Path) -> int:
    """The mode ``path`` gets: the one it has, else ``0o666`` less the umask (as ``open()`` creates files)."""
    try:
        return os.stat(path).st_mode & 0o7777
    except OSError:
        return 0o666 & ~_umask()


def _fsync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable; not available everywhere (e.g. Windows)."""
    try:
        dir_fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], Any],
                 error_cls: type[OSError] = FileWriteError) -> Path:  # fmt: skip
    """Write ``path`` atomically: ``write(fh)`` fills a temporary file in its folder, which then replaces ``path``.

    Args:
        path: the target; its folder is created.
        write: called with the temporary file, opened ``"wb"``.
        error_cls: the ``OSError`` subclass raised when the write fails.

    Returns:
        The path written.

    Raises:
        FileWriteError: (or ``error_cls``) the file could not be written, naming it; the previous file
            at ``path`` is intact and no temporary file is left.

    The file gets the mode ``open()`` would give it (see the module docstring).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise write_error(path, err, error_cls) from err  # type: ignore[misc]
    try:
        if hasattr(os, "fchmod"):  # mkstemp's 0600 replaced by the mode open() would give
            os.fchmod(fd, _mode_for(path))
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp_name, path)
    except BaseException as err:
        try:
            os.unlink(tmp_name)
        except FileNotFoundError:
            pass
        named = write_error(path, err, error_cls)
        if named is not None:
            raise named from err
        raise
    _fsync_folder(path.parent)
    return path


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: str | os.PathLike[str], obj: Any, indent: int | None = 1) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically; the serialisation is done before anything is written."""
    return atomic_write_text(path, json.dumps(obj, indent=indent))


def append_text(path: str | os.PathLike[str], text: str) -> None:
    """Append ``text`` to ``path`` (an append-only log); a failed append raises :class:`FileWriteError` naming it.

    An append is not atomic: a full disk may leave a cut last line, which readers of such logs
    skip (:func:`~.rundir.reconcile_log`).
    """
    path = Path(path)
    try:
        with path.open("a", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
    except OSError as err:
        raise write_error(path, err, intact=" (the lines before are intact)") from err  # type: ignore[misc]
