"""The thesis's Cholesky parametrisation of the expert M-step (Eq. 56) and its local solvers.

Sigma = A^T A + exp(a) I per factor, A upper-triangular: the flat vector theta, its analytic
gradient, and the Drake (SNOPT / IPOPT) and scipy (L-BFGS-B) solvers on it.
"""

from __future__ import annotations

import numpy as np

from .problem import ExpertParams, _spd_solve, _sym, natural_objective_and_grad

_MAX_LOG_DIAG = 600.0  # exp(a) beyond this overflows the objective; such points count as infeasible
#: L-BFGS-B's relative cost-decrease tolerance (the gradient tolerance ``tol`` decides)
_LBFGS_FTOL = 1e-15


class _CholLayout:
    """Index bookkeeping of the flat vector theta = [factor-1 blocks, factor-2 blocks].

    Each factor's block is [beta (p*d), A (p(p+1)/2 upper entries, row-major, or p*p full), a (1)].
    """

    def __init__(self, n_i, n_j, p, d, full=False):
        self.n_i, self.n_j, self.p, self.d, self.full = n_i, n_j, p, d, full
        self.iu = np.triu_indices(p)
        self.n_a = p * p if full else len(self.iu[0])
        self.block = p * d + self.n_a + 1
        self.size = (n_i + n_j) * self.block

    def split(self, theta):
        """theta (size,) -> betas (K, p, d), A (K, p, p) upper, a (K,) for K = I + J factors."""
        blocks = theta.reshape(self.n_i + self.n_j, self.block)
        p, d = self.p, self.d
        betas = blocks[:, : p * d].reshape(-1, p, d)
        a_ent = blocks[:, p * d : p * d + self.n_a]
        if self.full:
            amat = a_ent.reshape(-1, p, p)
        else:
            amat = np.zeros((len(blocks), p, p))
            amat[:, self.iu[0], self.iu[1]] = a_ent
        return betas, amat, blocks[:, -1]

    def join(self, g_beta, g_amat, g_a):
        p, d = self.p, self.d
        g_ent = g_amat.reshape(len(g_a), p * p) if self.full else g_amat[:, self.iu[0], self.iu[1]]
        return np.concatenate([g_beta.reshape(len(g_a), p * d), g_ent, g_a[:, None]], axis=1).ravel()

    def lower_indices(self):
        """Flat theta indices of the strictly-lower A entries (only for ``full=True``)."""
        if not self.full:
            return np.zeros(0, dtype=int)
        p = self.p
        il = np.tril_indices(p, -1)
        local = self.p * self.d + il[0] * p + il[1]
        starts = np.arange(self.n_i + self.n_j) * self.block
        return (starts[:, None] + local[None, :]).ravel()


def params_to_cholesky(params, full=False, diag_fraction=0.5):
    """Flat Cholesky vector theta (Eq. 56) of ``params``.

    Sigma = A^T A + exp(a) I with exp(a) = ``diag_fraction`` * smallest eigenvalue of Sigma and
    A the upper Cholesky factor of Sigma - exp(a) I.

    Returns
    -------
    theta : ndarray, shape ((I + J) * (p*(dx+1) + n_A + 1),)
    layout : _CholLayout
    """
    layout = _CholLayout(params.n_experts1, params.n_experts2, params.n_weights, params.n_task_b, full)
    covs = np.concatenate([params.covs1, params.covs2])
    betas = np.concatenate([params.betas1, params.betas2])
    diag = diag_fraction * np.linalg.eigvalsh(covs)[:, 0]
    low = np.linalg.cholesky(covs - diag[:, None, None] * np.eye(layout.p))
    return layout.join(betas, np.swapaxes(low, -1, -2), np.log(diag)), layout


def cholesky_to_params(theta, layout):
    """ExpertParams of a flat Cholesky vector (inverse of :func:`params_to_cholesky`)."""
    betas, amat, a = layout.split(np.asarray(theta, dtype=float))
    # (K, p, p) <- (K, p, p) x2 : A^T A
    covs = np.einsum("kba,kbc->kac", amat, amat) + np.exp(a)[:, None, None] * np.eye(layout.p)
    n_i = layout.n_i
    return ExpertParams(betas[:n_i], covs[:n_i], betas[n_i:], covs[n_i:])


def cholesky_objective_and_grad(theta, layout, stats, reg=0.0):
    """Regularised l2 and its analytic gradient in the Cholesky parametrisation (Eq. 56).

    Derived via natural parameters: with G_P, G_H the natural gradients of a factor,
    P = Sigma^-1 and H = P beta,

        dl/dbeta  = P G_H,
        dl/dSigma = -P (G_P + sym(G_H beta^T)) P,
        dl/dA     = 2 A dl/dSigma   (upper entries),
        dl/da     = exp(a) tr(dl/dSigma).

    Parameters
    ----------
    theta : ndarray, shape (layout.size,)
    layout : _CholLayout
    stats : ExpertStats
    reg : float

    Returns
    -------
    value : float
    grad : ndarray, shape (layout.size,)
    """
    betas, amat, a = layout.split(np.asarray(theta, dtype=float))
    if not (np.all(np.isfinite(theta)) and np.all(a < _MAX_LOG_DIAG)):
        raise ValueError("Cholesky parameters are not finite (or exp(a) overflows): not positive definite")
    p = layout.p
    eye = np.eye(p)
    # (K, p, p) <- (K, p, p) x2 : A^T A
    covs = np.einsum("kba,kbc->kac", amat, amat) + np.exp(a)[:, None, None] * eye
    rhs = np.concatenate([np.broadcast_to(eye, covs.shape), betas], axis=-1)
    sol, _ = _spd_solve("factor covariance", covs, rhs)
    precs, infos = _sym(sol[..., :p]), sol[..., p:]
    n_i = layout.n_i
    value, (gp1, gh1, gp2, gh2) = natural_objective_and_grad(
        precs[:n_i], infos[:n_i], precs[n_i:], infos[n_i:], stats, reg=reg
    )
    g_prec = np.concatenate([gp1, gp2])
    g_info = np.concatenate([gh1, gh2])
    # (K, p, d) <- (K, p, p), (K, p, d)
    g_beta = np.einsum("kab,kbd->kad", precs, g_info)
    # (K, p, p) <- (K, p, d), (K, p, d): G_H beta^T
    ghb = np.einsum("kad,kbd->kab", g_info, betas)
    g_cov = -precs @ (g_prec + _sym(ghb)) @ precs
    g_amat = 2.0 * amat @ g_cov
    g_a = np.exp(a) * np.trace(g_cov, axis1=-2, axis2=-1)
    return value, layout.join(g_beta, g_amat, g_a)


def _solve_cholesky_drake(theta0, layout, stats, reg, max_iter, tol, nlp, trace):
    """Maximise the Cholesky-form l2 with a Drake MathematicalProgram (SNOPT, fallback IPOPT)."""
    from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue
    from pydrake.solvers import IpoptSolver, MathematicalProgram, SnoptSolver, SolverOptions

    prog = MathematicalProgram()
    z = prog.NewContinuousVariables(layout.size, "theta")

    def cost(x):
        if x.dtype == float:
            try:
                val, _ = cholesky_objective_and_grad(x, layout, stats, reg)
            except ValueError:
                return np.inf
            return -val
        xv = ExtractValue(x).ravel()
        dx = ExtractGradient(x)  # (size, n_derivatives)
        try:
            val, g = cholesky_objective_and_grad(xv, layout, stats, reg)
        except ValueError:  # not PD at a trial point: report a huge cost, zero slope
            return AutoDiffXd(np.inf, np.zeros(dx.shape[1]))
        trace.append(val)
        return AutoDiffXd(-val, -(g @ dx))

    prog.AddCost(cost, z)
    lower = layout.lower_indices()
    if len(lower):  # the thesis's formulation: full A, strictly lower entries held at zero
        prog.AddBoundingBoxConstraint(np.zeros(len(lower)), np.zeros(len(lower)), z[lower])
    prog.SetInitialGuess(z, theta0)
    order = [nlp] + [s for s in ("snopt", "ipopt") if s != nlp]
    solvers = {"snopt": SnoptSolver, "ipopt": IpoptSolver}
    tried = []
    result = None
    for name in order:
        if name not in solvers:
            raise ValueError(f"nlp must be 'snopt' or 'ipopt', got {name!r}")
        solver = solvers[name]()
        if not solver.available() or not solver.enabled():
            tried.append(f"{name}: unavailable")
            continue
        opts = SolverOptions()
        if name == "snopt":
            opts.SetOption(SnoptSolver.id(), "Major iterations limit", int(max_iter))
            opts.SetOption(SnoptSolver.id(), "Major optimality tolerance", float(tol))
        else:
            opts.SetOption(IpoptSolver.id(), "max_iter", int(max_iter))
            opts.SetOption(IpoptSolver.id(), "tol", float(tol))
            opts.SetOption(IpoptSolver.id(), "print_level", 0)
        result = solver.Solve(prog, theta0, opts)
        tried.append(f"{name}: {result.get_solution_result().name}")
        # an iteration limit still yields a usable (feasible) point: the acceptance test decides
        if np.all(np.isfinite(result.GetSolution(z))):
            break
    if result is None:
        raise RuntimeError("neither SNOPT nor IPOPT is available in pydrake")
    return result.GetSolution(z), "; ".join(tried), {"backend": tried[-1].split(":")[0]}


def _solve_cholesky_scipy(theta0, layout, stats, reg, max_iter, tol, fd, maxfun, trace):
    from scipy.optimize import minimize

    def fun(th):
        try:
            val, g = cholesky_objective_and_grad(th, layout, stats, reg)
        except ValueError:
            return (np.inf, np.zeros_like(th)) if not fd else np.inf
        return (-val, -g) if not fd else -val

    iters = []

    def callback(xk):
        try:
            iters.append(cholesky_objective_and_grad(xk, layout, stats, reg)[0])
        except ValueError:
            pass

    options = {"maxiter": int(max_iter), "gtol": float(tol), "ftol": _LBFGS_FTOL}
    if maxfun is not None:
        options["maxfun"] = int(maxfun)
    res = minimize(fun, theta0, jac=not fd, method="L-BFGS-B", callback=callback, options=options)
    trace.extend(iters)
    return res.x, f"lbfgs: {res.message}", {"iterations": int(res.nit), "evaluations": int(res.nfev)}


