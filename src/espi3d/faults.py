"""Faults a run must survive: a second run at once, a full disk, a kill, SIGTERM.

* :func:`results_lock`: one writer per results folder. A second ``espi3d`` process that wants to
  write into a folder another one is writing refuses at once, with one line naming the other
  process. The lock is an ``flock`` on ``results/.lock``, so it dies with its process (kill -9
  included) and needs no clean-up; it is re-entrant within a process (``espi3d run`` holds it
  while its stages take it again).
* :func:`remove_stale_temporaries`: files and folders that an interrupted run left under their
  temporary names (``atomic_path``'s ``.<name>.<8 random>.<ext>``, the shape stage's
  ``.shape.<random>/``) are removed when the lock is taken: no other writer can own them then.
  The phase stage's resume files (``.<camera>.h5.part``, ``.<camera>.resume.npz``) are kept.
* :func:`require_space`: a stage that knows the size of what it will write checks the free space
  (and the file-size limit, ``ulimit -f``) first, so that a full disk is one line before the
  work, not a crash inside HDF5 in the middle (HDF5 can end the process with SIGSEGV when a
  write fails half-way; should the disk still fill during the write, because another process
  filled it, the temporary file is removed by the next run and the stage, never recorded, is
  redone).
* :func:`disk_full_message`: the one line for an ``OSError`` of a full disk or a file-size limit
  met anyway.
* :class:`Terminated`: raised by the CLI's SIGTERM handler (what job schedulers and ``docker
  stop`` send), so that temporary data is removed as for Ctrl-C.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import shutil
import sys
import time
from pathlib import Path

from .errors import StageError
from .io import ensure_results_dir

__all__ = ["Terminated", "results_lock", "open_lock", "remove_stale_temporaries", "require_space", "disk_full_message"]

try:  # POSIX
    import fcntl
except ImportError:  # pragma: no cover - Windows: no lock
    fcntl = None


class Terminated(BaseException):
    """The process was asked to stop (SIGTERM); a BaseException so that no ``except Exception`` swallows it."""


_held: dict[str, list] = {}

#: ``atomic_path`` temporaries: ``.<name>.<8 characters of mkstemp>.<suffix>``.
_TEMP_FILE = re.compile(r"^\..+\.[A-Za-z0-9_]{8}\.[A-Za-z0-9]+$")
_TEMP_DIR = re.compile(r"^\.shape\.(old\.)?[A-Za-z0-9_]+$")


def _owner(lock_path: Path) -> str:
    try:
        text = lock_path.read_text().strip()
    except OSError:
        text = ""
    return text or "another process"


def open_lock(results_dir: Path, *, shared: bool = False) -> int:
    """The open ``results_dir/.lock``, flocked: exclusively (a writer) or shared (the camera tasks of
    one experiment on a cluster, :mod:`espi3d.engine`); closing the descriptor releases it.

    Raises
    ------
    StageError
        Another process holds it against this request (the line names the writer).
    """
    lock_path = results_dir / ".lock"
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    if fcntl is not None:
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise StageError(f"the results folder is being written by {_owner(lock_path)}; wait for it to "
                             "finish, or give another --out", results_dir) from None
    return fd


@contextlib.contextmanager
def results_lock(results_dir: str | Path, what: str = "espi3d"):
    """Hold the results folder for writing; refuse at once when another process holds it.

    Raises
    ------
    StageError
        The folder is being written by another process (the line names it).
    """
    results_dir = ensure_results_dir(results_dir)
    key = str(results_dir.resolve())
    if key in _held:
        entry = _held[key]  # this object, not a second look-up: a Ctrl-C may close the outer hold first
        entry[1] += 1
        try:
            yield
        finally:
            entry[1] -= 1
        return
    fd = open_lock(results_dir)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} ({what}, since {time.strftime('%Y-%m-%d %H:%M:%S')})\n".encode())
        remove_stale_temporaries(results_dir)
        _held[key] = [fd, 1]
        try:
            yield
        finally:
            _held.pop(key, None)
    finally:
        os.close(fd)  # releases the flock


def remove_stale_temporaries(results_dir: Path) -> list[Path]:
    """Remove what interrupted runs left under temporary names in the results folder; the removed paths."""
    removed = []
    folders = [results_dir] + [p for p in results_dir.iterdir() if p.is_dir() and not p.name.startswith(".")]
    for folder in folders:
        for p in folder.iterdir():
            if p.is_dir() and folder == results_dir and _TEMP_DIR.match(p.name):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
            elif p.is_file() and _TEMP_FILE.match(p.name):
                with contextlib.suppress(OSError):
                    p.unlink()
                    removed.append(p)
    return removed


def require_space(folder: str | Path, nbytes: float, what: str) -> None:
    """Raise a one-line :class:`StageError` when ``folder``'s file system has less than ``nbytes`` free.

    ``nbytes`` is the size of what is about to be written; 5 % and 64 MiB are added for metadata.
    """
    folder = Path(folder)
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    need = nbytes * 1.05 + (64 << 20)
    if free < need:
        raise StageError(f"not enough disk space for {what}: it needs about {need / 1e9:.2f} GB, "
                         f"{free / 1e9:.2f} GB are free", folder)
    limit = _file_size_limit()
    if limit is not None and nbytes * 1.05 > limit:
        # HDF5 can crash (SIGSEGV) when a write fails in the middle of a file: refuse before.
        raise StageError(f"the file-size limit (ulimit -f) is {limit / 1e6:.1f} MB, below the about "
                         f"{nbytes * 1.05 / 1e6:.1f} MB of {what}; raise it (ulimit -f unlimited)", folder)


def _file_size_limit() -> int | None:
    try:
        import resource
    except ImportError:  # pragma: no cover - Windows
        return None
    soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    return None if soft == resource.RLIM_INFINITY else int(soft)


_FULL = {errno.ENOSPC: "no space left on the device", errno.EFBIG: "file too large (a file-size limit)"}
if hasattr(errno, "EDQUOT"):
    _FULL[errno.EDQUOT] = "disk quota exceeded"


def disk_full_message(exc: BaseException) -> str | None:
    """The one line for an error caused by a full disk or a file-size limit, or None for others.

    The file is the one being written, by its final name (HDF5 reports the temporary one, which
    ``atomic_path`` has removed by the time the line is printed).
    """
    code = getattr(exc, "errno", None)
    text = str(exc)
    reason = _FULL.get(code)
    if reason is None:
        for c, r in _FULL.items():
            if os.strerror(c) in text:
                reason = r
                break
    if reason is None:
        return None
    where = getattr(exc, "filename", None)
    if not where:
        m = re.search(r"filename = '([^']+)'", text)
        where = m.group(1) if m else None
    if where:
        p = Path(where)
        m = _TEMP_NAME.match(p.name)
        where = p.with_name(m.group(1)) if m else p
    free = ""
    with contextlib.suppress(OSError, TypeError):
        free = f"; {shutil.disk_usage(Path(where).parent if where else Path.cwd()).free / 1e9:.2f} GB free there"
    return f"{where or 'a results file'}: {reason} while writing{free}; nothing half-written was kept"


_TEMP_NAME = re.compile(r"^\.(.+)\.[A-Za-z0-9_]{8}\.[A-Za-z0-9]+$")


def install_sigterm_handler() -> None:
    """Turn SIGTERM into :class:`Terminated` in the main thread (replacing native libraries' handlers)."""
    import signal

    def handler(signum, frame):
        raise Terminated()

    if sys.platform != "win32":
        signal.signal(signal.SIGTERM, handler)
