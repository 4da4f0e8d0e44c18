"""The errors of a sweep."""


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


def _fail(cell, exc):
    return SweepError(f"cell {cell.to_json()} failed: {type(exc).__name__}: {exc}")
