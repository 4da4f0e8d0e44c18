"""The run log's files: new segments beside earlier ones, exclusive creation, free space, promotion.

Reruns never truncate: when ``run.rrd`` / ``run.mcap`` exist, a log writes ``run.<k>.rrd`` /
``run.<k>.mcap`` beside them (:func:`segment_path`) and a clean close promotes the segment over the
final name (:func:`promote`), removing the segments killed reruns left.
"""

import contextlib
import errno
import os
import re

#: Free bytes the run folder needs before the logs are opened (see :func:`check_free_space`).
MIN_FREE_BYTES = 1 << 20


def _free_bytes(folder):
    """Bytes available to this user in ``folder``'s file system (a large number if unknown)."""
    try:
        st = os.statvfs(folder)
    except (OSError, AttributeError):
        return 1 << 62
    return st.f_bavail * st.f_frsize


def check_free_space(folder, need):
    """Raise ``OSError`` (ENOSPC) when ``folder`` has fewer than ``need`` bytes free.

    Checked before the Rerun file is opened: with a nearly full disk ``RecordingStream.save``
    blocks forever instead of failing, so the run refuses up front with one clear error.
    """
    free = _free_bytes(folder)
    if free < need:
        raise OSError(errno.ENOSPC, f"No space left on device: {free} bytes free in the run "
                                    f"folder, the run logs need at least {need}", str(folder))


def disk_is_full(folder):
    """Whether ``folder`` has less than :data:`MIN_FREE_BYTES` free (a failed write's likely cause)."""
    return _free_bytes(folder) < MIN_FREE_BYTES


def segment_path(path):
    """``run.rrd`` if the name is free, else the first free ``run.<k>.rrd`` (k = 1, 2, ...).

    A name is taken by anything, a dangling symlink included (``os.path.lexists``): a segment is
    always a new file, never written through a link.
    """
    if not os.path.lexists(path):
        return path
    k = 1
    while True:
        candidate = path.with_name(f"{path.stem}.{k}{path.suffix}")
        if not os.path.lexists(candidate):
            return candidate
        k += 1


def create_exclusive(path):
    """Create ``path`` as a new empty file (``O_EXCL | O_NOFOLLOW``); return its binary handle."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    return os.fdopen(os.open(path, flags, 0o666), "wb")


def _other_segments(path, keep):
    """Segments ``run.<k>.rrd`` of ``path`` other than ``keep`` (left by killed reruns)."""
    pattern = re.compile(rf"{re.escape(path.stem)}\.\d+{re.escape(path.suffix)}")
    try:
        names = os.listdir(path.parent)
    except OSError:
        return []
    return [path.parent / n for n in sorted(names)
            if pattern.fullmatch(n) and path.parent / n != keep]


def promote(written, final):
    """Replace ``final`` with the segment ``written`` and remove the other segments of ``final``.

    The segments of earlier killed reruns are superseded (a study re-logs its finished cells
    first, so the promoted file holds everything); the caller holds the run folder's lock.
    """
    if written != final:
        os.replace(written, final)
    for leftover in _other_segments(final, written):
        with contextlib.suppress(FileNotFoundError):
            os.unlink(leftover)
