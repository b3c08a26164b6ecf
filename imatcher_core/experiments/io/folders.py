"""Crash safety of output folders and caches: one writer at a time, nothing finished replaced unasked or lost.

The one lock helper (:func:`try_lock`, under :func:`folder_lock` and the synthetic data cache's
generations) and the one sweeper of what killed writers leave (:func:`remove_stale`) live here.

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

Without space for the lock file (a full disk) the error names it and says nothing in the folder
changed; no lock file is left.

:func:`move_aside` moves finished files into a timestamped ``previous-<time>/`` sub-folder, never
deleting anything; the commands call it for ``--overwrite`` (:class:`OutputExistsError` otherwise).
Under :func:`folder_lock` the move is undone when the run fails: the lock's release on an exception
(a full disk, a crash, ``KeyboardInterrupt``) moves the earlier files back into place and the new,
unfinished ones to ``interrupted-<time>/``, and the error's message (a write error's) or a warning
says so; a run that completes keeps ``previous-<time>/`` as the record. A folder locked inside a
locked parent (a multi-seed compare's ``seed-<s>/``) hands its moved files to the parent's lock, so
a later failure restores every folder of that run: a rerun with ``--overwrite`` either completes or
leaves the finished results where they were.

:func:`remove_stale` removes the temporary files of killed atomic writes (``.<name>.<random>.tmp``)
and the temporary folders of killed generations (``.<name>-<random>/``, when nobody holds their
``.lock``), with one warning naming them.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import socket
import time
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .atomic import write_error

try:
    import fcntl
except ImportError:  # Windows: the pid text alone
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "LOCK_NAME",
    "STALE_UNLOCKED_S",
    "FolderInUseError",
    "OutputExistsError",
    "folder_lock",
    "free_name",
    "lock_holder",
    "move_aside",
    "remove_stale",
    "try_lock",
]

#: The lock file in a locked output folder.
LOCK_NAME = ".imatcher.lock"

#: A temporary folder without a lock file (an older version's) is stale after this long.
STALE_UNLOCKED_S = 3600.0


@dataclass
class _Aside:
    """Files :func:`move_aside` moved from ``folder`` (``present`` of ``names``) into ``aside``."""

    folder: Path
    aside: Path
    names: list[str]
    present: list[str]


@dataclass
class _Held:
    """One folder this process locks: the lock file's descriptor (None without fcntl), nesting, files moved aside."""

    fd: int | None
    depth: int = 1
    asides: list[_Aside] = field(default_factory=list)


# resolved folder -> what this process holds there
_HELD: dict[str, _Held] = {}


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


def try_lock(path: str | os.PathLike[str]) -> int | None:
    """An exclusive, non-blocking ``flock`` on ``path`` (created if missing, mode as the umask gives).

    The one lock primitive: :func:`folder_lock` and the data cache's generations take it, and
    :func:`remove_stale` tells a live writer's folder from a dead one's by it. The kernel releases the
    lock when the process dies.

    Returns:
        The file descriptor holding the lock (close it to release), or None when another process holds
        it, or where ``flock`` does not exist (Windows: never taken, so never taken over).

    Raises:
        FileWriteError: the lock file cannot be created or opened (e.g. a full disk), naming it.
    """
    if fcntl is None:
        return None
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as err:
        raise write_error(path, err, intact="") from err  # type: ignore[misc]
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        os.close(fd)
        if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return None
        raise OSError(err.errno, f"could not lock {path}: {err.strerror or err}") from err
    return fd


def _no_lock(folder: Path, err: OSError) -> OSError:
    """The error of a lock file that could not be written: it names the file; the folder is unchanged."""
    path = folder / LOCK_NAME
    with contextlib.suppress(OSError):
        if path.stat().st_size == 0:
            path.unlink()
    named = write_error(path, err, intact=f" (nothing in {folder} was changed, no lock file left)")
    return named if named is not None else err


def _acquire_flock(folder: Path, command: str) -> int:
    """Lock ``folder`` with ``flock``; returns the lock file's descriptor."""
    path = folder / LOCK_NAME
    while True:
        try:
            fd = try_lock(path)
        except OSError as err:
            raise _no_lock(folder, err) from err
        if fd is None:
            raise _busy(folder, lock_holder(folder), command) from None
        try:  # the holder before may have removed the file between our open and our lock: lock the new one
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if not same:
            os.close(fd)
            continue
        try:
            previous = os.read(fd, 65536)
            if previous.strip():
                try:
                    holder = json.loads(previous)
                except ValueError:
                    holder = None
                _stale(folder, holder if isinstance(holder, dict) else {"pid": "?"})
            os.ftruncate(fd, 0)
            os.pwrite(fd, _holder_text(command), 0)
        except OSError as err:
            os.close(fd)
            raise _no_lock(folder, err) from err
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
        except OSError as err:
            os.close(fd)
            with contextlib.suppress(OSError):
                path.unlink()
            raise _no_lock(folder, err) from err
        os.close(fd)
        return
    raise _busy(folder, lock_holder(folder), command)


def remove_stale(folder: str | os.PathLike[str], names: Iterable[str], what: str) -> list[Path]:
    """Remove what killed writers left in ``folder`` for each of ``names``, with one warning naming it.

    The one sweeper. For a name (a path relative to ``folder``: ``"model.pt"``,
    ``"checkpoints/last.pt"``, ``"synthetic-tudl"``) in its folder: the temporary files of killed
    atomic writes, ``.<name>.<random>.tmp``; and the temporary folders of killed generations,
    ``.<name>-<random>/``, when nobody holds the :func:`try_lock` on their ``.lock`` (their writer has
    exited) or, without a ``.lock``, when untouched for :data:`STALE_UNLOCKED_S` seconds. Call it
    while holding the folder (nobody else writes those names); a generation running in another
    process keeps its lock and its folder.

    Args:
        folder: the output or cache folder.
        names: the targets whose leftovers to remove.
        what: what left them, for the warning (``"interrupted checkpoint writes"``).

    Returns:
        The files and folders removed.
    """
    files: list[Path] = []
    folders: list[Path] = []
    for name in names:
        rel = Path(name)
        parent = Path(folder) / rel.parent
        if not parent.is_dir():
            continue
        files += [tmp for tmp in sorted(parent.glob(f".{rel.name}.*.tmp")) if tmp.is_file() and _unlink(tmp)]
        folders += [tmp for tmp in sorted(parent.glob(f".{rel.name}-*")) if tmp.is_dir() and _remove_dead_folder(tmp)]
    removed = files + folders
    if removed:
        counts = [f"{len(x)} temporary {kind}" for x, kind in ((files, "file(s)"), (folders, "folder(s)")) if x]
        warnings.warn(f"removed {' and '.join(counts)} left by {what}: {', '.join(str(p) for p in removed)}",
                      stacklevel=2)  # fmt: skip
    return removed


def _unlink(path: Path) -> bool:
    try:
        path.unlink()
    except FileNotFoundError:
        return False
    return True


def _remove_dead_folder(folder: Path) -> bool:
    """Remove a generation's temporary ``folder`` when its writer is gone (see :func:`remove_stale`)."""
    lock = folder / ".lock"
    if lock.exists():
        try:
            fd = try_lock(lock)
        except OSError:
            return False
        if fd is None:  # a live writer holds it (or no flock: never judged dead)
            return False
        try:
            shutil.rmtree(folder, ignore_errors=True)
        finally:
            os.close(fd)
        return True
    if time.time() - folder.stat().st_mtime > STALE_UNLOCKED_S:
        shutil.rmtree(folder, ignore_errors=True)
        return True
    return False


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
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise write_error(folder, err, intact=" (nothing was changed)") from err  # type: ignore[misc]
    key = str(folder.resolve())
    if key in _HELD:  # re-entrant within a process
        _HELD[key].depth += 1
        try:
            yield folder / LOCK_NAME
        finally:
            _HELD[key].depth -= 1
        return
    fd = _acquire_flock(folder, command) if fcntl is not None else _acquire_pidfile(folder, command)
    _HELD[key] = held = _Held(fd)
    try:
        yield folder / LOCK_NAME
    except GeneratorExit:
        _HELD.pop(key, None)
        _release(folder, fd)
        raise
    except BaseException as err:
        _HELD.pop(key, None)
        state = "; ".join(_restore(a) for a in reversed(held.asides))
        _release(folder, fd)
        if state:
            _reraise_with_state(err, state)
        raise
    _HELD.pop(key, None)
    parent = _holding_parent(folder)
    if parent is not None:  # committed with the run that holds the parent folder
        parent.asides.extend(held.asides)
    _release(folder, fd)


def _holding_parent(folder: Path) -> _Held | None:
    """This process's lock on the nearest folder above ``folder``, if any."""
    for above in folder.resolve().parents:
        held = _HELD.get(str(above))
        if held is not None:
            return held
    return None


def _reraise_with_state(err: BaseException, state: str) -> None:
    """Raise ``err`` again, its message (an ``OSError``'s) or a warning saying what state the folder is in."""
    if isinstance(err, OSError):
        try:
            named = type(err)(err.errno, f"{err.strerror or err}; {state}")
        except Exception:  # an OSError subclass of another signature: the warning below
            named = None
        if named is not None:
            raise named from err
    warnings.warn(state, stacklevel=4)


def _move(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.replace(src, dst)


def _restore(entry: _Aside) -> str:
    """Undo one :func:`move_aside` of a run that failed; returns what the folder holds now (for the message).

    The new files at ``names`` go to ``interrupted-<time>/`` (``previous-<time>/`` renamed, so that no
    new folder is needed on a full disk) and the earlier ones back into place.
    """
    folder, aside = entry.folder, entry.aside
    try:
        for name in entry.names:
            new, old = folder / name, aside / name
            if name in entry.present:
                swap = free_name(old.parent, f".{old.name}.new")
                if new.exists():
                    os.replace(new, swap)
                os.replace(old, new)
                if swap.exists():
                    os.replace(swap, old)
            elif new.exists():
                _move(new, old)
    except OSError as err:
        return (f"{folder}: moving its earlier results back failed ({err.strerror or err}): they are in {aside}, "
                f"the new files of this run in {folder}")  # fmt: skip
    back = ", ".join(entry.present)
    if any(aside.iterdir()):
        stamp = aside.name.removeprefix("previous-")
        target = free_name(folder, f"interrupted-{stamp}")
        os.replace(aside, target)
        return f"{folder} is as before this run: its earlier {back} moved back into place, the new files in {target}"
    aside.rmdir()
    return f"{folder} is as before this run: its earlier {back} moved back into place"


def free_name(folder: Path, base: str) -> Path:
    """``folder/base``, or ``folder/base-<n>`` (the first free ``n``) when that exists."""
    target, n = folder / base, 1
    while target.exists():
        target, n = folder / f"{base}-{n}", n + 1
    return target


def move_aside(folder: str | os.PathLike[str], names: list[str], what: str) -> Path | None:
    """Move the entries ``names`` (files or folders, relative to ``folder``) that exist into ``previous-<time>/``.

    Nothing is deleted: the relative paths are kept under ``<folder>/previous-<time>/`` (``-<n>`` added
    when that exists), and a warning names where they went.

    Args:
        folder: the output folder.
        names: relative paths in ``folder`` (``"model.pt"``, ``"checkpoints/last.pt"``, ``"plots"``).
        what: what they are, for the warning (``"the finished run"``).

    Under :func:`folder_lock` of ``folder`` the move is undone when the run then fails (see the module
    docstring).

    Returns:
        The ``previous-<time>`` folder, or None when none of ``names`` existed.

    Raises:
        FileWriteError: the ``previous-<time>`` folder could not be made (a full disk): nothing was moved.
    """
    folder = Path(folder)
    present = [n for n in names if (folder / n).exists()]
    if not present:
        return None
    aside = free_name(folder, f"previous-{time.strftime('%Y%m%d-%H%M%S')}")
    entry = _Aside(folder, aside, list(names), [])
    try:
        for name in present:
            _move(folder / name, aside / name)
            entry.present.append(name)
    except OSError as err:
        state = _restore(entry) if entry.present else f"nothing in {folder} was moved"
        raise write_error(aside / name, err, intact=f" ({state})") from err  # type: ignore[misc]
    held = _HELD.get(str(folder.resolve()))
    if held is not None:
        held.asides.append(entry)
    warnings.warn(f"{', '.join(present)} of {what} in {folder} moved to {aside} (nothing deleted)", stacklevel=3)
    return aside
