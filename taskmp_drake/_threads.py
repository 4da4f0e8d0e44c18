"""BLAS/OpenMP thread pinning for the processes that own their host: CLI, study workers, benchmarks.

Importing the package never touches thread pools or the environment. Entry points that own the
process (``taskmp``, the sweep workers, ``benchmarks/*``) call :func:`pin_blas_threads`; a library
user may call it too, or use it as a context manager around a heavy fit.

Why one thread: the models fit many small (tens to a few hundred) dense matrices per EM step and
run one study cell per core. On the 2-core machines this package was developed on, two OpenBLAS
threads per process made those steps 10-34x slower than one (threads fight over the cores the
sibling workers use, and small BLAS calls pay the synchronisation each time).
"""

import os

_DEFAULT = 1
_ENV_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def blas_thread_count():
    """Number of BLAS threads an entry point should use (env ``TASKMP_BLAS_THREADS``, default 1)."""
    value = os.environ.get("TASKMP_BLAS_THREADS", str(_DEFAULT))
    try:
        count = int(value)
    except ValueError:
        raise ValueError(f"TASKMP_BLAS_THREADS must be a positive integer, got {value!r}") from None
    if count < 1:
        raise ValueError(f"TASKMP_BLAS_THREADS must be a positive integer, got {value!r}")
    return count


class pin_blas_threads:  # noqa: N801  (used like a function, as threadpoolctl.threadpool_limits)
    """Limit every loaded BLAS/OpenMP pool of this process to ``count`` threads.

    Called plainly, the limit stays for the rest of the process::

        taskmp_drake.pin_blas_threads()          # 1 thread, or $TASKMP_BLAS_THREADS

    As a context manager it is undone on exit (pools and environment variables restored)::

        with taskmp_drake.pin_blas_threads(1):
            model.fit(X, W)

    Parameters
    ----------
    count : int, optional
        Threads per pool (>= 1). Default: :func:`blas_thread_count` (``$TASKMP_BLAS_THREADS`` or 1).
    environ : bool, default True
        Also set ``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS`` and ``MKL_NUM_THREADS``, so worker
        processes started later inherit the limit before they load numpy.

    Attributes
    ----------
    count : int
        The limit applied.
    """

    def __init__(self, count=None, environ=True):
        if count is None:
            count = blas_thread_count()
        elif isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ValueError(f"count must be a positive integer, got {count!r}")
        from threadpoolctl import threadpool_limits

        self.count = int(count)
        self._saved_env = None
        if environ:
            self._saved_env = {var: os.environ.get(var) for var in _ENV_VARS}
            for var in _ENV_VARS:
                os.environ[var] = str(self.count)
        self._limits = threadpool_limits(limits=self.count)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.restore()
        return False

    def restore(self):
        """Give the pools and environment variables back the values they had before."""
        self._limits.restore_original_limits()
        if self._saved_env is not None:
            for var, value in self._saved_env.items():
                if value is None:
                    os.environ.pop(var, None)
                else:
                    os.environ[var] = value
            self._saved_env = None

    def __int__(self):
        return self.count

    def __repr__(self):
        return f"pin_blas_threads(count={self.count})"


def cpu_model():
    """The CPU's model name (``/proc/cpuinfo``; ``platform.processor()`` elsewhere)."""
    import platform

    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info():
    """One line naming the machine a measurement ran on: cores, CPU model, load average."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"machine: {os.cpu_count()} cores (nproc), {cpu_model()}, load {load:.1f}"


def blas_info():
    """One line that says which BLAS libraries are loaded and with how many threads, and (second
    line) the machine (:func:`machine_info`): every benchmark prints it beside its timings."""
    from threadpoolctl import threadpool_info

    parts = [f"{d.get('internal_api')}:{d.get('num_threads')}" for d in threadpool_info()]
    return ("BLAS/OpenMP threads: " + (", ".join(parts) if parts else "none loaded") + "\n"
            + machine_info())
