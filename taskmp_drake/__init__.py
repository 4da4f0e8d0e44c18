"""taskmp_drake: task-dependent probabilistic movement primitives (TaskMPs) on Drake.

Data flows one way: task sample x -> optimal trajectory q(t) -> ProMP weights w -> model p(w|x)
-> predicted w -> q(t) -> forward kinematics -> achieved task -> error.

Importing the package has no side effects on its host process: thread pools, environment variables
and the matplotlib backend are left alone, and public names are imported lazily (so ``import
taskmp_drake`` stays cheap and does not load Drake). The ``taskmp`` command, study workers and
benchmarks pin BLAS to one thread per process; library users call :func:`pin_blas_threads` (on
2-core machines two OpenBLAS threads per process ran 10-34x slower than one).
"""

from importlib import import_module

from taskmp_drake._threads import pin_blas_threads

__version__ = "0.1.0"  # the single source: pyproject.toml reads it from here

# public name -> module that defines it
_EXPORTS = {
    "ProMP": "taskmp_drake.promp",
    "Basis": "taskmp_drake.promp",
    "Arm": "taskmp_drake.arms",
    "PlanarArm": "taskmp_drake.arms",
    "TaskMP": "taskmp_drake.taskmp",
    "ProductTaskMP": "taskmp_drake.product",
    "ProductOfMixtures": "taskmp_drake.expert_learning",
}

__all__ = sorted(_EXPORTS) + ["__version__", "pin_blas_threads"]


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'taskmp_drake' has no attribute {name!r}")


def __dir__():
    return __all__
