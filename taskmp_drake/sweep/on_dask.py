"""Running a sweep's cells on Dask: connecting to a scheduler, watching its workers."""

import time

from taskmp_drake.sweep.errors import SchedulerLostError, SchedulerUnreachableError, _fail
from taskmp_drake.sweep.workers import _run_cell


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
