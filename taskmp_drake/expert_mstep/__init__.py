"""Expert M-step of the jointly learned product of mixtures (thesis Sec. 5, Eq. 54-56).

With the responsibilities ``gamma`` of the I*J expert pairs fixed, the expert part of the
Q-function is (Eq. 54, simplified by the product identity in docs/design.md)

    l2 = sum_n sum_ij gamma_nij log N(w_n | mu_ij(x_n), Sigma_ij),

    P_ij = Sigma_1i^-1 + Sigma_2j^-1,  Sigma_ij = P_ij^-1,
    mu_ij(x) = Sigma_ij (Sigma_1i^-1 beta_1i + Sigma_2j^-1 beta_2j) x_b,   x_b = [x, 1] (bias LAST).

It depends on the data only through the per-pair weighted sums (:class:`ExpertStats`)

    N_ij = sum_n g,  S_ww = sum_n g w w^T,  S_wx = sum_n g w x_b^T,  S_xx = sum_n g x_b x_b^T,

so every solver works on arrays whose size does not depend on the number of points.

Regulariser
-----------
Deterministic demonstrations make the weights rank-deficient and the likelihood unbounded
(a pair precision can grow without limit along a direction with zero residual). We add
``reg * I`` to every data point's scatter, i.e. ``S_ww -> S_ww + reg * N_ij * I``, which is the
term ``-1/2 * reg * N_ij * tr(P_ij)`` per pair: a Wishart-type prior on the pair precision whose
strength grows with the pair's share of the data. For a single Gaussian it gives exactly
``Sigma = residual covariance + reg * I`` (scikit-learn's ``reg_covar``), so ``reg`` is a variance in
the units of ``w``. The regularised objective ``l2 - 1/2 reg sum_ij N_ij tr(P_ij)`` is what every solver
maximises and what the step acceptance compares, so solvers are comparable.

Solvers
-------
``"convex"`` (beyond the thesis)
    In natural parameters P = Sigma^-1, H = P beta the pair has precision P_1i + P_2j and
    information matrix H_1i + H_2j, and per pair (S_xx = L L^T)

        1/2 N log det P - 1/2 tr(P S_ww) + tr(H S_wx^T) - 1/2 tr((HL)^T P^-1 (HL)) + const,

    which is jointly concave (log det concave, matrix-fractional term convex, rest linear), with
    P_1i >= eps I, P_2j >= eps I so that every factor covariance exists. Global optimum (up to eps
    and the solver tolerance). Solved in whitened coordinates (:class:`_Whitening`: w' = M (w - B x_b),
    x centred and scaled), an exact affine change of variables that leaves the optimum unchanged
    and gives the solvers residual variances of order one instead of a spread of many decades.
    Backends (option ``backend``):

    ``"newton"`` (default, ``"auto"``)
        A primal log-barrier method in numpy (:func:`_solve_convex_newton`): Newton steps on
        l2 + mu sum_k log det(P_k - eps I) with the exact Hessian, mu reduced geometrically until
        the duality-gap bound mu (I + J) p is below ``tol`` times the total weight. The pair
        structure is exploited: pair (i, j) couples only factors 1i and 2j, so the Hessian is a
        sum of 2 x 2 factor-block pieces of size m = p(p+1)/2 + p(dx+1) (the matrix-fractional
        part assembled as a Gram matrix: positive semidefinite by construction, which the
        expanded Kronecker form is not in round-off on near-deterministic data), and within each
        expert set the factors do not couple: [[A, C], [C^T, D]] with A, D block-diagonal. The
        Jacobi-scaled system is solved by eliminating A block by block and factorising the
        J m x J m Schur complement (:func:`_block_psd_solve`) instead of the (I + J) m system.
        The information gauge (H_1i + D, H_2j - D) is removed by holding one factor's H fixed.
        The solve starts at a well-centred point (:func:`_central_start`: every pair at the
        global fit, P = I / 2 per factor in whitened coordinates), not at ``init_params``: the
        naive products the studies start from lie on the boundary P_k = eps I, where the barrier
        method jams. ``init_params`` picks the factor split of the optimum.
    ``"clarabel"`` / ``"scs"``
        The same problem as a Drake ``MathematicalProgram`` in the residual form and within-pair
        scaling of :class:`_ConicFrame` (exact rewrites without which the conic solvers stop far
        short of the optimum on near-deterministic demonstrations): ``AddMaximizeLogDeterminantCost``
        per pair, an epigraph matrix T_ij with the Schur-complement LMI [[T, E^T], [E, P]] >= 0,
        E = (H - P beta*) F, for the matrix-fractional term, LMIs for the bounds. Per pair one
        2p x 2p PSD block and p exponential cones (log det) and one (p + r) LMI, independent of n;
        interior-point cost grows steeply with p (``benchmarks/bench_expert_mstep.py`` compares
        the backends with each other and with :func:`convex_mstep_cvxpy`).
``"cholesky"`` (the thesis's)
    Sigma = A^T A + exp(a) I with A upper-triangular (Eq. 56); only the upper-triangle entries are
    decision variables (no equality constraints), the cost is a custom Drake cost that returns our
    analytic gradient; SNOPT (fallback IPOPT). Local optimum. The thesis's alternative -- the full A
    as variables with the strictly-lower entries bounded to zero -- is ``full_triangle=True``
    (SNOPT's dense quasi-Newton work grows with the number of variables, p^2 vs p(p+1)/2 per
    factor, and the bounds add nothing). Convergence from a random start is slow (the
    parametrisation is badly conditioned and redundant: exp(a) trades against A, plus the gauge
    below); the convex form is the reference for what a step can reach. Drake passes the cost an
    AutoDiff vector with a dense n_var x n_var gradient, so memory grows as n_var^2
    (:func:`mstep_memory`; refused up front above ``max_memory``).
``"lbfgs"`` / ``"lbfgs-fd"``
    ``scipy.optimize.minimize(method="L-BFGS-B")`` on the same Cholesky objective with the analytic
    gradient / with finite differences (peers for benchmarks).

Non-identifiability
-------------------
The pair densities are unchanged by (P_1i + C, P_2j - C, H_1i + D, H_2j - D) for all i, j at once
(any symmetric C keeping every factor positive definite, any D). The optimum *value* is unique
(convex form), the factor split is not. The convex solver returns, among the optimal splits, the one
whose natural parameters are closest (least squares) to the start, shrunk towards the raw solver
split as much as needed to keep every factor precision >= eps I. Only within-set differences
(P_1i - P_1i', H_1i - H_1i') are identified -- keep that in mind when reading "which expert
depends on which task dimension" off the betas.
"""

from __future__ import annotations

import time

import numpy as np

from taskmp_drake._checks import check_int, check_positive

from .cholesky import (
    _solve_cholesky_drake,
    _solve_cholesky_scipy,
    cholesky_objective_and_grad,
    cholesky_to_params,
    params_to_cholesky,
)
from .conic import CLARABEL_TOL, SCS_TOL, _solve_convex_drake, convex_mstep_cvxpy
from .coordinates import MIN_PRECISION, _default_eps, _regauge, _Whitening
from .memory import MAX_MEMORY, check_mstep_memory, mstep_memory
from .newton import NEWTON_GAP0, NEWTON_TOL, _central_start, _solve_convex_newton  # noqa: F401 (NEWTON_GAP0: public)
from .problem import (
    ExpertParams,
    ExpertStats,
    _check_stats_params,
    _check_total_weight,
    expert_objective,
    natural_objective_and_grad,
    pair_log_likelihood,
    sufficient_statistics,
)

__all__ = [
    "ExpertParams",
    "ExpertStats",
    "sufficient_statistics",
    "pair_log_likelihood",
    "expert_objective",
    "natural_objective_and_grad",
    "cholesky_objective_and_grad",
    "params_to_cholesky",
    "cholesky_to_params",
    "solve_expert_mstep",
    "convex_mstep_cvxpy",
    "SOLVERS",
    "MIN_PRECISION",
    "NEWTON_TOL",
    "MAX_MEMORY",
    "mstep_memory",
    "check_mstep_memory",
]

SOLVERS = ("convex", "cholesky", "lbfgs", "lbfgs-fd")
_WARM_MU0 = 1e-4  # first barrier weight of a warm-started Newton solve (option warm_start)
_WARM_MAX_NEWTON = 60  # Newton steps a warm start may take before the cold solve takes over
#: the options each solver accepts (besides ``max_memory``, which every solver does)
_OPTIONS = {
    "convex": {"backend", "eps", "min_precision", "regauge", "verbose", "whiten", "tol", "scs_tol",
               "warm_start"},
    "cholesky": {"whiten", "nlp", "max_iter", "tol", "full_triangle"},
    "lbfgs": {"whiten", "max_iter", "tol", "maxfun", "full_triangle"},
    "lbfgs-fd": {"whiten", "max_iter", "tol", "maxfun", "full_triangle"},
}
#: defaults of the Cholesky-form solvers: iterations (SNOPT major / L-BFGS-B) and tolerance
_CHOLESKY_MAX_ITER = {"cholesky": 500, "lbfgs": 15000, "lbfgs-fd": 15000}
_CHOLESKY_TOL = 1e-8


def solve_expert_mstep(X, W, gamma, init_params, solver="convex", reg=1e-6, stats=None, **opts):
    """One expert M-step: maximise the regularised l2 over both expert sets, gamma fixed.

    Parameters
    ----------
    X : array_like, shape (n, dx)
        Main task (bias appended last internally).
    W : array_like, shape (n, p)
    gamma : array_like, shape (n, I, J)
        Pair responsibilities (>= 0).
    init_params : ExpertParams
        Current parameters: start of local solvers, reference for acceptance and gauge.
    solver : {"convex", "cholesky", "lbfgs", "lbfgs-fd"}
    reg : float, >= 0
        Regulariser (variance added to each point's weight scatter; see module docstring).
    stats : ExpertStats, optional
        Precomputed :func:`sufficient_statistics` of (X, W, gamma); when given, X, W and gamma
        are not used (pass None) -- the EM loop computes the statistics once per M-step.
    **opts
        convex: ``backend`` ("auto" = "newton": the numpy barrier method; "clarabel" | "scs":
        the Drake conic program, falling back to the other conic solver), ``whiten`` (True: solve
        in the whitened
        coordinates of :class:`_Whitening`), ``eps`` (lower bound on factor precisions in the
        solver's coordinates; default ``min_precision``, i.e. with whitening no factor variance
        exceeds 1/min_precision times the global residual variance, without it
        ``min_precision`` / average data variance), ``min_precision`` (``MIN_PRECISION``), ``tol`` (Newton
        duality-gap target per unit weight, ``NEWTON_TOL``; Clarabel gap/feasibility tolerances, 1e-10), ``regauge`` (True: split closest to the start).
        convex with ``backend="scs"``: ``scs_tol`` (eps_abs = eps_rel, 1e-7).
        convex with the Newton backend: ``warm_start`` (False; True: ``init_params`` is near the
        optimum, so the barrier starts at a small weight; a cold solve follows if that does not
        end optimal within a few dozen steps). It pays only when gamma changed little; between
        EM iterations on Task1 the responsibilities move too far and the warm attempt is wasted,
        so :class:`~taskmp_drake.expert_learning.ProductOfMixtures` does not use it.
        cholesky / lbfgs / lbfgs-fd: ``whiten`` (False: the thesis's problem on the raw data; True:
        the same objective in the whitened coordinates of :class:`_Whitening`, better conditioned).
        cholesky: ``nlp`` ("snopt" | "ipopt"), ``max_iter`` (500 SNOPT major iterations), ``tol`` (1e-8),
        ``full_triangle`` (False: only upper-triangle variables; True: the thesis's full A with
        the lower half held at zero).
        lbfgs / lbfgs-fd: ``max_iter`` (15000), ``tol`` (1e-8), ``maxfun`` (None).
        every solver: ``max_memory`` (bytes, default :data:`MAX_MEMORY`): refuse up front (ValueError
        with the estimate of :func:`mstep_memory`) instead of running out of memory.

    Returns
    -------
    params : ExpertParams
        The new parameters if the regularised l2 improved, else ``init_params`` unchanged.
    info : dict
        ``l2_before``, ``l2_after`` (regularised objective, the one maximised and compared),
        ``loglik_before``, ``loglik_after`` (plain l2, reg = 0), ``accepted`` (bool), ``reason``,
        ``status`` (solver message), ``solver``, ``time`` (s, the solve), ``l2_trace``
        (regularised l2 per iteration for lbfgs, per cost evaluation for cholesky, empty for
        convex -- interior-point iterates are not feasible parameters), ``details``.

    Raises
    ------
    ValueError, TypeError
        Bad data (non-finite, wrong shapes, negative gamma), init_params not an ExpertParams or
        inconsistent with the data, unknown solver or option.
    """
    reg, stats = _checked_problem(X, W, gamma, init_params, solver, reg, stats, opts)
    l2_before = expert_objective(init_params, stats, reg)
    info = {
        "solver": solver,
        "l2_before": l2_before,
        "loglik_before": expert_objective(init_params, stats, 0.0),
        "l2_trace": [],
        "details": {},
    }
    t0 = time.perf_counter()
    candidate = None
    try:
        if solver == "convex":
            candidate, status = _convex_candidate(stats, reg, init_params, opts, info)
        else:
            candidate, status = _cholesky_candidate(solver, stats, reg, init_params, opts, info)
    except ValueError as exc:  # options were checked above: this is an invalid solver result
        status = f"solver returned invalid parameters: {exc}"
        candidate = None
    info["time"] = time.perf_counter() - t0
    info["status"] = status
    return _accept_or_keep(candidate, init_params, stats, reg, info)


def _checked_problem(X, W, gamma, init_params, solver, reg, stats, opts):
    """Validate the M-step's inputs and options (ValueError, TypeError); returns (reg, stats)."""
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if not isinstance(init_params, ExpertParams):
        raise TypeError(f"init_params must be an ExpertParams, got {type(init_params).__name__}")
    reg = check_positive("reg", reg, allow_zero=True)
    if stats is None:
        stats = sufficient_statistics(X, W, gamma)
    elif not isinstance(stats, ExpertStats):
        raise TypeError(f"stats must be an ExpertStats, got {type(stats).__name__}")
    _check_stats_params(init_params, stats)
    _check_options(solver, opts)
    _check_total_weight(stats)
    check_mstep_memory(solver, stats.shape, opts.get("max_memory"), backend=opts.get("backend", "auto"),
                       full_triangle=bool(opts.get("full_triangle", False)))
    return reg, stats


def _check_options(solver, opts):
    """Refuse an option ``solver`` does not take, or a value out of range (ValueError)."""
    allowed = _OPTIONS[solver] | {"max_memory"}
    unknown = set(opts) - allowed
    if unknown:
        raise ValueError(f"unknown option(s) {sorted(unknown)} for solver {solver!r}; allowed {sorted(allowed)}")

    if opts.get("backend", "auto") not in ("auto", "newton", "clarabel", "scs"):
        raise ValueError(f"backend must be 'auto', 'newton', 'clarabel' or 'scs', got {opts['backend']!r}")
    if opts.get("nlp", "snopt") not in ("snopt", "ipopt"):
        raise ValueError(f"nlp must be 'snopt' or 'ipopt', got {opts['nlp']!r}")
    for key in ("eps", "min_precision", "tol", "scs_tol"):
        if opts.get(key) is not None:
            check_positive(key, opts[key])
    for key in ("max_iter", "maxfun"):
        if opts.get(key) is not None:
            check_int(key, opts[key], minimum=1)


def _solver_frame(stats, reg, whiten):
    """The whitening (or None), and the statistics and regulariser in the solver's coordinates."""
    white = _Whitening(stats, reg) if whiten else None
    s_solve = white.stats(stats) if whiten else stats
    reg_solve = white.reg if whiten else reg
    return white, s_solve, reg_solve


def _convex_candidate(stats, reg, init_params, opts, info):
    """Solve the convex M-step; returns (candidate ExpertParams or None, status), fills ``info``."""
    whiten = bool(opts.get("whiten", True))
    white, s_solve, reg_solve = _solver_frame(stats, reg, whiten)
    eps = opts.get("eps")
    if eps is None:
        min_precision = check_positive("min_precision", opts.get("min_precision", MIN_PRECISION))
        eps = min_precision if whiten else _default_eps(stats, reg, min_precision)
    eps = check_positive("eps", eps)
    backend = opts.get("backend", "auto")
    ref = init_params.to_natural()
    start = white.forward(ref) if whiten else ref  # the start in the solver's coordinates
    if backend in ("auto", "newton"):
        tol = opts.get("tol", NEWTON_TOL)
        nat, status, details = None, "", {}
        if opts.get("warm_start", False):
            # a start near the optimum (the previous EM iteration's convex solution) is
            # close to the central path at a small mu: begin there, fall back to a cold
            # start if that does not end optimal
            nat, status, details = _solve_convex_newton(
                s_solve, reg_solve, eps, start=start, tol=tol, mu0=_WARM_MU0,
                max_newton=_WARM_MAX_NEWTON)
        if not status.endswith("optimal"):
            centre = _central_start(stats.shape, white if whiten else _Whitening(stats, reg), whiten)
            nat, status, details = _solve_convex_newton(s_solve, reg_solve, eps, start=centre, tol=tol)
    else:
        nat, status, details = _solve_convex_drake(
            s_solve, reg_solve, eps, backend=backend,
            verbose=opts.get("verbose", False), tol=opts.get("tol", CLARABEL_TOL),
            scs_tol=opts.get("scs_tol", SCS_TOL), fill=start,
        )
    info["details"] = details | {"eps": eps, "whiten": whiten}
    candidate = None
    if nat is not None:
        if opts.get("regauge", True):
            nat = _regauge(nat, start, eps)
        candidate = ExpertParams.from_natural(*(white.backward(nat) if whiten else nat))
    return candidate, status


def _cholesky_candidate(solver, stats, reg, init_params, opts, info):
    """Solve the Cholesky-form M-step (SNOPT / L-BFGS-B); returns (candidate or None, status)."""
    full = bool(opts.get("full_triangle", False))
    whiten = bool(opts.get("whiten", False))
    white, s_solve, reg_solve = _solver_frame(stats, reg, whiten)
    start = ExpertParams.from_natural(*white.forward(init_params.to_natural())) if whiten else init_params
    theta0, layout = params_to_cholesky(start, full=full)
    max_iter = opts.get("max_iter", _CHOLESKY_MAX_ITER[solver])
    tol = opts.get("tol", _CHOLESKY_TOL)
    if solver == "cholesky":
        theta, status, details = _solve_cholesky_drake(
            theta0, layout, s_solve, reg_solve, max_iter, tol, opts.get("nlp", "snopt"), info["l2_trace"]
        )
    else:
        theta, status, details = _solve_cholesky_scipy(
            theta0, layout, s_solve, reg_solve, max_iter, tol, solver == "lbfgs-fd",
            opts.get("maxfun"), info["l2_trace"],
        )
    info["details"] = details | {"whiten": whiten, "n_variables": layout.size}
    if whiten:  # traces were recorded in whitened coordinates: shift by the constant
        offset = info["l2_before"] - natural_objective_and_grad(
            *white.forward(init_params.to_natural()), s_solve, reg=reg_solve, grad=False)[0]
        info["l2_trace"][:] = [v + offset for v in info["l2_trace"]]
    candidate = None
    if np.all(np.isfinite(theta)):
        candidate = cholesky_to_params(theta, layout)
        if whiten:
            candidate = ExpertParams.from_natural(*white.backward(candidate.to_natural()))
    return candidate, status


def _accept_or_keep(candidate, init_params, stats, reg, info):
    """The candidate if it improves the regularised l2 (``info`` records the verdict), else the start."""
    l2_before = info["l2_before"]
    l2_after = -np.inf
    if candidate is not None:
        try:
            l2_after = expert_objective(candidate, stats, reg)
        except ValueError:
            l2_after = -np.inf
    if candidate is not None and np.isfinite(l2_after) and l2_after > l2_before:
        info.update(accepted=True, reason="l2 improved", l2_after=l2_after,
                    loglik_after=expert_objective(candidate, stats, 0.0))
        return candidate, info
    reason = "solver failed or returned invalid parameters" if candidate is None else "l2 did not improve"
    info.update(accepted=False, reason=reason, l2_after=l2_before, loglik_after=info["loglik_before"],
                l2_candidate=l2_after)
    return init_params, info
