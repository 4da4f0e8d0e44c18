"""The test cycle of Sec. 3.5 (Eq. 30-33) for any model that predicts ProMP weights.

Predicted weights W -> joint posture at the via time, ``q(t_v) = Psi(t_v) w`` (``Basis.trajectories``)
-> achieved task variable by forward kinematics (``task.achieved``) -> squared error against the
asked task variable, ``e = (x - x_achieved)^2`` per task dimension (Eq. 33).

Shapes: W is (n, dw) for one prediction per point or (n, P, dw) for P candidates per point (e.g.
every expert pair of a product of mixtures, for the best-pair oracle); errors are (n, dim) or
(n, P, dim). All points and candidates are evaluated in one batched FK call.
"""

import numpy as np

from taskmp_drake._checks import as_float_array
from taskmp_drake.tasks import Task


def _check(task, basis, W, X):
    if not isinstance(task, Task):
        raise TypeError(f"task must be a Task, got {type(task).__name__}")
    if not hasattr(basis, "trajectories"):
        raise TypeError(f"basis must be a promp.Basis, got {type(basis).__name__}")
    W = as_float_array("W_pred", W, ndim=(2, 3))
    X = as_float_array("X", X, ndim=2, shape=(None, task.dim))
    dw = task.n_links * basis.n_basis
    if W.shape[-1] != dw:
        raise ValueError(
            f"W_pred must have n_links * n_basis = {task.n_links} * {basis.n_basis} = {dw} "
            f"columns, got shape {W.shape}"
        )
    if W.shape[0] != X.shape[0]:
        raise ValueError(f"W_pred has {W.shape[0]} points but X has {X.shape[0]}")
    return W, X


def _checked_postures(task, basis, W_pred, X):
    """Checked inputs -> (postures at the via time, X broadcast against the candidates)."""
    W, X = _check(task, basis, W_pred, X)
    return via_postures(task, basis, W), (X if W.ndim == 2 else X[:, None, :])


def via_postures(task, basis, W_pred):
    """Joint posture at the via time of every weight vector.

    Parameters
    ----------
    task : Task
    basis : Basis
    W_pred : array_like, shape (..., n_links * n_basis)
        Weights stacked per joint.

    Returns
    -------
    q_v : ndarray, shape (..., n_links)
    """
    W = as_float_array("W_pred", W_pred)
    lead = W.shape[:-1]
    Y = basis.trajectories(np.array([task.via_time]), W.reshape(-1, W.shape[-1]), task.n_links)
    return Y[:, 0, :].reshape(lead + (task.n_links,))  # Y: (N, 1, n_links)


def evaluate(task, basis, W_pred, X):
    """One pass of the test cycle: achieved task, task errors and constraint errors.

    The postures at the via time are computed once and serve all three outputs, so a caller that
    needs more than one of them does not repeat the basis evaluation and the FK.

    Parameters
    ----------
    task, basis, W_pred, X
        As in :func:`task_errors`.

    Returns
    -------
    achieved : ndarray, shape (n, dim) or (n, P, dim)
    task_err : ndarray, shape (n, dim) or (n, P, dim)
        ``(x - x_achieved)^2``, as :func:`task_errors`.
    constraint_err : ndarray, shape (n, m) or (n, P, m)
        As :func:`constraint_errors`.
    """
    q_v, Xb = _checked_postures(task, basis, W_pred, X)
    achieved = task.achieved(q_v)
    return achieved, (Xb - achieved) ** 2, task.constraint_error(q_v, Xb)


def task_errors(task, basis, W_pred, X):
    """Squared task error per point (and candidate) and task dimension (Eq. 33).

    Parameters
    ----------
    task : Task
    basis : Basis
    W_pred : array_like, shape (n, dw) or (n, P, dw)
        Predicted weights; ``dw = n_links * n_basis``.
    X : array_like, shape (n, dim)
        The asked task variables.

    Returns
    -------
    errors : ndarray, shape (n, dim) or (n, P, dim)
        ``(x - x_achieved)^2``.
    """
    q_v, Xb = _checked_postures(task, basis, W_pred, X)
    return (Xb - task.achieved(q_v)) ** 2


def constraint_errors(task, basis, W_pred, X):
    """Squared violation of the whole via constraint (incl. Task1's x-deviations from x_c).

    Takes the arguments of :func:`task_errors`; returns (n, m) or (n, P, m), the rows named by
    ``task.constraint_names``.
    """
    q_v, Xb = _checked_postures(task, basis, W_pred, X)
    return task.constraint_error(q_v, Xb)


def mse(task, basis, W_pred, X):
    """Mean over points of the per-point squared error summed over task dimensions.

    Returns
    -------
    value : float or ndarray, shape (P,)
        A float for W of shape (n, dw); per candidate index for (n, P, dw).
    """
    return task_errors(task, basis, W_pred, X).sum(axis=-1).mean(axis=0)
