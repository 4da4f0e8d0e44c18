"""Running a sweep: the unfinished cells of a grid on this process, local workers or Dask."""

import numbers
import os
import pickle
from pathlib import Path

from taskmp_drake.sweep.cells import _as_cells
from taskmp_drake.sweep.errors import _fail
from taskmp_drake.sweep.on_dask import _run_dask, connect
from taskmp_drake.sweep.store import _check_rows, _merge_rows, _Store, load_results
from taskmp_drake.sweep.workers import _run_processes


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
    cells, n_jobs, store_path = _checked_arguments(fn, cells, store_path, n_jobs, scheduler,
                                                   progress, on_result, lock)
    from tqdm.auto import tqdm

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
                _run_in_process(fn, pending, record)
            else:
                _run_processes(fn, pending, record, n_jobs)
        finally:
            bar.close()
    finally:
        for close in cleanup:
            close()
        store.close()
    return load_results(store_path, cells)


def _checked_arguments(fn, cells, store_path, n_jobs, scheduler, progress, on_result, lock):
    """:func:`run_sweep`'s arguments checked before anything runs: (cells, n_jobs, store path)."""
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

    if not isinstance(lock, bool):
        raise TypeError(f"lock must be a bool, got {type(lock).__name__}")
    return cells, n_jobs, store_path


def _run_in_process(fn, pending, record):
    """The cells one after the other in this process, in cell order."""
    for cell in pending:
        try:
            rows = fn(cell.params)
        except Exception as exc:
            raise _fail(cell, exc) from exc
        record(cell, rows)
