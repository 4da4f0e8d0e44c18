"""Local worker processes: BLAS pinned per worker, ending with the sweep's process."""

import os
import time

from taskmp_drake._threads import pin_blas_threads
from taskmp_drake.sweep.errors import _fail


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
