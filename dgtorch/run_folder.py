"""A run folder: owned by one process at a time, written atomically, never taken over.

A run writes TensorBoard events, ``config.json``, checkpoints, ``metrics.json`` and
``summary.json`` into its folder. Three rules keep those files safe:

- **One writer.** ``RunFolderLock`` holds an advisory ``flock`` on the folder's
  ``.dgtorch.lock`` while a run writes; a second process (a second run with the same
  folder, or a resume while the run still goes) is refused with the holder's pid. The
  kernel drops the lock when its process dies, so a crashed run never leaves it stuck.
- **No take-over.** A new run refuses a folder that already holds a run's files
  (``run_files``); a resumed run writes only where its checkpoint was, unless pointed
  at a folder that holds no run.
- **Whole files.** ``write_atomic`` writes to a unique temporary file beside the target,
  fsyncs it, renames it over the target and fsyncs the folder, so a reader (or a crash)
  sees the old file or the new one, never half of one. Temporaries of a killed writer
  are removed by the next owner of the folder (``remove_stale_temporaries``).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

LOCK_NAME = ".dgtorch.lock"
# The files by which a folder is known to hold a run (TensorBoard events are matched by prefix).
RUN_FILE_NAMES = ("checkpoint.pt", "checkpoint.prev.pt", "config.json", "metrics.json", "summary.json")
EVENTS_PREFIX = "events.out.tfevents."
TEMPORARY_SUFFIX = ".tmp"


class RunFolderError(RuntimeError):
    """A run folder that this process may not write: in use, holding another run, or not
    a folder that can be created."""


EVENTS = "TensorBoard events"  # how run_files names event files, in any subfolder


def run_files(folder: Path) -> list[str]:
    """The run files in ``folder``: the names of ``RUN_FILE_NAMES`` present, then
    ``EVENTS`` when it (or a subfolder) holds TensorBoard event files; empty for a folder
    that holds no run or does not exist."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = [name for name in RUN_FILE_NAMES if (folder / name).exists()]
    if next(folder.rglob(f"{EVENTS_PREFIX}*"), None) is not None:
        found.append(EVENTS)
    return found


def make_folder(folder: Path) -> Path:
    """Create ``folder`` (and its parents); ``RunFolderError`` naming the path and the
    reason when it is a file, lies under a file or cannot be created."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise RunFolderError(f"run folder {folder} is a file, not a folder: choose another --logdir") from None
    except NotADirectoryError:
        raise RunFolderError(f"run folder {folder} lies under a file, not a folder: choose another "
                             "--logdir") from None
    except OSError as error:
        raise RunFolderError(f"cannot create run folder {folder}: {error.strerror or error}") from None
    return folder


class RunFolderLock:
    """Exclusive ownership of a run folder, as a context manager (or ``acquire`` /
    ``release``). Creates the folder. Raises ``RunFolderError`` when another process holds
    it, or when the lock file cannot be written (a read-only folder)."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> RunFolderLock:
        if self._fd is not None:
            return self
        make_folder(self.folder)
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as error:
            raise RunFolderError(f"cannot write run folder {self.folder}: {error.strerror or error}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            holder = _read_holder(fd)
            os.close(fd)
            if error.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise RunFolderError(f"cannot lock run folder {self.folder}: {error.strerror or error}") from None
            raise RunFolderError(f"run folder {self.folder} is in use by another process{holder}: wait for it "
                                 "to end (or stop it), or choose another --logdir") from None
        try:  # who holds it, for the message a second process gets
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        except OSError as error:
            os.close(fd)
            raise RunFolderError(f"cannot write run folder {self.folder}: {error.strerror or error}") from None
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)  # closing drops the flock; the file stays (deleting it would race)

    def __enter__(self) -> RunFolderLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_holder(fd: int) -> str:
    try:
        text = os.pread(fd, 32, 0).decode().strip()
    except (OSError, UnicodeDecodeError):
        return ""
    return f" (pid {text})" if text.isdigit() else ""


def file_identity(path: Path) -> tuple[int, int, int, int] | None:
    """What tells one version of a file from another (device, inode, size, modification
    time), or None when there is no file: a rename over it gives another identity."""
    try:
        info = os.stat(path)
    except FileNotFoundError:
        return None
    return info.st_dev, info.st_ino, info.st_size, info.st_mtime_ns


def fsync_folder(folder: Path) -> None:
    """Flush a folder's entries (a rename into it) to disk; a no-op where folders cannot
    be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path: Path, write: Callable[[BinaryIO], object], keep_previous: Path | None = None) -> Path:
    """Write ``path`` through ``write(handle)`` into a unique temporary file beside it,
    fsync it, rename it over ``path`` and fsync the folder; on any failure the temporary
    file is removed and ``path`` is untouched. With ``keep_previous``, the file that
    ``path`` held is renamed there first (a crash between the two renames leaves it there,
    and no ``path``). Returns ``path``."""
    path = Path(path)
    fd, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMPORARY_SUFFIX, dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # as open() would make it (mkstemp makes it private)
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        if keep_previous is not None and path.exists():
            os.replace(path, keep_previous)
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(temporary)
        raise
    fsync_folder(path.parent)
    return path


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


def remove_stale_temporaries(folder: Path) -> list[str]:
    """Remove the temporary files that a killed writer left in ``folder`` (call it only
    while holding the folder's lock: then no live writer owns one); returns their names."""
    folder = Path(folder)
    removed = []
    for path in folder.glob(f".*{TEMPORARY_SUFFIX}"):
        # ".checkpoint.pt.k3j2x.tmp": a temporary of checkpoint.pt (write_atomic's names)
        if path.is_file() and any(path.name.startswith(f".{name}.") for name in RUN_FILE_NAMES):
            with contextlib.suppress(OSError):
                path.unlink()
                removed.append(path.name)
    return removed


__all__ = ["EVENTS", "LOCK_NAME", "RUN_FILE_NAMES", "RunFolderError", "RunFolderLock", "file_identity", "fsync_folder",
           "make_folder", "remove_stale_temporaries", "run_files", "write_atomic"]
