"""Test-cycle errors of every expert / pair: the best-pair oracle's table and its labels."""

from collections.abc import Callable
import numpy as np
from numpy.typing import ArrayLike
from taskmp_drake._checks import as_float_array
from taskmp_drake import evaluation
from taskmp_drake.product import CHUNK_ELEMENTS
from taskmp_drake.gates.sources import _check_source_X, as_expert_source

CRITERIA = ("constraint", "task")


def pair_errors(source, X: ArrayLike, task=None, basis=None, criterion: str = "constraint",
                error_fn: Callable | None = None) -> np.ndarray:
    """Test-cycle error of every expert/pair at every point (the best-pair oracle's table).

    The mean w of every pair at every point goes through the test cycle in one batched call
    (``evaluation.task_errors`` / ``evaluation.constraint_errors`` with W of shape (n, P, dw)):
    w -> q(t_v) -> forward kinematics -> squared errors, summed over the error dimensions (the
    per-point error of ``evaluation.mse``, so the mean of a column is that pair's MSE).

    Parameters
    ----------
    source : expert source or fitted TaskMP
    X : array_like, shape (n, dx)
    task, basis : task and ProMP basis of the demonstrations
        Needed unless ``error_fn`` is given.
    criterion : {"constraint", "task"}
        "constraint": the whole via constraint (Task1: both heights *and* the distances of both
        points from the line x = x_c); "task": the task variable only, as in the thesis.
    error_fn : callable, optional
        ``error_fn(W_pred (n, P, dw), X (n, dx))`` -> (n, P) or (n, P, dim) squared errors;
        replaces the task/basis evaluation (synthetic problems, tests).

    Returns
    -------
    errors : ndarray, shape (n, P)
        Squared error of each pair at each point, summed over the task dimensions (criterion
        "task") or over the constraint rows (criterion "constraint").
    """
    source = as_expert_source(source)
    X = _check_source_X(source, X)
    fn = _error_function(task, basis, criterion, error_fn)
    n, P = X.shape[0], source.n_experts
    out = np.empty((n, P))
    step = max(1, CHUNK_ELEMENTS // max(1, P * getattr(source, "n_weights", 64)))
    for s in range(0, n, step):
        sl = slice(s, min(n, s + step))
        out[sl] = fn(source.expert_means(X[sl]), X[sl])  # means (c, P, dw) -> (c, P)
    return out


def _error_function(task, basis, criterion, error_fn):
    """The (W (n, m, dw), X (n, dx)) -> (n, m) per-point error used by the oracle and verifiers."""
    if error_fn is None:
        if criterion not in CRITERIA:
            raise ValueError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
        if task is None or basis is None:
            raise ValueError("the test-cycle errors need task and basis (or an error_fn)")
        fn = evaluation.constraint_errors if criterion == "constraint" else evaluation.task_errors

        def error_fn(Wp, Xc):
            return fn(task, basis, Wp, Xc)

    elif not callable(error_fn):
        raise TypeError(f"error_fn must be callable, got {type(error_fn).__name__}")

    def summed(Wp, Xc):
        E = np.asarray(error_fn(Wp, Xc), dtype=float)
        if E.ndim == 3:
            E = E.sum(axis=2)
        if E.shape != Wp.shape[:2]:
            raise ValueError(f"error_fn must return shape (n, P) or (n, P, dim), got {E.shape}")
        if np.any(np.isnan(E)):
            # argmin would take a NaN as the best pair
            raise ValueError(f"the test-cycle errors contain {int(np.isnan(E).sum())} NaN value(s)")
        return E

    return summed


def best_pairs(source, task=None, basis=None, X: ArrayLike | None = None, criterion: str = "constraint",
               error_fn: Callable | None = None, return_errors: bool = False) -> tuple:
    """Lowest-error pair of every point (Sec. 4.2): the oracle labels.

    Parameters
    ----------
    source, task, basis, X, criterion, error_fn
        As in :func:`pair_errors`.
    return_errors : bool
        Also return the (n, P) error table.

    Returns
    -------
    labels : ndarray of int, shape (n,)
        argmin over pairs (ties: the lowest index).
    errors : ndarray, shape (n, P)
        Only with ``return_errors``.
    """
    if X is None:
        raise ValueError("best_pairs needs X, shape (n, dx)")
    E = pair_errors(source, X, task=task, basis=basis, criterion=criterion, error_fn=error_fn)
    labels = np.argmin(E, axis=1)
    return (labels, E) if return_errors else labels


def chosen_errors(errors: ArrayLike, choice: ArrayLike) -> np.ndarray:
    """Errors of a choice: ``errors[n, choice[n]]``.

    Parameters
    ----------
    errors : array_like, shape (n, P)
    choice : array_like of int, shape (n,)

    Returns
    -------
    e : ndarray, shape (n,)
    """
    errors = as_float_array("errors", errors, ndim=2, allow_nonfinite=True)
    choice = np.asarray(choice)
    if choice.shape != (errors.shape[0],) or not np.issubdtype(choice.dtype, np.integer):
        raise ValueError(f"choice must be an integer array of shape ({errors.shape[0]},), got {choice.shape}")
    return errors[np.arange(errors.shape[0]), choice]
