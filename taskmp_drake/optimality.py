"""Metrics that still mean something once the task is met: cost ratio and branch.

A conditioned prediction meets the task by construction (up to the solver's tolerance), so its
task error no longer separates good from bad predictions. What does is optimality against the
combined task's optimal demonstration for the same x (the full demonstration solver,
``demos.generate_demos`` / ``demos.solve_postures``, as the reference):

``cost_ratio``
    ``int |q''(t)|^2 dt`` of the predicted trajectory ``Psi(t) w`` divided by the same integral
    of the optimal demonstration's weights (its trajectory ``s(t) q*`` fitted in the same basis,
    as every demonstration's weights are), so 1 is optimal and the basis' own representation
    error cancels. The integral is the quadratic form ``sum_d w_d^T G w_d`` with the basis'
    acceleration Gram matrix ``G = int phi''(t)^T phi''(t) dt`` (:func:`acceleration_gram`).
``branch_ok``
    The predicted via posture stays on the optimum's branch: every joint within
    :data:`BRANCH_TOL` (0.5 rad) of the optimal posture's.

Every function is vectorised over points; the study modules put the per-point values' medians,
95th percentiles and shares in their rows.
"""

import functools

import numpy as np

from taskmp_drake._checks import as_float_array, check_positive
from taskmp_drake.demos import time_profile

__all__ = ["BRANCH_TOL", "acceleration_gram", "trajectory_cost", "profile_weights",
           "posture_weights", "cost_ratio", "branch_ok", "optimality_summary"]

#: Largest joint difference (rad) to the optimal posture of a posture on its branch.
BRANCH_TOL = 0.5
#: Grid of the acceleration integral (the basis is smooth; central differences of the analytic
#: velocity features on this grid, trapezoid rule).
GRID = 4001


@functools.lru_cache(maxsize=16)
def _gram(n_basis, kind, width):
    from taskmp_drake.promp import Basis

    basis = Basis(n_basis, kind=kind, width=width)
    t = np.linspace(0.0, 1.0, GRID)
    acc = np.gradient(basis.features_dot(t), t, axis=0, edge_order=2)  # (T, B)
    w = np.full(GRID, t[1] - t[0])
    w[[0, -1]] *= 0.5
    G = np.einsum("t,ti,tj->ij", w, acc, acc)
    G = 0.5 * (G + G.T)
    G.setflags(write=False)
    return G


def acceleration_gram(basis):
    """``G = int_0^1 phi''(t)^T phi''(t) dt``, shape (B, B), of a ``promp.Basis``."""
    return _gram(basis.n_basis, basis.kind, float(basis.width))


def trajectory_cost(basis, W, n_links):
    """``int |q''|^2 dt`` of ``q(t) = Psi(t) w`` for weights W (..., n_links * n_basis)."""
    W = as_float_array("W", W)
    B = basis.n_basis
    if W.shape[-1] != n_links * B:
        raise ValueError(f"W must have n_links * n_basis = {n_links * B} columns, got {W.shape}")
    Wd = W.reshape(W.shape[:-1] + (n_links, B))
    return np.einsum("...di,ij,...dj->...", Wd, acceleration_gram(basis), Wd)


def profile_weights(basis, via_time, n_times=100, ridge=1e-10):
    """Basis weights (B,) of the optimal scalar profile s(t) (as ``generate_demos`` fits them)."""
    t = np.linspace(0.0, 1.0, n_times)
    return basis.weights(t, time_profile(t, via_time)[:, None], ridge=ridge)


def posture_weights(basis, via_time, q_v, n_times=100, ridge=1e-10):
    """Weights of the trajectories ``s(t) q_v`` (the demonstrations' form), (n, n_links * B).

    The fit is linear in q_v, so it is ``q_v (x) w_s`` with w_s the profile's weights.
    """
    q_v = as_float_array("q_v", q_v, ndim=2)
    ws = profile_weights(basis, via_time, n_times, ridge)
    return (q_v[:, :, None] * ws[None, None, :]).reshape(len(q_v), -1)


def cost_ratio(basis, W_pred, W_opt, n_links):
    """Per point: trajectory cost of the prediction / that of the optimal demonstration."""
    return trajectory_cost(basis, W_pred, n_links) / trajectory_cost(basis, W_opt, n_links)


def branch_ok(q_pred, q_opt, tol=BRANCH_TOL):
    """Per point: every joint of the predicted via posture within ``tol`` rad of the optimum's."""
    q_pred = as_float_array("q_pred", q_pred, ndim=2)
    q_opt = as_float_array("q_opt", q_opt, shape=q_pred.shape)
    tol = check_positive("tol", tol)
    return np.abs(q_pred - q_opt).max(axis=1) <= tol


def optimality_summary(basis, W_pred, q_pred, W_opt, q_opt, n_links, task_se=None,
                       solved_tol=1e-10):
    """Row columns of a method from per-point values.

    Returns
    -------
    dict
        ``cost_ratio_median``, ``cost_ratio_p95``, ``cost_ratio_mean``, ``branch_ok`` (share),
        and with ``task_se`` (n,) the per-point task squared error summed over dimensions,
        ``solved`` (share of points with task_se <= solved_tol).
    """
    cr = cost_ratio(basis, W_pred, W_opt, n_links)
    out = {"cost_ratio_median": float(np.median(cr)), "cost_ratio_p95": float(np.percentile(cr, 95)),
           "cost_ratio_mean": float(np.mean(cr)),
           "branch_ok": float(np.mean(branch_ok(q_pred, q_opt)))}
    if task_se is not None:
        out["solved"] = float(np.mean(np.asarray(task_se) <= solved_tol))
    return out
