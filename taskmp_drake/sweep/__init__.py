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

The package: :mod:`.cells` (cells and their keys), :mod:`.store` (the resumable store, reading
results), :mod:`.run` (:func:`run_sweep`), :mod:`.workers` (local processes), :mod:`.on_dask`
(Dask), :mod:`.errors`.
"""

import time

from taskmp_drake.sweep.cells import Cell, canonical_json, grid
from taskmp_drake.sweep.errors import (SchedulerLostError, SchedulerUnreachableError, StoreWriteError,
                                       SweepError)
from taskmp_drake.sweep.on_dask import connect
from taskmp_drake.sweep.run import run_sweep
from taskmp_drake.sweep.store import STORE_VERSION, _Store, load_results, read_store, write_csv
from taskmp_drake.sweep.workers import exit_with_parent

# Imports no numpy/scikit-learn at import time: worker processes import the sweep package before
# their first cell, and scikit-learn alone takes ~2 s to import here.

__all__ = ["Cell", "canonical_json", "grid", "SweepError", "SchedulerLostError",
           "SchedulerUnreachableError", "StoreWriteError", "connect", "run_sweep", "STORE_VERSION",
           "load_results", "read_store", "write_csv", "exit_with_parent", "add_sweep_arguments",
           "demo_cell"]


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
