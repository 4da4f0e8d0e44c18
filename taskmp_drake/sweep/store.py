"""The resumable store of finished cells (JSON lines) and reading its results."""

import csv
import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path

from taskmp_drake.fileio import FolderLock, LockedError, atomic_open
from taskmp_drake.runlog import to_jsonable
from taskmp_drake.sweep.cells import Cell, _as_cells, canonical_json
from taskmp_drake.sweep.errors import StoreWriteError


STORE_VERSION = 1


def _parse_store(data, path="sweep store"):
    """(records by key in file order, byte length of the complete part, number of torn bytes).

    ``ValueError`` naming ``path`` and the line for anything but a torn last line.
    """
    records = {}
    end = data.rfind(b"\n") + 1  # everything after the last newline is a torn line
    for lineno, line in enumerate(data[:end].split(b"\n")[:-1], start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            key, params, rows = rec["key"], rec["params"], rec["rows"]
            version = rec.get("v")
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"{path}: line {lineno} is corrupt ({type(exc).__name__}: {exc}); it "
                             "is not a torn last line, so the file was changed by something "
                             "else") from None
        if version != STORE_VERSION:
            raise ValueError(f"{path}: line {lineno} has format version {version!r}, "
                             f"expected {STORE_VERSION}")
        try:
            cell_key = Cell(params).key
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: line {lineno} has invalid params ({exc})") from None
        if cell_key != key or not isinstance(rows, list):
            raise ValueError(f"{path}: line {lineno}: key does not match its params, or rows "
                             "is not a list (edited or corrupt file)")
        digest = rec.get("rows_sha256")  # absent in lines of older versions
        if digest is not None and digest != _rows_digest(rows):
            raise ValueError(f"{path}: line {lineno}: rows do not match their hash (edited or "
                             "corrupt file)")
        records.setdefault(key, {"key": key, "params": params, "rows": rows})
    return records, end, len(data) - end


def _rows_digest(rows):
    """SHA-256 of a cell's result rows (canonical JSON), so an edited line is refused."""
    return hashlib.sha256(canonical_json(rows).encode("ascii")).hexdigest()


def read_store(store_path):
    """Finished cells of a store: ``{key: {"key", "params", "rows"}}`` in file order.

    A missing file is an empty store; a torn last line is ignored. ``ValueError`` naming the
    file for a corrupt one, or one that cannot be read.
    """
    path = Path(store_path)
    if not path.exists():
        return {}
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read the sweep store {str(path)!r}: {exc}") from None
    return _parse_store(data, str(path))[0]


def _merge_rows(params, rows):
    out = []
    for row in rows:
        merged = dict(params)
        merged.update(row)
        out.append(merged)
    return out


def load_results(store_path, cells=None, missing="error"):
    """Result rows of a store, each merged with its cell's parameters, in cell order.

    Parameters
    ----------
    store_path : str or Path
    cells : list of Cell or dict, optional
        Order (and selection) of cells; default every finished cell, ordered by
        :meth:`Cell.sort_key` (so the order never depends on completion order).
    missing : {"error", "skip"}
        What to do with cells of ``cells`` that are not finished.

    Returns
    -------
    rows : list of dict
        For each cell, its rows as ``{**params, **row}`` (a row's own fields win).
    """
    if missing not in ("error", "skip"):
        raise ValueError(f"missing must be 'error' or 'skip', got {missing!r}")
    records = read_store(store_path)
    if cells is None:
        order = sorted((Cell(r["params"]) for r in records.values()), key=Cell.sort_key)
    else:
        order = _as_cells(cells)
        absent = [c for c in order if c.key not in records]
        if absent and missing == "error":
            raise ValueError(f"{len(absent)} of {len(order)} cells are not finished in "
                             f"{str(store_path)!r}, e.g. {absent[0]!r}")
        order = [c for c in order if c.key in records]
    rows = []
    for c in order:
        rows.extend(_merge_rows(records[c.key]["params"], records[c.key]["rows"]))
    return rows


def write_csv(rows, path):
    """Write rows (dicts) as CSV; columns are all keys in first-seen order.

    Lists and dicts are written as JSON text, ``None`` as an empty field. The file is replaced
    atomically (:func:`taskmp_drake.fileio.atomic_open`): a kill leaves the old table or the new.
    """
    if not isinstance(rows, (list, tuple)) or not all(isinstance(r, Mapping) for r in rows):
        raise TypeError("rows must be a list of dicts")
    columns = list(dict.fromkeys(k for r in rows for k in r))
    with atomic_open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for r in rows:
            out = []
            for c in columns:
                v = r.get(c)
                if v is None:
                    out.append("")
                elif isinstance(v, (list, tuple, dict)):
                    out.append(json.dumps(v))
                else:
                    out.append(v)
            writer.writerow(out)
    return Path(path)


class _Store:
    """Appends finished cells to the JSON-lines file; an exclusive lock guards it.

    ``lock=True`` takes a :class:`~taskmp_drake.fileio.FolderLock` on ``<store>.lock`` (a file
    of its own, so it never conflicts with a caller's lock on the folder, ``<folder>/.lock``);
    ``lock=False`` is for a caller that already holds a lock guarding the whole folder. The store
    is opened without following symlinks.
    """

    def __init__(self, path, lock=True):
        self.path = Path(path)
        self._file = None
        self._lock = None
        parent = self.path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            if lock:
                self._lock = FolderLock(parent, name=self.path.name + ".lock").acquire()
        except LockedError:
            raise ValueError(f"another sweep is writing {str(self.path)!r} (its lock file is "
                             "held); wait for it or use another store") from None
        except OSError as exc:
            raise ValueError(f"cannot write the sweep store {str(self.path)!r}: {exc}") from None
        try:
            flags = (os.O_RDWR | os.O_CREAT | os.O_APPEND | getattr(os, "O_NOFOLLOW", 0)
                     | getattr(os, "O_CLOEXEC", 0))
            try:
                fd = os.open(self.path, flags, 0o644)
            except OSError as exc:
                raise ValueError(f"cannot write the sweep store {str(self.path)!r}: {exc}") from None
            self._file = os.fdopen(fd, "r+b", buffering=0)
            data = self._file.read()
            self.records, end, torn = _parse_store(data, str(self.path))
            if torn:  # cut the torn line off so the next record starts on a fresh line
                os.ftruncate(fd, end)
            self._end = end
        except BaseException:
            self.close()
            raise

    def append(self, cell, rows):
        rec = {"v": STORE_VERSION, "key": cell.key, "params": cell.params, "rows": rows,
               "rows_sha256": _rows_digest(rows)}
        line = (json.dumps(rec, separators=(",", ":"), allow_nan=False) + "\n").encode()
        fd = self._file.fileno()
        try:
            view = memoryview(line)
            while view:  # os.write may write less than asked
                view = view[os.write(fd, view):]
            os.fsync(fd)
        except OSError as exc:
            try:  # drop the partial line, so the store stays a clean prefix
                os.ftruncate(fd, self._end)
            except OSError:
                pass  # a torn last line is ignored on read and cut off on the next open
            raise StoreWriteError(
                f"cannot append to the sweep store {str(self.path)!r} "
                f"({exc.strerror or exc}); the run stops here, the {len(self.records)} cells "
                "stored before are kept; fix the cause and rerun to resume") from None
        self._end += len(line)
        self.records[cell.key] = rec

    def close(self):
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._lock is not None:
            self._lock.release()
            self._lock = None


def _check_rows(rows, cell):
    if not isinstance(rows, (list, tuple)) or not all(isinstance(r, Mapping) for r in rows):
        raise TypeError(f"cell function must return a list of dicts, got "
                        f"{type(rows).__name__} for {cell!r}")

    try:
        # arrays -> lists, numpy scalars -> Python, NaN/inf -> None, keys -> str
        return [to_jsonable(dict(r), stringify_keys=True) for r in rows]
    except TypeError as exc:
        raise TypeError(f"rows of {cell!r}: result values must be JSON values ({exc})") from None
