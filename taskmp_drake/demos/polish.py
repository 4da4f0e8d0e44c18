"""The SNOPT polish: small Drake ``MathematicalProgram`` s from the Newton points (stage 4)."""

import numpy as np

from taskmp_drake.demos.solver import _check_q_ref

POLISH_GROUP = 8  # demos per MathematicalProgram in the Drake polish (measured fastest, 7-link)
#: A polished posture is kept when its numpy residual is at most POLISH_FEASIBLE and its distance
#: to q_ref grew by at most the relative NORM_SLACK; it is feasible when the program's own
#: constraint (``EvalBinding``) is within PROGRAM_FEASIBLE
POLISH_FEASIBLE = 1e-10
NORM_SLACK = 1e-12
PROGRAM_FEASIBLE = 1e-9


def _polish(task, X, Q, group=POLISH_GROUP, q_ref=None, limits=None, from_outside=False):
    """Drake ``MathematicalProgram`` polish (SNOPT) of every posture.

    Demos are polished in fixed groups of ``group``: one program per group with the separable cost
    ``sum_k |q_k - q_ref_k|^2`` and one vectorised constraint ``[r(q_1, x_1); ...; r(q_k, x_k)] = 0`` whose
    block-diagonal Jacobian comes from the analytic task Jacobians (one Python callback per
    evaluation for the whole group, several times cheaper than one program per demo). Each demo's
    result is kept only when it is feasible to 1e-10 and its norm did not grow.

    Parameters
    ----------
    X : ndarray, shape (k, dim)
    Q : ndarray, shape (k, n)
    group : int
    q_ref : ndarray, shape (k, n) or (n,), optional
        Nominal postures (default 0).
    limits : tuple (lo (n,), hi (n,)), optional
        Bounds on every posture (:func:`via_limits`), added to the program as a bounding box.
    from_outside : bool
        The starts are infeasible points (postures clipped to the limits): keep every feasible
        result instead of only those whose distance to q_ref did not grow.

    Returns
    -------
    out : dict
        ``q`` (k, n) polished postures; ``feasible`` (k,) bool, the Drake program's constraint
        (``EvalBinding``) within 1e-9 at ``q``; ``changed`` (k,) bool.
    """
    from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
    from pydrake.solvers import MathematicalProgram, SnoptSolver

    solver = SnoptSolver()
    if not solver.available():
        raise RuntimeError("SNOPT is not available in this Drake build; use polish='verify'")
    n, m = task.n_links, task.n_constraints
    q_ref = _check_q_ref(q_ref, len(X), n)
    Q_out = Q.copy()
    feasible = np.zeros(len(X), dtype=bool)
    changed = np.zeros(len(X), dtype=bool)
    for start in range(0, len(X), group):
        Xg, Qg = X[start : start + group], Q[start : start + group]
        Rg = q_ref[start : start + group]
        k = len(Xg)

        def constraint(z, Xg=Xg, k=k):
            if z.dtype == object:  # AutoDiffXd: chain the analytic block-diagonal Jacobian
                r, J = task.residual_and_jacobian(ExtractValue(z).reshape(k, n), Xg)
                G = ExtractGradient(z).reshape(k, n, -1)
                # (k, m, n) x (k, n, g) -> (k, m, g)
                return InitializeAutoDiff(r.reshape(-1), np.einsum("kmn,kng->kmg", J, G).reshape(k * m, -1))
            return task.residual(np.asarray(z, dtype=float).reshape(k, n), Xg).reshape(-1)

        prog = MathematicalProgram()
        qv = prog.NewContinuousVariables(k * n, "q")
        prog.AddQuadraticCost(2.0 * np.eye(k * n), -2.0 * Rg.reshape(-1), qv, is_convex=True)
        binding = prog.AddConstraint(constraint, np.zeros(k * m), np.zeros(k * m), qv)
        if limits is not None:
            prog.AddBoundingBoxConstraint(np.tile(limits[0], k), np.tile(limits[1], k), qv)
        sl = slice(start, start + k)
        result = solver.Solve(prog, Qg.reshape(-1), None)
        Q1 = result.GetSolution(qv).reshape(k, n)
        keep = (
            np.all(np.isfinite(Q1), axis=1)
            & (np.abs(task.residual(np.nan_to_num(Q1), Xg)).max(axis=1) <= POLISH_FEASIBLE)
        )
        if not from_outside:
            keep &= np.sum((Q1 - Rg) ** 2, 1) <= np.sum((Qg - Rg) ** 2, 1) * (1 + NORM_SLACK)
        if limits is not None:
            keep &= np.all((Q1 >= limits[0]) & (Q1 <= limits[1]), axis=1)
        Q_out[sl][keep] = Q1[keep]
        changed[sl] = keep & np.any(Q1 != Qg, axis=1)
        viol = np.abs(prog.EvalBinding(binding, Q_out[sl].reshape(-1))).reshape(k, m)
        feasible[sl] = viol.max(axis=1) <= PROGRAM_FEASIBLE
        if limits is not None:
            feasible[sl] &= np.all((Q_out[sl] >= limits[0]) & (Q_out[sl] <= limits[1]), axis=1)
    return {"q": Q_out, "feasible": feasible, "changed": changed}
