"""The convex M-step as a conic program: Drake (Clarabel, SCS) and an independent cvxpy form.

Both pose the problem in the residual form and within-pair scaling of :class:`_ConicFrame`;
they are references for the Newton solver (:mod:`.newton`) and peers in the benchmarks.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from taskmp_drake._checks import check_positive

from .coordinates import MIN_PRECISION, _default_eps, _Whitening
from .problem import (
    ExpertParams,
    _active_mask,
    _active_pairs,
    _check_total_weight,
    _reg_matrix,
    _sym,
    expert_objective,
)

#: Clarabel's gap and feasibility tolerances (option ``tol`` of the conic backends)
CLARABEL_TOL = 1e-10
#: SCS's absolute and relative tolerance (option ``scs_tol``)
SCS_TOL = 1e-7
_SCS_MAX_ITERS = 200000
_RANK_RTOL = 1e-12  # eigenvalues of S_xx below this fraction of the largest count as zero
_TINY = 1e-300
_JITTER = 1e-12  # relative jitter that keeps the pooled residual covariance factorisable


class _ConicFrame:
    """Data and coordinates of the conic formulations (Drake, cvxpy) of the convex M-step.

    Interior-point conic solvers stop far short of the optimum on near-deterministic
    demonstrations (or fail with "insufficient progress") when given the natural-parameter form
    directly. Two exact rewrites fix that; the optimum is unchanged.

    *Residual form.* With a pair's own least-squares fit beta*_ij = S_wx S_xx^+ and residual
    scatter R_ij = S_ww - beta* S_xx beta*^T (S_wx lies in the row space of S_xx, so this is exact),

        tr(P S_ww) - 2 tr(H S_wx^T) + tr(H^T P^-1 H S_xx) = tr(P R) + tr(E^T P^-1 E),
        E = (H - P beta*) F,  F F^T = S_xx,

    so a pair contributes N/2 log det P - 1/2 tr(P (R + N reg)) - 1/2 tr(E^T P^-1 E), with E affine
    in (P, H) and zero at the pair's own fit. The natural form instead asks the solver to cancel
    terms of the size of the between-pair mean structure, many decades above the residuals.

    *Within-pair scaling.* w'' = L^-1 w with L L^T = sum_ij (R_ij + N_ij reg) / sum_ij N_ij, the
    pooled within-pair residual covariance: precisions P'' = L^T P L, information H'' = L^T H;
    the bound P >= eps I becomes P'' >= eps L^T L. The global whitening (:class:`_Whitening`)
    makes the *global* residual of order one, but the pairs' own residuals are many decades
    smaller on near-deterministic demonstrations; this scaling brings them to order one too.

    Factors without an active pair are not variables (their value does not change the
    objective); :meth:`solution` gives them ``fill`` or the broadest allowed precision, 2 eps I,
    with zero information.
    """

    def __init__(self, stats, reg, eps, rtol=_RANK_RTOL):
        n_i, n_j, p, d = stats.shape
        self.shape = stats.shape
        self.pairs = _active_pairs(stats)
        active = _active_mask(stats)
        self.free = (active.any(axis=1), active.any(axis=0))
        reg_mat = _reg_matrix(reg, p)
        eps_mat = _reg_matrix(eps, p)
        self.eps = eps_mat
        fits = []
        pooled = np.zeros((p, p))
        for i, j in self.pairs:
            eig, vec = np.linalg.eigh(stats.s_xx[i, j])
            keep = eig > rtol * max(float(eig[-1]), _TINY)
            vec, eig = vec[:, keep], eig[keep]
            swx_v = stats.s_wx[i, j] @ vec
            beta = swx_v / eig @ vec.T  # S_wx S_xx^+
            resid = _sym(stats.s_ww[i, j] - swx_v / eig @ swx_v.T) + stats.n[i, j] * reg_mat
            fits.append((beta, resid, vec * np.sqrt(eig)))
            pooled += resid
        n_tot = float(sum(stats.n[i, j] for i, j in self.pairs))
        cov = _sym(pooled) / max(n_tot, _TINY)
        jitter = _JITTER * max(float(np.trace(cov)) / p, _TINY)
        try:
            low = np.linalg.cholesky(cov + jitter * np.eye(p))
        except np.linalg.LinAlgError:
            raise ValueError("the pooled within-pair residual covariance is not positive definite "
                             "(no active pair, or reg = 0 on exact data): use reg > 0") from None
        self.low = low  # L: P'' = L^T P L, H'' = L^T H
        self.low_inv = scipy.linalg.solve_triangular(low, np.eye(p), lower=True)
        m = self.low_inv
        #: per active pair: (n, R'' + n reg'', beta'', F) in the scaled coordinates
        self.data = [(float(stats.n[i, j]), _sym(m @ resid @ m.T), m @ beta, fac)
                     for (i, j), (beta, resid, fac) in zip(self.pairs, fits)]
        self.bound = _sym(low.T @ eps_mat @ low)  # P'' >= bound

    def linear_coefficients(self):
        """Per factor, the matrix C_k of the linear cost 1/2 tr(P''_k C_k): sums of R'' over its pairs."""
        n_i, n_j, p, _ = self.shape
        coef = (np.zeros((n_i, p, p)), np.zeros((n_j, p, p)))
        for (i, j), (_, resid, _, _) in zip(self.pairs, self.data):
            coef[0][i] += resid
            coef[1][j] += resid
        return coef

    def solution(self, prec1, info1, prec2, info2, fill=None):
        """Scaled-coordinate factors (None for a factor without pairs) -> solver coordinates."""
        n_i, n_j, p, d = self.shape
        out = []
        for k, (precs, infos) in enumerate(((prec1, info1), (prec2, info2))):
            pk = np.empty((len(precs), p, p))
            hk = np.empty((len(precs), p, d))
            for m, (pr, hi) in enumerate(zip(precs, infos)):
                if pr is None:
                    pk[m] = fill[2 * k][m] if fill is not None else 2.0 * self.eps
                    hk[m] = fill[2 * k + 1][m] if fill is not None else 0.0
                else:
                    pk[m] = _sym(self.low_inv.T @ _sym(pr) @ self.low_inv)
                    hk[m] = self.low_inv.T @ hi
            out += [pk, hk]
        return tuple(out)


def _build_convex_program(frame):
    """MathematicalProgram of the convex M-step in the frame's residual form (minimises -l2 + const)."""
    from pydrake.solvers import MathematicalProgram

    n_i, n_j, p, d = frame.shape
    prog = MathematicalProgram()
    iu = np.triu_indices(p)
    # symmetric weight matrix mapping upper-triangle entries to tr(C P)
    tri_w = np.where(iu[0] == iu[1], 1.0, 2.0)
    prec_vars = [[prog.NewSymmetricContinuousVariables(p, f"P{k}_{m}") if frame.free[k - 1][m] else None
                  for m in range(n)] for k, n in ((1, n_i), (2, n_j))]
    info_vars = [[prog.NewContinuousVariables(p, d, f"H{k}_{m}") if frame.free[k - 1][m] else None
                  for m in range(n)] for k, n in ((1, n_i), (2, n_j))]
    coef = frame.linear_coefficients()
    for k in range(2):
        for m, pv in enumerate(prec_vars[k]):
            if pv is None:
                continue
            prog.AddLinearMatrixInequalityConstraint(pv - frame.bound)
            prog.AddLinearCost(0.5 * coef[k][m][iu] * tri_w, 0.0, pv[iu])
    for (i, j), (n, _, beta, fac) in zip(frame.pairs, frame.data):
        prec = prec_vars[0][i] + prec_vars[1][j]
        cost, _, _ = prog.AddMaximizeLogDeterminantCost(prec)
        ev = cost.evaluator()
        ev.UpdateCoefficients(0.5 * n * ev.a(), 0.5 * n * ev.b())
        r = fac.shape[1]
        if r == 0:
            continue
        tvar = prog.NewSymmetricContinuousVariables(r, f"T_{i}_{j}")
        prog.AddLinearCost(0.5 * np.ones(r), 0.0, np.diagonal(tvar).copy())
        resid = (info_vars[0][i] + info_vars[1][j] - prec @ beta) @ fac  # (p, r) affine expressions
        prog.AddLinearMatrixInequalityConstraint(np.block([[tvar, resid.T], [resid, prec]]))
    return prog, prec_vars, info_vars


def _solve_convex_drake(stats, reg, eps, backend="clarabel", verbose=False, tol=CLARABEL_TOL, scs_tol=SCS_TOL,
                        fill=None):
    """Solve the convex M-step with Drake (in the coordinates of :class:`_ConicFrame`).

    ``reg`` is a scalar or a (p, p) matrix R (scatter term S_ww + N_ij R). ``fill``: factors
    (P1, H1, P2, H2) whose entries are returned for factors without an active pair. Returns
    ((prec1, info1, prec2, info2) or None, status string, details dict).
    """
    from pydrake.solvers import ClarabelSolver, CommonSolverOption, ScsSolver, SolverOptions

    # numpy checks the FPU flags after object-dtype loops over Drake symbolic values and then
    # warns spuriously ("invalid value"); the expressions themselves are exact
    with np.errstate(invalid="ignore", over="ignore"):
        frame = _ConicFrame(stats, reg, eps)
        prog, prec_vars, info_vars = _build_convex_program(frame)
    solvers = {"clarabel": ClarabelSolver, "scs": ScsSolver}
    if backend not in solvers:
        raise ValueError(f"backend must be one of {sorted(solvers)}, got {backend!r}")
    order = [backend] + [b for b in ("clarabel", "scs") if b != backend]
    result = None
    tried = []
    for name in order:
        solver = solvers[name]()
        if not solver.available() or not solver.enabled():
            tried.append(f"{name}: unavailable")
            continue
        opts = SolverOptions()
        if verbose:
            opts.SetOption(CommonSolverOption.kPrintToConsole, 1)
        if name == "clarabel":
            for key in ("tol_gap_abs", "tol_gap_rel", "tol_feas"):
                opts.SetOption(ClarabelSolver.id(), key, float(tol))
        if name == "scs":
            opts.SetOption(ScsSolver.id(), "eps_abs", float(scs_tol))
            opts.SetOption(ScsSolver.id(), "eps_rel", float(scs_tol))
            opts.SetOption(ScsSolver.id(), "max_iters", _SCS_MAX_ITERS)
        result = solver.Solve(prog, None, opts)
        tried.append(f"{name}: {result.get_solution_result().name}")
        if result.is_success():
            break
    if result is None:
        raise RuntimeError("no SDP solver available in pydrake (tried Clarabel, SCS)")
    details = {"backend": tried[-1].split(":")[0], "attempts": tried}
    if not result.is_success():
        return None, "; ".join(tried), details
    try:
        det = result.get_solver_details()
        details["iterations"] = int(getattr(det, "iterations", getattr(det, "iter", -1)))
    except Exception:  # solver details are informational only
        pass
    sol = [[[None if v is None else result.GetSolution(v) for v in vars_[k]] for k in range(2)]
           for vars_ in (prec_vars, info_vars)]
    return frame.solution(sol[0][0], sol[1][0], sol[0][1], sol[1][1], fill=fill), "; ".join(tried), details


def convex_mstep_cvxpy(stats, reg=1e-6, eps=None, min_precision=None, solver="CLARABEL", whiten=True,
                       solver_options=None):
    """Independent cvxpy formulation of the convex M-step (``cp.log_det``, ``cp.matrix_frac``).

    The problem is the one :func:`solve_expert_mstep` solves, posed in the residual form and the
    within-pair scaling of :class:`_ConicFrame` (exact rewrites that the conic solvers need on
    near-deterministic demonstrations); cvxpy's own canonicalisation and solver do the rest, so
    agreement with the Drake program and the Newton solver checks all three.

    Parameters
    ----------
    stats : ExpertStats
    reg : float
    eps : float, optional
        Lower bound on factor precisions in the solver's coordinates; default ``min_precision``
        with whitening (the same problem as ``solve_expert_mstep(..., solver="convex")``), else
        ``min_precision`` / average data variance.
    solver : str
        cvxpy solver name.
    whiten : bool
        Solve in the whitened coordinates of :class:`_Whitening` (the same feasible set as the
        default convex M-step, so the optima are comparable).
    solver_options : dict, optional
        Passed to ``cvxpy.Problem.solve``.

    Returns
    -------
    params : ExpertParams
    value : float
        The regularised l2 of ``params`` (evaluated with :func:`expert_objective`).
    status : str
        cvxpy's status.

    Raises
    ------
    RuntimeError
        If the solver fails or ends with a status other than optimal (inaccurate).
    """
    import cvxpy as cp

    reg = check_positive("reg", reg, allow_zero=True)
    _check_total_weight(stats)
    white = _Whitening(stats, reg) if whiten else None
    s_solve = white.stats(stats) if whiten else stats
    reg_solve = white.reg if whiten else reg
    if eps is None:
        min_precision = MIN_PRECISION if min_precision is None else check_positive("min_precision", min_precision)
        eps = min_precision if whiten else _default_eps(stats, reg, min_precision)
    frame = _ConicFrame(s_solve, reg_solve, eps)
    n_i, n_j, p, d = frame.shape
    prec = [[cp.Variable((p, p), symmetric=True) if frame.free[k][m] else None for m in range(n)]
            for k, n in enumerate((n_i, n_j))]
    info = [[cp.Variable((p, d)) if frame.free[k][m] else None for m in range(n)]
            for k, n in enumerate((n_i, n_j))]
    cons = [v >> frame.bound for v in prec[0] + prec[1] if v is not None]
    terms = []
    for (i, j), (n, resid, beta, fac) in zip(frame.pairs, frame.data):
        pair_prec = prec[0][i] + prec[1][j]
        term = 0.5 * n * cp.log_det(pair_prec) - 0.5 * cp.trace(pair_prec @ resid)
        if fac.shape[1]:
            term -= 0.5 * cp.matrix_frac((info[0][i] + info[1][j] - pair_prec @ beta) @ fac, pair_prec)
        terms.append(term)
    problem = cp.Problem(cp.Maximize(cp.sum(terms)), cons)
    try:
        problem.solve(solver=solver, **(solver_options or {}))
    except cp.error.SolverError as exc:
        raise RuntimeError(f"cvxpy could not solve the convex M-step: {exc}") from exc
    if problem.status not in ("optimal", "optimal_inaccurate"):
        raise RuntimeError(f"cvxpy could not solve the convex M-step: status {problem.status}")
    nat = frame.solution(*[[None if v is None else v.value for v in vars_[k]]
                           for k in range(2) for vars_ in (prec, info)])
    params = ExpertParams.from_natural(*(white.backward(nat) if whiten else nat))
    return params, expert_objective(params, stats, reg), str(problem.status)

