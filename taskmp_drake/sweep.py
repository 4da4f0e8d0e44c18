"""Sweeps: run a grid of independent, deterministic cells, resumably, on local processes or Dask.

A *cell* is one point of a study grid (e.g. task x method x n_components x trial), given as a
JSON-serialisable dict of parameters and identified by a stable key (sha256 of its canonical
JSON). A cell function ``fn(params) -> list of dict`` computes the result rows of one cell; it
must be deterministic under the cell's parameters (derive every seed from them), so that a
resumed sweep gives exactly the table of an uninterrupted one.

Where cells run (:func:`run_sweep`):

* ``n_jobs=1``: in this process, in cell order (deterministic, easy to debug, ``fn`` may be any
  callable);
* default: local worker processes on all cores (``ProcessPoolExecutor`` with a ``forkserver``
  context, ``spawn`` where that is missing); every worker pins BLAS to one thread
  (:func:`taskmp_drake._threads.pin_blas_threads`) before its first cell. ``fn`` must be
  importable by the workers: a module-level function of an importable module (not a lambda, a
  closure or a function defined in a notebook), and a script that starts a sweep must guard it
  with ``if __name__ == "__main__":``;
* ``scheduler="tcp://host:8786"`` (a running Dask scheduler), ``scheduler="local"`` (a
  ``distributed.LocalCluster`` with ``n_jobs`` single-threaded worker processes, started and
  closed here) or a ``distributed.Client``: the same cells as Dask tasks. The scheduler is
  contacted (``connect_timeout`` seconds) before any cell runs; an unreachable one raises
  :class:`SchedulerUnreachableError`. Workers need ``taskmp_drake`` and ``fn``'s module.

Resumable store (JSON lines): each finished cell is appended as it completes, as one line
``{"v": 1, "key": ..., "params": {...}, "rows": [...], "rows_sha256": ...}`` (the key hashes the
parameters, ``rows_sha256`` the rows, so an edited line is refused), flushed and ``fsync``-ed, by
the parent process only. A line torn by a kill (no final newline) never counts as finished: it is
ignored on read and cut off before the next append. Re-running the same sweep on the same store
skips finished cells. Results are always returned in *cell order*, whatever the completion
order. An advisory lock (``<store>.lock``) stops two sweeps from appending to one store at once;
a write error (e.g. a full disk) stops the run with :class:`StoreWriteError`, earlier cells kept.
Local worker processes end themselves when the sweep's process dies (even by SIGKILL).

Example
-------
>>> cells = grid(task=["task1", "task2"], n_components=[2, 4], trial=range(5))   # doctest: +SKIP
>>> rows = run_sweep(my_module.run_cell, cells, "logs/single/cells.jsonl")       # doctest: +SKIP
>>> write_csv(rows, "logs/single/results.csv")                                    # doctest: +SKIP
"""

import csv
import hashlib
import itertools
import json
import math
import numbers
import os
import pickle
import time
from collections.abc import Mapping
from pathlib import Path

from taskmp_drake._threads import pin_blas_threads
from taskmp_drake.fileio import FolderLock, LockedError, atomic_open
from taskmp_drake.runlog import to_jsonable

# This module avoids importing numpy/scikit-learn at import time: worker processes import it
# before their first cell, and scikit-learn alone takes ~2 s to import here.

STORE_VERSION = 1


class SweepError(RuntimeError):
    """A cell function raised; the message names the cell. Finished cells stay in the store."""


class SchedulerUnreachableError(ConnectionError):
    """The Dask scheduler could not be reached (or had no workers) within the connect timeout."""


class SchedulerLostError(ConnectionError):
    """The Dask scheduler went away during the sweep (no cell is to blame); finished cells stay."""


class StoreWriteError(SweepError, OSError):
    """A finished cell could not be appended to the store (e.g. a full disk); the run stops.

    The cells stored before stay; the partial line is cut off, so a rerun resumes cleanly. It is
    both a :class:`SweepError` and an ``OSError``, so a command line that reports ``OSError``
    in one line reports this one too.
    """


# --------------------------------------------------------------------------------------------
# Cells


def _normalise(value, where):
    """Plain JSON value (tuples -> lists, numpy scalars -> Python) or TypeError/ValueError."""
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise TypeError(f"{where}: parameter names must be str, got {k!r}")
            out[k] = _normalise(v, f"{where}.{k}")
        return out
    if isinstance(value, (list, tuple)):
        return [_normalise(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if hasattr(value, "dtype") and hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        value = value.item()  # numpy scalar
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{where}: cell parameters must be finite, got {value}")
        return value
    raise TypeError(
        f"{where}: cell parameters must be JSON values (None, bool, int, float, str, lists, "
        f"dicts), got {type(value).__name__} {value!r}"
    )


def canonical_json(params):
    """Canonical JSON text of a parameter dict: sorted keys, no spaces, ASCII."""
    return json.dumps(params, sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                      allow_nan=False)


def _sort_value(v):
    if isinstance(v, bool):
        return (0, int(v), "")
    if isinstance(v, (int, float)):
        return (0, v, "")
    if isinstance(v, str):
        return (1, 0, v)
    if v is None:
        return (2, 0, "")
    return (3, 0, json.dumps(v, sort_keys=True))


class Cell(Mapping):
    """One sweep cell: an immutable, hashable mapping of JSON parameters with a stable key.

    Parameters
    ----------
    params : mapping, optional
        Parameter names (str) -> JSON values (None, bool, int, float, str, lists, dicts; tuples
        and numpy scalars are converted). Keyword arguments are merged in.

    Attributes
    ----------
    key : str
        sha256 hex digest of the canonical JSON (:func:`canonical_json`); equal parameters give
        equal keys in every process and session. Note ``3`` and ``3.0`` are different values.
    """

    __slots__ = ("_params", "_json", "key")

    def __init__(self, params=None, **kwargs):
        if params is None:
            params = {}
        if not isinstance(params, Mapping):
            raise TypeError(f"a cell must be a mapping of parameters, got {type(params).__name__}")
        merged = dict(params)
        merged.update(kwargs)
        if not merged:
            raise ValueError("a cell needs at least one parameter")
        self._params = _normalise(merged, "cell")
        self._json = canonical_json(self._params)
        self.key = hashlib.sha256(self._json.encode("ascii")).hexdigest()

    @property
    def params(self):
        """A fresh plain-dict copy of the parameters (safe to mutate)."""
        return json.loads(self._json)

    def to_json(self):
        return self._json

    def sort_key(self):
        """Deterministic order for cells (numbers compare as numbers)."""
        return tuple((k, _sort_value(self._params[k])) for k in sorted(self._params))

    def __getitem__(self, name):
        return self._params[name]

    def __iter__(self):
        return iter(self._params)

    def __len__(self):
        return len(self._params)

    def __hash__(self):
        return hash(self.key)

    def __eq__(self, other):
        if isinstance(other, Cell):
            return self.key == other.key
        return Mapping.__eq__(self, other)

    def __repr__(self):
        return f"Cell({self._json})"

    def __reduce__(self):
        return (Cell, (self._params,))


def grid(**axes):
    """All combinations of the given axes as cells, in ``itertools.product`` order.

    Each axis is a list, tuple, range or 1-D array of values; any other value (e.g. a string)
    is a single fixed value. ``grid(task="task1", n_components=[2, 3], trial=range(2))`` gives
    4 cells, the last axis varying fastest.
    """
    if not axes:
        raise ValueError("grid needs at least one axis, e.g. grid(trial=range(5))")
    names, values = [], []
    for name, axis in axes.items():
        if isinstance(axis, (list, tuple, range)) or (hasattr(axis, "ndim") and axis.ndim == 1):
            axis = list(axis)
            if not axis:
                raise ValueError(f"grid axis {name!r} is empty")
        else:
            axis = [axis]
        names.append(name)
        values.append(axis)
    return [Cell(dict(zip(names, combo))) for combo in itertools.product(*values)]


def _as_cells(cells):
    if isinstance(cells, (Mapping, str, bytes)) or not hasattr(cells, "__iter__"):
        raise TypeError(f"cells must be a list of Cell or dict, got {type(cells).__name__}")
    out = [c if isinstance(c, Cell) else Cell(c) for c in cells]
    if not out:
        raise ValueError("cells is empty: a sweep needs at least one cell")
    seen = {}
    for i, c in enumerate(out):
        if c.key in seen:
            raise ValueError(f"duplicate cells: #{seen[c.key]} and #{i} are both {c!r}")
        seen[c.key] = i
    return out


# --------------------------------------------------------------------------------------------
# Store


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


# --------------------------------------------------------------------------------------------
# Running


_PINNED = False


def _run_cell(fn, params):
    """Worker entry point: pin BLAS threads once per process, then run the cell."""
    global _PINNED
    if not _PINNED:
        pin_blas_threads()
        _PINNED = True
    return fn(params)


def _exit_when_gone(parent_pid):
    """Block until process ``parent_pid`` has exited, then end this process at once."""
    try:
        import select

        fd = os.pidfd_open(parent_pid)
    except ProcessLookupError:
        os._exit(70)
    except (AttributeError, OSError):  # no pidfd (old kernel / not Linux): poll
        while True:
            try:
                os.kill(parent_pid, 0)
            except ProcessLookupError:
                os._exit(70)
            except OSError:
                pass
            time.sleep(0.5)
    poller = select.poll()  # poll, not select: any fd number works
    poller.register(fd, select.POLLIN)
    while not poller.poll():  # readable once the process has exited
        pass
    os._exit(70)


def exit_with_parent(parent_pid):
    """Make this (worker) process end itself as soon as process ``parent_pid`` is gone.

    For pool initialisers: a worker blocked on its task queue, or busy with a task, would
    otherwise outlive a killed parent for ever (and through its inherited pipes keep the fork
    server and the resource tracker alive). A daemon thread waits on the parent (a ``pidfd``;
    polling where there is none) and calls ``os._exit`` when it exits -- at the latest when the
    running task next releases the interpreter lock.
    """
    import threading

    threading.Thread(target=_exit_when_gone, args=(int(parent_pid),), daemon=True,
                     name="taskmp-parent-watch").start()


def _worker_init(parent_pid=None):
    """Worker initialiser: pin BLAS threads, and die with the sweep's parent process.

    Workers are children of the fork server, not of the sweep's process, so the usual
    parent-death signal would watch the wrong process; :func:`exit_with_parent` watches the
    sweep's process itself.
    """
    global _PINNED
    pin_blas_threads()
    _PINNED = True
    if parent_pid is not None:
        exit_with_parent(parent_pid)


def connect(scheduler, n_jobs, connect_timeout):
    """(client, cleanup callables) for a scheduler spec; errors before any work starts."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:  # pragma: no cover - distributed is installed here
        raise ImportError("running on Dask needs the 'distributed' package: "
                          "pip install 'taskmp_drake[distributed]'") from None
    if isinstance(scheduler, Client):
        return scheduler, []
    if not isinstance(scheduler, str):
        raise TypeError("scheduler must be None, 'local', an address like 'tcp://host:8786' or a "
                        f"distributed.Client, got {type(scheduler).__name__}")
    if scheduler == "local":
        import dask

        # localhost only, and no dashboard: the scheduler's HTTP server (always started by
        # distributed) gets a random local port and no routes. For a dashboard, start your own
        # LocalCluster and pass its Client.
        with dask.config.set({"distributed.scheduler.http.routes": [],
                              "distributed.worker.http.routes": []}):
            cluster = LocalCluster(n_workers=n_jobs, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address="127.0.0.1:0",
                                   scheduler_kwargs={"dashboard": False})
        client = Client(cluster)
        return client, [client.close, cluster.close]
    if "://" not in scheduler:
        raise ValueError(f"scheduler address must look like 'tcp://host:8786' (or be 'local'), "
                         f"got {scheduler!r}")
    try:
        client = Client(scheduler, timeout=connect_timeout)
    except Exception as exc:  # OSError/TimeoutError, or garbage from a non-Dask server
        raise SchedulerUnreachableError(
            f"cannot reach the Dask scheduler at {scheduler!r} within {connect_timeout:g} s "
            f"({type(exc).__name__}: {exc}); start one with `dask scheduler` and `dask worker "
            f"{scheduler}`, or run without --scheduler for local processes"
        ) from None
    try:
        client.wait_for_workers(1, timeout=connect_timeout)
    except Exception:
        client.close()
        raise SchedulerUnreachableError(
            f"the Dask scheduler at {scheduler!r} has no workers (waited {connect_timeout:g} s)"
        ) from None
    return client, [client.close]


def _fail(cell, exc):
    return SweepError(f"cell {cell.to_json()} failed: {type(exc).__name__}: {exc}")


def run_sweep(fn, cells, store_path, n_jobs=None, scheduler=None, progress=False,
              connect_timeout=5.0, on_result=None, lock=True):
    """Run every unfinished cell of a sweep and return all result rows in cell order.

    Parameters
    ----------
    fn : callable
        ``fn(params: dict) -> list of dict``; deterministic under ``params``. For processes and
        Dask it must be picklable by reference (module-level in an importable module).
    cells : list of Cell or dict
        Non-empty, without duplicates (see :func:`grid`).
    store_path : str or Path
        JSON-lines store of finished cells (created if missing; reused to resume).
    n_jobs : int, optional
        Local worker processes (default: all cores, ``os.cpu_count()``; ``-1`` means the same);
        ``1`` runs in this process. With ``scheduler="local"`` the number of Dask workers; with
        a scheduler address or Client it is ignored.
    scheduler : None, "local", str address or distributed.Client
        Run on Dask instead of local processes (see module docstring).
    progress : bool, default False
        Show a tqdm progress bar (stderr) over all cells, starting at the finished count.
    connect_timeout : float
        Seconds to wait for a Dask scheduler (and its first worker) before failing.
    on_result : callable, optional
        ``on_result(cell, rows)`` is called in this process right after each newly computed
        cell is stored (completion order), with the :class:`Cell` and its rows merged with the
        parameters; e.g. to stream result rows and curves to a :class:`~taskmp_drake.runlog.RunLog`
        as the sweep goes. Not called for cells finished in an earlier run.
    lock : bool
        Take the store's own lock (``<store>.lock``; default). ``False`` only when the caller
        already holds a lock that guards the store's whole folder (e.g. a
        :class:`~taskmp_drake.fileio.FolderLock` on the run folder for the run's life).

    Returns
    -------
    rows : list of dict
        ``load_results(store_path, cells)``: per cell in the given order, its rows merged with
        its parameters.

    Raises
    ------
    SweepError
        A cell function raised (message names the cell); cells finished before stay stored.
    SchedulerUnreachableError
        The scheduler did not answer within ``connect_timeout``; nothing has run.
    SchedulerLostError
        The scheduler went away during the run; finished cells stay stored.
    StoreWriteError
        A finished cell could not be written (full disk, I/O error); earlier cells stay stored.
    """
    if not callable(fn):
        raise TypeError(f"fn must be callable (params -> list of dicts), got {type(fn).__name__}")
    cells = _as_cells(cells)
    if n_jobs is None or (isinstance(n_jobs, int) and n_jobs == -1):
        n_jobs = os.cpu_count() or 1
    if isinstance(n_jobs, bool) or not isinstance(n_jobs, numbers.Integral):
        raise TypeError(
            f"n_jobs must be an integer or None, got {type(n_jobs).__name__} {n_jobs!r}"
        )
    if n_jobs < 1:
        raise ValueError(f"n_jobs must be >= 1 (or -1/None for all cores), got {n_jobs}")
    n_jobs = int(n_jobs)
    if on_result is not None and not callable(on_result):
        raise TypeError(f"on_result must be callable or None, got {type(on_result).__name__}")
    if not isinstance(progress, bool):
        raise TypeError(f"progress must be a bool, got {type(progress).__name__}")
    if scheduler is not None and not isinstance(scheduler, str):
        from distributed import Client

        if not isinstance(scheduler, Client):
            raise TypeError("scheduler must be None, 'local', an address like 'tcp://host:8786' "
                            f"or a distributed.Client, got {type(scheduler).__name__}")
    if isinstance(scheduler, str) and scheduler != "local" and "://" not in scheduler:
        raise ValueError(f"scheduler address must look like 'tcp://host:8786' (or be 'local'), "
                         f"got {scheduler!r}")
    if isinstance(store_path, (str, os.PathLike)):
        store_path = Path(store_path)
    else:
        raise TypeError(f"store_path must be a str or path, got {type(store_path).__name__}")
    if store_path.is_dir():
        raise ValueError(f"store_path {str(store_path)!r} is a directory; give a file name")
    remote = scheduler is not None or n_jobs > 1
    if remote:
        try:
            pickle.dumps(fn)
        except Exception as exc:
            raise TypeError(
                f"fn {fn!r} cannot be sent to worker processes ({exc}); use a module-level "
                "function of an importable module, or n_jobs=1"
            ) from None

    from tqdm.auto import tqdm

    if not isinstance(lock, bool):
        raise TypeError(f"lock must be a bool, got {type(lock).__name__}")
    store = _Store(store_path, lock=lock)
    cleanup = []
    try:
        pending = [c for c in cells if c.key not in store.records]
        client = None
        if pending and scheduler is not None:  # fail fast, before any cell runs
            client, cleanup = connect(scheduler, n_jobs, connect_timeout)
        bar = tqdm(total=len(cells), initial=len(cells) - len(pending), desc="sweep",
                   unit="cell", disable=not progress, dynamic_ncols=True)

        def record(cell, rows):  # in this process only: one writer, one line per cell
            rows = _check_rows(rows, cell)
            store.append(cell, rows)
            bar.update(1)
            if on_result is not None:
                on_result(cell, _merge_rows(cell.params, rows))

        try:
            if not pending:
                pass
            elif client is not None:
                _run_dask(fn, pending, record, client)
            elif n_jobs == 1 or len(pending) == 1:
                for cell in pending:
                    try:
                        rows = fn(cell.params)
                    except Exception as exc:
                        raise _fail(cell, exc) from exc
                    record(cell, rows)
            else:
                _run_processes(fn, pending, record, n_jobs)
        finally:
            bar.close()
    finally:
        for close in cleanup:
            close()
        store.close()
    return load_results(store_path, cells)


def _mp_context(fn):
    """forkserver context preloading this module and fn's module (imported once, then forked)."""
    import importlib.util
    import multiprocessing as mp

    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    preload = ["__main__", __name__]
    module = getattr(fn, "__module__", None)
    if module and module != "__main__":
        try:
            if importlib.util.find_spec(module) is not None:
                preload.append(module)
        except (ImportError, ValueError):
            pass
    # Takes effect when the fork server starts (first pool of this process); a failed preload
    # is skipped by multiprocessing, so workers then import on demand.
    ctx.set_forkserver_preload(preload)
    return ctx


def _run_processes(fn, pending, record, n_jobs):
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    workers = min(n_jobs, len(pending))
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=_mp_context(fn),
                               initializer=_worker_init, initargs=(os.getpid(),))
    try:
        futures = {pool.submit(_run_cell, fn, cell.params): cell for cell in pending}
        remaining = set(futures)
        while remaining:
            done, remaining = wait(remaining, return_when=FIRST_COMPLETED)
            for fut in done:
                cell = futures[fut]
                exc = fut.exception()
                if exc is not None:
                    raise _fail(cell, exc) from exc
                record(cell, fut.result())
    except BaseException:
        _abandon(pool)  # a failed cell, a write error or Ctrl-C: stop now, not after the others
        raise
    pool.shutdown(wait=True)


def _abandon(pool):
    """Cancel queued cells and end running workers at once (their results could not be kept)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        try:
            proc.terminate()
        except Exception:  # already gone
            pass
    for proc in processes:
        try:
            proc.join(5)
        except Exception:
            pass


def _scheduler_lost(client, exc):
    """True when ``exc`` comes from losing the scheduler rather than from the cell itself."""
    import asyncio
    import concurrent.futures

    from distributed.comm.core import CommClosedError

    # a cell's own TimeoutError or OSError is the cell's; these only come from the scheduler
    if isinstance(exc, (CommClosedError, asyncio.CancelledError,
                        concurrent.futures.CancelledError)):
        return True
    if type(exc).__name__ in ("FutureCancelledError", "CancelledError"):
        return True
    return getattr(client, "status", "running") not in ("running", "connecting")


def _lost(client, done, total, exc):
    try:
        address = client.scheduler.address
    except Exception:
        address = "?"
    return SchedulerLostError(
        f"lost the Dask scheduler at {address} after {done} of {total} new cells "
        f"({type(exc).__name__}: {exc}); finished cells are kept in the store, rerun to resume"
    )


#: How long a Dask sweep waits with no worker at all before it gives up (a cluster whose workers
#: died would otherwise leave the sweep waiting for ever), and how often it looks.
NO_WORKER_SECONDS = 60.0
WAIT_POLL_SECONDS = 0.05
WORKER_CHECK_SECONDS = 2.0


class _WorkerWatch:
    """Raises :class:`SchedulerLostError` once the scheduler has had no worker for too long."""

    def __init__(self, client):
        self.client = client
        self.last_check = time.monotonic()
        self.idle_since = None

    def check(self, done, total):
        now = time.monotonic()
        if now - self.last_check < WORKER_CHECK_SECONDS:
            return
        self.last_check = now
        try:
            n_workers = len(self.client.scheduler_info().get("workers", {}))
        except Exception as exc:
            raise _lost(self.client, done, total, exc) from exc
        if n_workers:
            self.idle_since = None
        elif self.idle_since is None:
            self.idle_since = now
        elif now - self.idle_since >= NO_WORKER_SECONDS:
            raise SchedulerLostError(
                f"the Dask scheduler has had no worker for {now - self.idle_since:.0f} s after "
                f"{done} of {total} new cells; finished cells are kept in the store, start "
                "workers (or rerun) to resume")


def _run_dask(fn, pending, record, client):
    from distributed import as_completed

    futures = {}
    done = 0
    try:
        try:
            for cell in pending:
                futures[client.submit(_run_cell, fn, cell.params, pure=False)] = cell
            completed = as_completed(list(futures))
        except Exception as exc:
            raise _lost(client, done, len(pending), exc) from exc
        watch = _WorkerWatch(client)
        while not completed.is_empty():
            if not completed.has_ready():
                watch.check(done, len(pending))
                time.sleep(WAIT_POLL_SECONDS)
                continue
            try:
                fut = next(completed)
            except StopIteration:
                break
            except Exception as exc:
                raise _lost(client, done, len(pending), exc) from exc
            cell = futures[fut]
            try:
                rows = fut.result()
            except Exception as exc:
                if _scheduler_lost(client, exc):
                    raise _lost(client, done, len(pending), exc) from exc
                raise _fail(cell, exc) from exc
            record(cell, rows)
            done += 1
            fut.release()
    finally:
        for fut in futures:
            try:
                if fut.status == "pending":
                    fut.cancel()
            except Exception:  # the scheduler may be gone
                pass


# --------------------------------------------------------------------------------------------
# Command-line glue and a demo cell


def add_sweep_arguments(parser):
    """Add ``--jobs``, ``--scheduler``, ``--connect-timeout`` and ``--no-progress`` to a parser."""
    parser.add_argument("--jobs", "-j", type=int, default=None,
                        help="local worker processes (default: all cores; 1 = in-process)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="run cells on a Dask scheduler, e.g. tcp://host:8786, or 'local' "
                             "for a LocalCluster")
    parser.add_argument("--connect-timeout", type=float, default=5.0, metavar="SECONDS",
                        help="how long to wait for the Dask scheduler (default 5)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def sweep_options(args):
    """Keyword arguments for :func:`run_sweep` from parsed :func:`add_sweep_arguments` options."""
    return {"n_jobs": args.jobs, "scheduler": args.scheduler, "progress": not args.no_progress,
            "connect_timeout": args.connect_timeout}


def demo_cell(params):
    """A small deterministic cell function (for tests and examples).

    Draws ``params.get("n", 200)`` normal samples with ``numpy.random.default_rng(params["seed"])``
    (seed default 0), splits them in half and returns two rows ``{"split", "mean", "var"}``.
    ``params["sleep"]`` (seconds) makes it slow; ``params["fail"]`` makes it raise ValueError.
    """
    import numpy as np

    if params.get("fail"):
        raise ValueError(f"demo_cell asked to fail for {params}")
    if params.get("sleep"):
        time.sleep(float(params["sleep"]))
    rng = np.random.default_rng(params.get("seed", 0))
    x = rng.normal(loc=params.get("loc", 0.0), size=params.get("n", 200))
    half = len(x) // 2
    return [
        {"split": "train", "mean": float(x[:half].mean()), "var": float(x[:half].var())},
        {"split": "test", "mean": float(x[half:].mean()), "var": float(x[half:].var())},
    ]
