"""Atomic outputs: write to a temporary beside the target, then rename.

Every output of pcaflow (flow files, trajectories, CSV tables, reports, converted events,
simulated sequences) goes through this module, so that:

* the final name only ever holds a complete file (or directory): a run that fails, is
  interrupted (SIGINT) or terminated (SIGTERM, SIGHUP; see :func:`install_signal_handlers`)
  removes its temporaries on the way out and leaves the final name as it was;
* two processes writing the same path each rename a complete file onto it: the last rename
  wins;
* what a killed run (SIGKILL, power loss) leaves behind -- ``.NAME.XXXXXXXX.part`` files and
  directories, ``.flowcols.XXXXXXXX/`` column folders -- is found and removed by the next run
  writing into the same folder, with a one-line note on stderr.

A live temporary is marked by an exclusive ``flock`` its process holds until the rename; the
kernel drops the lock when the process dies, however it dies. A leftover is removed only when
its lock can be taken and it is older than :data:`LEFTOVER_MIN_AGE_S` (so a temporary created
a moment ago by another process, before it took its lock, is never touched).
"""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import glob
import os
import secrets
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

from pcaflow.errors import ConfigError

#: A leftover temporary younger than this (seconds, by mtime) is left alone.
LEFTOVER_MIN_AGE_S = 1.0

# temporaries of this process not yet renamed or removed: removed at exit as a last resort
_LIVE: set[str] = set()


def note(message: str) -> None:
    """One line on stderr (what a cleanup did)."""
    with contextlib.suppress(Exception):
        print(f"pcaflow: {message}", file=sys.stderr, flush=True)


def _remove(path: str) -> None:
    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)


@atexit.register
def _remove_live() -> None:
    for path in list(_LIVE):
        _remove(path)
    _LIVE.clear()


def _lock(path: str) -> int:
    """An open descriptor of ``path`` (file or directory) holding an exclusive flock on it."""
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BaseException:
        os.close(fd)
        raise
    return fd


def _abandoned(path: str) -> bool:
    """True if no live process holds ``path``'s lock and it is old enough to be a leftover."""
    try:
        if time.time() - os.lstat(path).st_mtime < LEFTOVER_MIN_AGE_S:
            return False
        fd = _lock(path)
    except (BlockingIOError, FileNotFoundError, PermissionError, NotADirectoryError):
        return False
    except OSError:
        return False
    os.close(fd)
    return True


def remove_leftovers(folder: str | os.PathLike, patterns: list[str]) -> list[str]:
    """Remove abandoned temporaries in ``folder`` matching the glob ``patterns``; returns them.

    Each removal is noted on stderr in one line.
    """
    removed = []
    folder = os.fspath(folder)
    for pattern in patterns:
        for path in sorted(glob.glob(os.path.join(glob.escape(folder), pattern))):
            if path in _LIVE or not _abandoned(path):
                continue
            _remove(path)
            if not os.path.lexists(path):
                removed.append(path)
                note(f"removed {path}, left behind by an interrupted run")
    return removed


def _part_patterns(name: str) -> list[str]:
    # tempfile's random part is 8 characters
    return [f".{glob.escape(name)}.{'?' * 8}.part", f".{glob.escape(name)}.{'?' * 8}.old"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path in the target's folder; on success rename it onto ``path``.

    On any exception (including KeyboardInterrupt and :class:`Terminated`) the temporary file
    is removed and ``path`` is left as it was. Leftovers of killed runs for the same target are
    removed first.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_leftovers(target.parent, _part_patterns(target.name))
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".part", dir=target.parent)
    _LIVE.add(tmp)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        yield Path(tmp)
        # mkstemp creates 0600; give the file the mode a plain open() would have
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    finally:
        _LIVE.discard(tmp)
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", **kwargs):
    """``open()`` a temporary file that replaces ``path`` only when the block succeeds."""
    with atomic_path(path) as tmp:
        with open(tmp, mode, **kwargs) as f:
            yield f


@contextlib.contextmanager
def scratch_dir(folder: str | os.PathLike, prefix: str):
    """A locked temporary directory ``folder/PREFIXXXXXXXXX`` removed on every exit path.

    Abandoned directories of the same prefix (from killed runs) are removed first.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    remove_leftovers(folder, [f"{glob.escape(prefix)}{'?' * 8}"])
    tmp = tempfile.mkdtemp(prefix=prefix, dir=folder)
    _LIVE.add(tmp)
    fd = None
    try:
        fd = _lock(tmp)
        yield Path(tmp)
    finally:
        _remove(tmp)
        _LIVE.discard(tmp)
        if fd is not None:
            os.close(fd)


def check_dir_output(path: str | os.PathLike, marker: str) -> Path:
    """``path`` as a directory output that may be replaced whole: absent, an empty directory,
    or a directory holding ``marker`` (an earlier output of the same kind). Anything else is a
    ConfigError: a folder of other files is never deleted."""
    target = Path(path)
    if target.exists() or target.is_symlink():
        if not target.is_dir():
            raise ConfigError(f"{target}: output path exists and is not a directory")
        if any(target.iterdir()) and not (target / marker).exists():
            raise ConfigError(f"{target}: directory exists and is not an earlier pcaflow output "
                              f"(it has no {marker}); choose a new or empty directory")
    return target


def _swap_into_place(tmp: str, target: Path) -> None:
    """Rename directory ``tmp`` onto ``target``, moving an existing ``target`` aside first."""
    for _ in range(20):
        try:
            os.rename(tmp, target)  # succeeds if target is absent or an empty directory
            return
        except OSError:
            if not target.exists():
                continue
        old = target.parent / f".{target.name}.{secrets.token_hex(4)}.old"
        try:
            os.rename(target, old)
        except FileNotFoundError:
            continue  # another process moved it aside first
        try:
            os.rename(tmp, target)
        except OSError:
            continue  # another process put its output there in between: try again
        finally:
            shutil.rmtree(old, ignore_errors=True)
        return
    raise ConfigError(f"{target}: could not replace the directory (other processes keep "
                      f"writing it)")


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, marker: str):
    """Yield a temporary directory beside ``path``; on success it replaces ``path`` whole.

    ``path`` must pass :func:`check_dir_output` (absent, empty, or an earlier output holding
    ``marker``). Readers see the old directory, briefly nothing, then the new complete one;
    never a partial one. On any exception the temporary directory is removed.
    """
    target = check_dir_output(path, marker)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_leftovers(target.parent, _part_patterns(target.name))
    tmp = tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".part", dir=target.parent)
    _LIVE.add(tmp)
    fd = None
    try:
        fd = _lock(tmp)
        yield Path(tmp)
        os.chmod(tmp, 0o777 & ~_umask())
        _swap_into_place(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        _LIVE.discard(tmp)
        if fd is not None:
            os.close(fd)


class Terminated(BaseException):
    """Raised in the main thread when SIGTERM or SIGHUP arrives (after
    :func:`install_signal_handlers`), so that every ``with`` block of this module removes its
    temporaries on the way out. ``signum`` is the signal number."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _raise_terminated(signum, frame):
    raise Terminated(signum)


def install_signal_handlers() -> None:
    """Turn SIGTERM and SIGHUP into :class:`Terminated` (main thread only; the CLI calls it)."""
    for sig in (signal.SIGTERM, signal.SIGHUP):
        with contextlib.suppress(ValueError, OSError):  # not the main thread / not available
            signal.signal(sig, _raise_terminated)
