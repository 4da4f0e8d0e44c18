"""Gates that verify by the test cycle at the query x: the exhaustive oracle and the top-m check."""

from collections.abc import Callable
import numpy as np
from numpy.typing import ArrayLike
from sklearn.base import clone
from taskmp_drake._checks import check_int
from taskmp_drake.gates.base import _Gate
from taskmp_drake.gates.test_cycle import _error_function, pair_errors


class _TestCycleGate(_Gate):
    """A gate whose choice is verified by the test cycle (``task``, ``basis``, ``criterion``,
    ``error_fn`` as in :func:`pair_errors`): its pair probabilities are the one-hot choice."""

    def _check_cycle(self):
        _error_function(self.task, self.basis, self.criterion, self.error_fn)  # checks the arguments

    def log_pair_proba(self, X: ArrayLike):
        idx = self.choose(X)
        out = np.full((idx.shape[0], self.n_experts_), -np.inf)
        out[np.arange(idx.shape[0]), idx] = 0.0
        return out


class OracleGate(_TestCycleGate):
    """Best-pair oracle (Sec. 4.2): evaluates every pair at the query points, keeps the lowest error.

    An upper bound on what any gate can reach with these experts. ``fit(source)`` only stores the
    source; ``choose(X)`` runs the test cycle for all pairs of all points (batched).

    Parameters
    ----------
    task, basis : the task and ProMP basis (unless ``error_fn``)
    criterion : {"constraint", "task"}, default "constraint"
    error_fn : callable, optional
        As in :func:`pair_errors`.
    source : expert source or estimator, optional
        For scikit-learn's ``fit(X, y)`` (see the module docstring).
    verbose : int, default 0
        Accepted for scikit-learn's convention; this gate prints nothing.
    """

    def __init__(self, task=None, basis=None, criterion: str = "constraint", error_fn: Callable | None = None,
                 source=None, verbose: int = 0) -> None:
        self.task = task
        self.basis = basis
        self.criterion = criterion
        self.error_fn = error_fn
        self.source = source
        self.verbose = verbose

    def _fit(self, X, W, errors):
        self._check_cycle()

    def errors(self, X: ArrayLike) -> np.ndarray:
        """(n, P) test-cycle errors at X (see :func:`pair_errors`)."""
        X = self._check_X(X)
        return pair_errors(self.source_, X, self.task, self.basis, self.criterion, self.error_fn)

    def choose(self, X: ArrayLike):
        return np.argmin(self.errors(X), axis=1)


class VerifiedGate(_TestCycleGate):
    """A learned gate's top ``n_candidates`` pairs, verified by the test cycle at the query x.

    Wraps any gate: ``choose(X)`` takes the m most probable pairs of ``gate`` at every point,
    evaluates only those m means through the test cycle (FK at the asked x: no demonstration, no
    optimisation) and keeps the lowest error. With m = P it is the oracle, with m = 1 the gate
    itself; it costs m / P of the oracle's evaluations.

    Parameters
    ----------
    gate : gate
        ``fit`` fits a clone of it (``gate_``) on the same data.
    n_candidates : int, default 3
    task, basis, criterion, error_fn
        As in :class:`OracleGate`.
    source : expert source or estimator, optional
        For scikit-learn's ``fit(X, y)`` (see the module docstring).
    verbose : int, default 0
        Accepted for scikit-learn's convention; this gate prints nothing.
    """

    def __init__(self, gate, n_candidates: int = 3, task=None, basis=None, criterion: str = "constraint",
                 error_fn: Callable | None = None, source=None, verbose: int = 0) -> None:
        self.source = source
        self.verbose = verbose
        self.gate = gate
        self.n_candidates = n_candidates
        self.task = task
        self.basis = basis
        self.criterion = criterion
        self.error_fn = error_fn

    def _fit(self, X, W, errors):
        self._check_cycle()
        check_int("n_candidates", self.n_candidates, minimum=1)
        if not hasattr(self.gate, "log_pair_proba"):
            raise TypeError(f"gate must have log_pair_proba(X), got {type(self.gate).__name__}")
        self.gate_ = clone(self.gate).fit(self.source_, X, W, errors)

    def candidates(self, X: ArrayLike) -> np.ndarray:
        """The inner gate's m most probable pairs, (n, m), most probable first."""
        X = self._check_X(X)
        lp = self.gate_.log_pair_proba(X)
        m = min(self.n_candidates, self.n_experts_)
        top = np.argpartition(-lp, m - 1, axis=1)[:, :m]
        order = np.argsort(-np.take_along_axis(lp, top, axis=1), axis=1, kind="stable")
        return np.take_along_axis(top, order, axis=1)

    def choose(self, X: ArrayLike):
        X = self._check_X(X)
        cand = self.candidates(X)  # (n, m)
        fn = _error_function(self.task, self.basis, self.criterion, self.error_fn)
        E = fn(self.source_.pair_means(X, cand), X)  # (n, m)
        return cand[np.arange(X.shape[0]), np.argmin(E, axis=1)]
