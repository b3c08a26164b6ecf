"""Output folders of ``imatcher train`` / ``compare``: one writer at a time, nothing finished replaced unasked.

:func:`folder_lock` makes a process the only writer of a folder while it runs: it holds an exclusive
``fcntl.flock`` on ``<folder>/.imatcher.lock`` (released by the kernel when the process dies, so a
reused pid cannot keep a folder locked) and writes its pid, host, command and start time there for the
message a second run gets. A second run on the folder refuses at once (:class:`FolderInUseError`, one
line naming the folder and the holder's pid). A lock file left by a process that died is stale and
taken over, with a warning. The lock is released (the file removed) on exit, also on an exception or
``KeyboardInterrupt``. It is re-entrant within a process: the same process may lock a folder again
(nested calls), as a multi-seed compare holds its top folder while each seed takes its own. Where
``fcntl`` is missing (Windows) the pid text alone decides: a lock of a pid that no longer runs on this
host is stale.

:func:`move_aside` moves finished files into a timestamped ``previous-<time>/`` sub-folder, never
deleting anything; the commands call it for ``--overwrite`` (:class:`OutputExistsError` otherwise).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

try:
    import fcntl
except ImportError:  # Windows: the pid text alone
    fcntl = None  # type: ignore[assignment]

__all__ = ["LOCK_NAME", "FolderInUseError", "OutputExistsError", "folder_lock", "lock_holder", "move_aside"]

#: The lock file in a locked output folder.
LOCK_NAME = ".imatcher.lock"

# resolved folder -> [file descriptor (or None without fcntl), nesting depth], this process's locks
_HELD: dict[str, list[Any]] = {}


class FolderInUseError(RuntimeError):
    """Another run writes the output folder; the message names the folder and the holder's pid."""


class OutputExistsError(RuntimeError):
    """The output folder holds finished results that the run would replace; the message says what to do."""


def _describe(holder: dict[str, Any] | None) -> str:
    if not holder:
        return "a process that is taking the lock (its pid not written yet)"
    started = holder.get("started")
    since = time.strftime(" since %Y-%m-%d %H:%M:%S UTC", time.gmtime(started)) if isinstance(started, float) else ""
    command = f", {holder['command']}" if holder.get("command") else ""
    return f"pid {holder.get('pid', '?')} on host {holder.get('host', '?')}{command}{since}"


def lock_holder(folder: str | os.PathLike[str]) -> dict[str, Any] | None:
    """What the lock file of ``folder`` says of its holder (``pid``, ``host``, ``command``, ``started``), or None."""
    try:
        text = (Path(folder) / LOCK_NAME).read_text()
    except OSError:
        return None
    try:
        holder = json.loads(text)
    except ValueError:
        return None
    return holder if isinstance(holder, dict) else None


def _pid_alive(pid: Any) -> bool:
    """Whether ``pid`` runs on this host (True where that cannot be told)."""
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return False
    if os.name != "posix":  # os.kill(pid, 0) would terminate it on Windows
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: it runs, as another user
        return True
    return True


def _holder_alive(holder: dict[str, Any] | None) -> bool:
    """Whether the holder a lock file names may still run (one on another host: it may)."""
    if not holder:
        return False
    if holder.get("host") != socket.gethostname():
        return True
    return holder.get("pid") == os.getpid() or _pid_alive(holder.get("pid"))


def _holder_text(command: str) -> bytes:
    return json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "command": command,
                       "started": time.time()}).encode()  # fmt: skip


def _busy(folder: Path, holder: dict[str, Any] | None, command: str) -> FolderInUseError:
    return FolderInUseError(
        f"{folder} is in use by another run ({_describe(holder)}; lock file {folder / LOCK_NAME}): {command} refuses "
        "to write there at the same time; wait for that run to end or use another --out"
    )


def _stale(folder: Path, holder: dict[str, Any] | None) -> None:
    if holder:
        warnings.warn(f"{folder}: took over the stale lock of {_describe(holder)}, which ended without releasing "
                      "it", stacklevel=4)  # fmt: skip


def _acquire_flock(folder: Path, command: str) -> int:
    """Lock ``folder`` with ``flock``; returns the lock file's descriptor."""
    path = folder / LOCK_NAME
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            os.close(fd)
            if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise _busy(folder, lock_holder(folder), command) from None
            raise OSError(err.errno, f"could not lock {path}: {err.strerror or err}") from err
        try:  # the holder before may have removed the file between our open and our lock: lock the new one
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if not same:
            os.close(fd)
            continue
        previous = os.read(fd, 65536)
        if previous.strip():
            try:
                holder = json.loads(previous)
            except ValueError:
                holder = None
            _stale(folder, holder if isinstance(holder, dict) else {"pid": "?"})
        os.ftruncate(fd, 0)
        os.pwrite(fd, _holder_text(command), 0)
        return fd


def _acquire_pidfile(folder: Path, command: str) -> None:
    """Lock ``folder`` by creating the lock file exclusively (no ``fcntl``)."""
    path = folder / LOCK_NAME
    for _ in range(3):
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            holder = lock_holder(folder)
            if _holder_alive(holder) or (holder is None and time.time() - path.stat().st_mtime < 10):
                raise _busy(folder, holder, command) from None
            _stale(folder, holder)
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            continue
        try:
            os.write(fd, _holder_text(command))
        finally:
            os.close(fd)
        return
    raise _busy(folder, lock_holder(folder), command)


def _release(folder: Path, fd: int | None) -> None:
    path = folder / LOCK_NAME
    if fd is None:
        with contextlib.suppress(OSError):
            path.unlink()
        return
    try:
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
        with contextlib.suppress(OSError):
            path.unlink()
    finally:
        os.close(fd)  # releases the flock


@contextlib.contextmanager
def folder_lock(folder: str | os.PathLike[str], command: str) -> Iterator[Path]:
    """Hold ``folder`` (created if needed) as its only writer for the ``with`` block (see the module docstring).

    Args:
        folder: the output folder.
        command: what writes it (``"imatcher train"``), for the message a second run gets.

    Yields:
        The lock file.

    Raises:
        FolderInUseError: another process holds the folder; nothing was written.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    key = str(folder.resolve())
    if key in _HELD:  # re-entrant within a process
        _HELD[key][1] += 1
        try:
            yield folder / LOCK_NAME
        finally:
            _HELD[key][1] -= 1
        return
    fd = _acquire_flock(folder, command) if fcntl is not None else _acquire_pidfile(folder, command)
    _HELD[key] = [fd, 1]
    try:
        yield folder / LOCK_NAME
    finally:
        entry = _HELD.pop(key)
        _release(folder, entry[0])


def move_aside(folder: str | os.PathLike[str], names: list[str], what: str) -> Path | None:
    """Move the entries ``names`` (files or folders, relative to ``folder``) that exist into ``previous-<time>/``.

    Nothing is deleted: the relative paths are kept under ``<folder>/previous-<time>/`` (``-<n>`` added
    when that exists), and a warning names where they went.

    Args:
        folder: the output folder.
        names: relative paths in ``folder`` (``"model.pt"``, ``"checkpoints/last.pt"``, ``"plots"``).
        what: what they are, for the warning (``"the finished run"``).

    Returns:
        The ``previous-<time>`` folder, or None when none of ``names`` existed.
    """
    folder = Path(folder)
    present = [n for n in names if (folder / n).exists()]
    if not present:
        return None
    stamp = time.strftime("%Y%m%d-%H%M%S")
    aside = folder / f"previous-{stamp}"
    n = 1
    while aside.exists():
        aside = folder / f"previous-{stamp}-{n}"
        n += 1
    for name in present:
        target = aside / name
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(folder / name, target)
    warnings.warn(f"{', '.join(present)} of {what} in {folder} moved to {aside} (nothing deleted)", stacklevel=3)
    return aside
