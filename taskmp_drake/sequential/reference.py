"""The reference solver of a sequential task: the full trajectory optimisation in Drake.

A clamped cubic B-spline with knots at t1 and t2 (so the optimum lies exactly in its space), the
exact acceleration Gram matrix of :mod:`taskmp_drake.trajopt`, both via constraints, SNOPT;
independent of the fast path of :func:`taskmp_drake.sequential.solve_sequential_postures`.
"""

from dataclasses import dataclass

import numpy as np

from taskmp_drake._checks import as_float_array, check_int

from .profiles import SEQUENTIAL_TIMES, check_via_times


def sequential_knots(n_control_points, via_times=SEQUENTIAL_TIMES):
    """Clamped cubic knots on [0, 1] with t1 and t2 among them (intervals split by length)."""
    K = check_int("n_control_points", n_control_points, minimum=7)
    t1, t2 = check_via_times(via_times)
    n_int = K - 3
    ends = np.array([0.0, t1, t2, 1.0])
    counts = np.maximum(1, np.round(n_int * np.diff(ends)).astype(int))
    counts[-1] = n_int - counts[:-1].sum()
    if counts[-1] < 1:
        raise ValueError(f"{K} control points are too few for via times {via_times}")
    pieces = [np.linspace(a, b, c + 1)[1:] for a, b, c in zip(ends[:-1], ends[1:], counts)]
    interior = np.concatenate(pieces)[:-1]
    return np.concatenate([np.zeros(4), interior, np.ones(4)])


def _hat_profiles(t, via_times):
    """A non-optimal seed time profile: piecewise linear through the knots (T, 2)."""
    t1, t2 = via_times
    return np.stack([np.interp(t, [0, t1, t2, 1], [0, 1, 0, 0]),
                     np.interp(t, [0, t1, t2, 1], [0, 0, 1, 0])], axis=-1)


@dataclass
class SequentialTrajectory:
    """Outcome of :func:`solve_sequential_trajectory`."""

    control_points: np.ndarray
    knots: np.ndarray
    cost: float
    q_via: np.ndarray  # (2, n): q(t1), q(t2)
    residual_norm: float
    success: bool
    status: str
    motion_min: np.ndarray
    motion_max: np.ndarray

    def evaluate(self, t, derivative=0):
        from taskmp_drake.trajopt import basis_matrix

        return basis_matrix(self.knots, t, derivative) @ self.control_points


def solve_sequential_trajectory(task, x, q_seed=None, n_control_points=24, n_ik_starts=4,
                                solver_options=None):
    """The full trajectory optimisation of a sequential task as one ``MathematicalProgram``.

    Variables: the whitened interior control points of a clamped cubic B-spline whose knots
    include t1 and t2 (:func:`sequential_knots`; rest to rest by the four fixed end control
    points), so the clamped cubic spline through the via postures -- the optimum -- lies in the
    spline space exactly. Cost: the exact ``int |q''|^2`` (``trajopt.acceleration_gram``); both
    via constraints with analytic Jacobians (``trajopt._ViaConstraint``); joint limits on every
    control point (the curve lies in their convex hull). SNOPT with ``trajopt.SNOPT_OPTIONS``.

    Parameters
    ----------
    task : SequentialTask
    x : array_like, shape (dim,)
    q_seed : None or (a, b)
        Seed via postures (default: each sub-task's minimum-norm posture from
        ``trajopt.solve_posture``, independent of the fast path), put on the piecewise-linear
        profiles (not the optimal ones), so the program shapes the time profile itself.
    n_control_points : int

    Returns
    -------
    SequentialTrajectory
    """
    from pydrake.solvers import MathematicalProgram
    from scipy.linalg import solve_triangular

    from taskmp_drake import trajopt as T

    x = as_float_array("x", x, ndim=1, shape=(task.dim,))
    x1, x2 = task.split(x)
    n = task.n_links
    knots = sequential_knots(n_control_points, task.via_times)
    K = knots.size - 4
    G = T.acceleration_gram(knots)
    free = np.arange(2, K - 2)
    L = np.linalg.cholesky(G[np.ix_(free, free)])
    to_P = solve_triangular(L.T, np.eye(free.size), lower=False)
    if q_seed is None:
        starts = T._ik_starts(n, n_ik_starts)
        a = T.solve_posture(task.subtasks[0], x1, starts)[0]
        b = T.solve_posture(task.subtasks[1], x2, starts)[0]
    else:
        a, b = (as_float_array("q_seed", q, ndim=1, shape=(n,)) for q in q_seed)
    t_fit = np.linspace(0.0, 1.0, 8 * K + 1)
    B_fit = T.basis_matrix(knots, t_fit)[:, free]
    H = _hat_profiles(t_fit, task.via_times)
    c = np.linalg.lstsq(B_fit, H, rcond=None)[0]  # (F, 2)
    P0 = np.zeros((K, n))
    P0[free] = c[:, :1] * a[None] + c[:, 1:] * b[None]
    prog = MathematicalProgram()
    Y = prog.NewContinuousVariables(free.size, n, "Y")
    for j in range(n):
        prog.AddQuadraticCost(2.0 * np.eye(free.size), np.zeros(free.size), Y[:, j],
                              is_convex=True)
    for sub, xs, tv in zip(task.subtasks, (x1, x2), task.via_times):
        b_v = T.basis_matrix(knots, np.array([tv]))[0]
        w = solve_triangular(L, b_v[free], lower=True)
        m = sub.n_constraints
        prog.AddConstraint(T._ViaConstraint(sub, xs, w, n), np.zeros(m), np.zeros(m),
                           Y.reshape(-1), description=f"via at {tv:g}")
    limits = T._joint_limits(task.subtasks[0])
    if limits is not None:
        for j in range(n):
            prog.AddLinearConstraint(to_P, np.full(free.size, limits[0][j]),
                                     np.full(free.size, limits[1][j]), Y[:, j])
    prog.SetInitialGuess(Y, L.T @ P0[free])
    result, _ = T._solve(prog, "snopt", None, solver_options, "whitened")
    P = np.zeros((K, n))
    P[free] = to_P @ result.GetSolution(Y)
    q_via = T.basis_matrix(knots, np.array(task.via_times)) @ P
    res = task.residual(q_via[0], q_via[1], x)
    fine = T.basis_matrix(knots, np.linspace(0, 1, 2001)) @ P
    return SequentialTrajectory(
        control_points=P, knots=knots, cost=float(np.einsum("kj,kl,lj->", P, G, P)),
        q_via=q_via, residual_norm=float(np.max(np.abs(res))),
        success=bool(result.is_success()), status=result.get_solution_result().name,
        motion_min=fine.min(axis=0), motion_max=fine.max(axis=0))

