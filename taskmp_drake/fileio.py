"""Safe file writes and folder locks: the only way the package puts bytes on disk.

A write goes to a temporary file created exclusively (``O_CREAT | O_EXCL``, unpredictable name,
never following a symlink) in the target's own folder, is flushed and fsynced, and then replaces
the target with ``os.replace``; the folder is fsynced too. A kill at any moment therefore leaves
either the old file or the new one, never a mixture, and a symlink planted at a predictable name
cannot redirect the write. The writer holds an ``flock`` on its temporary file; the next write of
the same target removes the temporaries of writers that died (a killed save leaves one behind),
recognised by a lock nobody holds.

A :class:`FolderLock` is an exclusive, non-blocking ``flock`` on ``<folder>/.lock`` held for as long
as the context is open; a second holder gets :class:`LockedError` at once, with one line saying
which folder is busy. The lock dies with its process, so a killed run never leaves a stale lock.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import os
import tempfile
import time
from pathlib import Path

__all__ = ["LockedError", "FolderLock", "atomic_open", "atomic_write", "fsync_dir",
           "remove_stale_temporaries", "content_digest", "check_writable_dir", "available_memory"]

#: a temporary younger than this is never removed (its writer may not hold its lock yet)
STALE_AFTER_S = 10.0


class LockedError(RuntimeError):
    """Another process holds the folder's lock."""


def fsync_dir(folder) -> None:
    """Flush a folder's entry table to disk (so a rename inside it survives a power cut)."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path, mode: str = "wb", encoding: str | None = None, newline: str | None = None):
    """Open a temporary file beside ``path``; on a clean exit it atomically becomes ``path``.

    ``mode`` is ``"wb"`` or ``"w"``. On an exception the temporary file is removed and the old
    ``path`` (if any) is untouched. The temporary name comes from :func:`tempfile.mkstemp`
    (exclusive creation, random suffix), so it never follows a planted symlink.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open mode must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder; give a file name to write")
    folder = path.parent if str(path.parent) else Path(".")
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # "my writer is alive" (dies with it)
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; give what open() would
        if mode == "wb":
            fh = os.fdopen(fd, "wb")
        else:
            fh = os.fdopen(fd, "w", encoding=encoding or "utf-8", newline=newline)
        with fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    fsync_dir(folder)


def remove_stale_temporaries(path, suffix: str = ".tmp") -> list:
    """Remove the temporaries ``.<name>.*<suffix>`` beside ``path`` whose writer died.

    A temporary is stale when nobody holds its ``flock`` (every writer of :func:`atomic_open`
    holds one until it renames or removes the file) and it is older than
    :data:`STALE_AFTER_S`. Symlinks are never followed (a planted link is left alone). Returns
    the removed paths.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    prefix = f".{path.name}."
    removed = []
    try:
        names = [n for n in os.listdir(folder) if n.startswith(prefix) and n.endswith(suffix)]
    except OSError:
        return removed
    now = time.time()
    for name in names:
        tmp = folder / name
        try:
            fd = os.open(tmp, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
        except OSError:
            continue
        try:
            if now - os.fstat(fd).st_mtime < STALE_AFTER_S:
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                continue  # a live writer
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
                removed.append(tmp)
        finally:
            os.close(fd)
    return removed


def check_writable_dir(folder, what: str = "output folder") -> Path:
    """Create ``folder`` if needed and prove it writable by creating and removing a file in it.

    Called before any work, so that a run never computes everything and then fails to write.
    Raises ``ValueError`` with one line naming the folder.
    """
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot create the {what} {str(folder)!r}: {exc.strerror or exc}") from None
    if not folder.is_dir():
        raise ValueError(f"the {what} {str(folder)!r} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-check.", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"the {what} {str(folder)!r} is not writable: {exc.strerror or exc}") from None
    return folder


def available_memory() -> int:
    """Bytes of memory available to a new allocation (``MemAvailable``; a large number if unknown)."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return 1 << 62


def content_digest(arrays) -> str:
    """SHA-256 (hex) of named arrays: names, dtypes, shapes and C-order bytes, in name order."""
    import numpy as np  # only the callers that hash arrays need numpy

    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _umask() -> int:
    """The process umask, read without changing it where the system allows (Linux)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # elsewhere: read it by setting it (briefly) and restoring it
    os.umask(mask)
    return mask


def atomic_write(path, data) -> Path:
    """Write ``data`` (``bytes`` or ``str``, UTF-8) to ``path`` atomically; return the path."""
    if isinstance(data, str):
        data = data.encode("utf-8")
    elif not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"atomic_write needs bytes or str, got {type(data).__name__}")
    with atomic_open(path, "wb") as fh:
        fh.write(data)
    return Path(path)


class FolderLock:
    """Exclusive lock on a folder for the life of a run: ``with FolderLock(run_dir): ...``.

    Raises :class:`LockedError` immediately (never waits) when another process holds it. The lock
    file ``.lock`` is opened without following symlinks and is left in place (harmless: the lock is
    the ``flock``, not the file's existence).
    """

    def __init__(self, folder, name: str = ".lock"):
        self.folder = Path(folder)
        self.path = self.folder / name
        self._fd: int | None = None

    def acquire(self) -> "FolderLock":
        if self._fd is not None:
            return self
        flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        fd = os.open(self.path, flags, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise LockedError(
                    f"{self.folder} is in use by another run (lock {self.path}); "
                    "wait for it to finish or choose another folder") from None
            raise
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
        return False
