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

import dataclasses
import time

import numpy as np
import scipy.linalg
import scipy.linalg.blas
import scipy.sparse.csgraph

from ._checks import as_float_array, check_int, check_positive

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
_LOG2PI = np.log(2.0 * np.pi)
#: Default lower bound on factor precisions in whitened coordinates: no factor variance exceeds
#: 1 / MIN_PRECISION times the global residual variance (every factor covariance exists).
MIN_PRECISION = 1e-3
#: duality-gap target of the Newton solver per unit of total weight (nats per data point): far below
#: anything EM resolves, and above the round-off of l2 on near-deterministic data (1e-10 stalled)
NEWTON_TOL = 1e-8
_WARM_MU0 = 1e-4  # first barrier weight of a warm-started Newton solve (option warm_start)
#: duality-gap bound of the first centring of a cold Newton solve, nats per unit of total weight:
#: the first barrier weight is mu0 = NEWTON_GAP0 * total weight / (number of barrier terms)
NEWTON_GAP0 = 0.1
_MAX_EXPAND = 10  # a full Newton step may be stretched up to 2**_MAX_EXPAND times (forward tracking)
_WARM_MAX_NEWTON = 60  # Newton steps a warm start may take before the cold solve takes over
_MAX_LOG_DIAG = 600.0  # exp(a) beyond this overflows the objective; such points count as infeasible


def _sym(m):
    """Symmetric part of a (stack of) square matrices, shape (..., p, p)."""
    return 0.5 * (m + np.swapaxes(m, -1, -2))


def _spd_solve(name, a, b):
    """Solve a X = b for a stack of SPD matrices a (..., p, p), b (..., p, k), via Cholesky.

    Returns X (..., p, k) and log det a (...,). Raises ValueError naming ``name`` if not PD.
    """
    try:
        low = np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        eig = np.linalg.eigvalsh(_sym(a))
        raise ValueError(
            f"{name} is not positive definite (smallest eigenvalue {np.min(eig):.3e})"
        ) from None
    logdet = 2.0 * np.sum(np.log(np.diagonal(low, axis1=-2, axis2=-1)), axis=-1)
    # forward/back substitution through the batched Cholesky factor (np.linalg.solve on the
    # triangular factors is exact for triangular systems and keeps the batching)
    y = np.linalg.solve(low, b)
    x = np.linalg.solve(np.swapaxes(low, -1, -2), y)
    return x, logdet


# --------------------------------------------------------------------------------------------
# parameters and statistics
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class ExpertParams:
    """Parameters of the two expert sets (means use the main task x_b = [x, 1], bias last).

    Parameters
    ----------
    betas1 : ndarray, shape (I, p, dx + 1)
        Regression matrices of factor-1 experts, mu_1i(x) = betas1[i] @ x_b.
    covs1 : ndarray, shape (I, p, p)
        Covariances of factor-1 experts (symmetric positive definite).
    betas2 : ndarray, shape (J, p, dx + 1)
    covs2 : ndarray, shape (J, p, p)

    Raises
    ------
    ValueError
        On inconsistent shapes, non-finite entries, asymmetric or non-PD covariances.
    """

    betas1: np.ndarray
    covs1: np.ndarray
    betas2: np.ndarray
    covs2: np.ndarray

    def __post_init__(self):
        b1 = as_float_array("betas1", self.betas1, ndim=3).copy()
        b2 = as_float_array("betas2", self.betas2, ndim=3).copy()
        n_i, p, d = b1.shape
        n_j = b2.shape[0]
        if b2.shape[1:] != (p, d):
            raise ValueError(f"betas2 must have shape (J, {p}, {d}) like betas1, got {b2.shape}")
        if d < 1 or p < 1 or n_i < 1 or n_j < 1:
            raise ValueError(f"empty parameter arrays: betas1 {b1.shape}, betas2 {b2.shape}")
        c1 = as_float_array("covs1", self.covs1, shape=(n_i, p, p)).copy()
        c2 = as_float_array("covs2", self.covs2, shape=(n_j, p, p)).copy()
        for name, c in (("covs1", c1), ("covs2", c2)):
            scale = max(1.0, float(np.max(np.abs(c))))
            if np.max(np.abs(c - np.swapaxes(c, -1, -2))) > 1e-8 * scale:
                raise ValueError(f"{name} must be symmetric")
            try:
                np.linalg.cholesky(c)
            except np.linalg.LinAlgError:
                eig = np.linalg.eigvalsh(_sym(c))
                raise ValueError(
                    f"{name} must be positive definite; smallest eigenvalue {np.min(eig):.3e}"
                ) from None
        for name, arr in (("betas1", b1), ("covs1", _sym(c1)), ("betas2", b2), ("covs2", _sym(c2))):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_experts1(self):
        return self.betas1.shape[0]

    @property
    def n_experts2(self):
        return self.betas2.shape[0]

    @property
    def n_weights(self):
        """p, the weight dimension."""
        return self.betas1.shape[1]

    @property
    def n_task_b(self):
        """dx + 1, the task dimension with bias."""
        return self.betas1.shape[2]

    def to_natural(self):
        """Natural parameters (P1, H1, P2, H2), P = Sigma^-1 (I|J, p, p), H = P beta (I|J, p, dx+1)."""
        p = self.n_weights
        eye = np.eye(p)
        out = []
        for name, beta, cov in (("covs1", self.betas1, self.covs1), ("covs2", self.betas2, self.covs2)):
            # (K, p, p + d) <- solve(cov (K, p, p), [I | beta] (K, p, p + d))
            rhs = np.concatenate([np.broadcast_to(eye, cov.shape), beta], axis=-1)
            sol, _ = _spd_solve(name, cov, rhs)
            out += [_sym(sol[..., :p]), sol[..., p:]]
        return tuple(out)

    @classmethod
    def from_natural(cls, prec1, info1, prec2, info2):
        """Inverse of :meth:`to_natural`; precisions must be positive definite."""
        prec1 = as_float_array("prec1", prec1, ndim=3)
        prec2 = as_float_array("prec2", prec2, ndim=3)
        info1 = as_float_array("info1", info1, ndim=3)
        info2 = as_float_array("info2", info2, ndim=3)
        p = prec1.shape[1]
        eye = np.eye(p)
        out = []
        for name, prec, info in (("prec1", prec1, info1), ("prec2", prec2, info2)):
            prec = _sym(prec)
            rhs = np.concatenate([np.broadcast_to(eye, prec.shape), info], axis=-1)
            sol, _ = _spd_solve(name, prec, rhs)
            out += [sol[..., p:], _sym(sol[..., :p])]
        return cls(betas1=out[0], covs1=out[1], betas2=out[2], covs2=out[3])

    def pair_gaussians(self):
        """Pair regression matrices (I, J, p, dx+1) and covariances (I, J, p, p) of Eq. 48."""
        p1, h1, p2, h2 = self.to_natural()
        prec = p1[:, None] + p2[None, :]
        info = h1[:, None] + h2[None, :]
        p = self.n_weights
        rhs = np.concatenate([np.broadcast_to(np.eye(p), prec.shape), info], axis=-1)
        sol, _ = _spd_solve("pair precision", prec, rhs)
        return sol[..., p:], _sym(sol[..., :p])

    def copy(self):
        return ExpertParams(self.betas1, self.covs1, self.betas2, self.covs2)


@dataclasses.dataclass(frozen=True, eq=False)
class ExpertStats:
    """Per-pair weighted sufficient statistics of one M-step.

    Attributes
    ----------
    n : ndarray, shape (I, J)
        N_ij = sum_n gamma_nij.
    s_ww : ndarray, shape (I, J, p, p)
    s_wx : ndarray, shape (I, J, p, dx + 1)
    s_xx : ndarray, shape (I, J, dx + 1, dx + 1)
    """

    n: np.ndarray
    s_ww: np.ndarray
    s_wx: np.ndarray
    s_xx: np.ndarray

    @property
    def shape(self):
        """(I, J, p, dx + 1)."""
        return self.s_wx.shape


def _check_data(X, W, gamma):
    X = as_float_array("X", X, ndim=2)
    W = as_float_array("W", W, ndim=2)
    gamma = as_float_array("gamma", gamma, ndim=3)
    if not (len(X) == len(W) == len(gamma)):
        raise ValueError(
            f"X, W and gamma must have the same number of rows, got {len(X)}, {len(W)}, {len(gamma)}"
        )
    if len(X) == 0:
        raise ValueError("need at least one data point, got 0")
    if np.any(gamma < 0):
        raise ValueError("gamma (responsibilities) must be >= 0")
    return X, W, gamma


def sufficient_statistics(X, W, gamma):
    """Per-pair weighted sums of the data, computed once for a whole M-step.

    Parameters
    ----------
    X : array_like, shape (n, dx)
        Main task (without bias; the bias column is appended LAST).
    W : array_like, shape (n, p)
        Weights.
    gamma : array_like, shape (n, I, J)
        Responsibilities of the pairs (non-negative).

    Returns
    -------
    ExpertStats
    """
    X, W, gamma = _check_data(X, W, gamma)
    n = len(X)
    xb = np.concatenate([X, np.ones((n, 1))], axis=1)
    # (I, J) <- (n, I, J)
    n_ij = gamma.sum(axis=0)
    # (n, I, J, p) <- (n, I, J), (n, p): responsibility-weighted weights
    gw = gamma[..., None] * W[:, None, None, :]
    # (I, J, p, p) <- (n, I, J, p), (n, p)
    s_ww = np.einsum("nija,nb->ijab", gw, W, optimize=True)
    # (I, J, p, dx+1) <- (n, I, J, p), (n, dx+1)
    s_wx = np.einsum("nija,nd->ijad", gw, xb, optimize=True)
    # (I, J, dx+1, dx+1) <- (n, I, J), (n, dx+1), (n, dx+1)
    s_xx = np.einsum("nij,nd,ne->ijde", gamma, xb, xb, optimize=True)
    return ExpertStats(n=n_ij, s_ww=_sym(s_ww), s_wx=s_wx, s_xx=_sym(s_xx))


def pair_log_likelihood(params, X, W):
    """log N(w_n | mu_ij(x_n), Sigma_ij) of every point under every pair (for the E-step).

    Parameters
    ----------
    params : ExpertParams
    X : array_like, shape (n, dx)
    W : array_like, shape (n, p)

    Returns
    -------
    ndarray, shape (n, I, J)
    """
    if not isinstance(params, ExpertParams):
        raise TypeError(f"params must be an ExpertParams, got {type(params).__name__}")
    X = as_float_array("X", X, ndim=2, shape=(None, params.n_task_b - 1))
    W = as_float_array("W", W, ndim=2, shape=(len(X), params.n_weights))
    p1, h1, p2, h2 = params.to_natural()
    # (I, J, p, p), (I, J, p, dx+1)
    prec = p1[:, None] + p2[None, :]
    info = h1[:, None] + h2[None, :]
    xb = np.concatenate([X, np.ones((len(X), 1))], axis=1)
    beta, logdet = _spd_solve("pair precision", prec, info)
    # (n, I, J, p) <- (n, p) - (I, J, p, d) x (n, d): residuals
    resid = W[:, None, None, :] - np.einsum("ijad,nd->nija", beta, xb)
    # (n, I, J) <- (n, I, J, p), (I, J, p, p), (n, I, J, p): Mahalanobis terms
    maha = np.einsum("nija,ijab,nijb->nij", resid, prec, resid, optimize=True)
    return 0.5 * (logdet[None] - params.n_weights * _LOG2PI - maha)


def _check_total_weight(stats):
    """The M-steps need data: a positive total responsibility (else every estimate is undefined)."""
    total = float(np.sum(stats.n))
    if not total > 0.0:
        raise ValueError(f"the responsibilities have total weight {total:g}: no pair has data to fit")


def _check_stats_params(params, stats):
    if not isinstance(params, ExpertParams):
        raise TypeError(f"params must be an ExpertParams, got {type(params).__name__}")
    if not isinstance(stats, ExpertStats):
        raise TypeError(f"stats must be an ExpertStats, got {type(stats).__name__}")
    want = (params.n_experts1, params.n_experts2, params.n_weights, params.n_task_b)
    if stats.shape != want:
        raise ValueError(f"stats have shape (I, J, p, dx+1) = {stats.shape}, params {want}")


# --------------------------------------------------------------------------------------------
# objective and gradients
# --------------------------------------------------------------------------------------------


def natural_objective_and_grad(prec1, info1, prec2, info2, stats, reg=0.0, grad=True):
    """Regularised l2 and its gradient in natural parameters.

    Parameters
    ----------
    prec1 : ndarray, shape (I, p, p)
    info1 : ndarray, shape (I, p, dx+1)
    prec2 : ndarray, shape (J, p, p)
    info2 : ndarray, shape (J, p, dx+1)
    stats : ExpertStats
    reg : float or ndarray, shape (p, p)
        Regulariser (variance added to each point's scatter, see module docstring); a matrix R
        adds N_ij R to S_ww (used in whitened coordinates).
    grad : bool

    Returns
    -------
    value : float
    grads : tuple (dP1 (I,p,p), dH1 (I,p,dx+1), dP2 (J,p,p), dH2 (J,p,dx+1)) or None
        dP is the symmetric matrix gradient (d value = tr(dP^T dP_var) for symmetric variations).

    Raises
    ------
    ValueError
        If a pair precision is not positive definite.
    """
    p = prec1.shape[-1]
    # (I, J, p, p), (I, J, p, dx+1): pair precision and information matrix
    prec = prec1[:, None] + prec2[None, :]
    info = info1[:, None] + info2[None, :]
    eye = np.eye(p)
    rhs = np.concatenate([info, np.broadcast_to(eye, prec.shape)], axis=-1) if grad else info
    sol, logdet = _spd_solve("pair precision", prec, rhs)
    beta = sol[..., : info.shape[-1]]  # (I, J, p, dx+1): pair regression matrix P^-1 H
    n_ij = stats.n
    # (I, J) <- (I, J, p, p) x2 : tr(P S_ww)
    tr_ps = np.einsum("ijab,ijab->ij", prec, stats.s_ww)
    reg_mat = _reg_matrix(reg, p)
    # (I, J) <- (I, J, p, p), (p, p) : tr(P R)
    tr_pr = np.einsum("ijab,ab->ij", prec, reg_mat)
    # (I, J) <- (I, J, p, d) x2 : tr(H S_wx^T)
    lin = np.einsum("ijad,ijad->ij", info, stats.s_wx)
    # (I, J, p, dx+1) <- (I, J, p, d), (I, J, d, d): beta S_xx
    bs = np.einsum("ijad,ijde->ijae", beta, stats.s_xx)
    # (I, J) <- (I, J, p, d) x2 : tr(H^T P^-1 H S_xx)
    quad = np.einsum("ijae,ijae->ij", info, bs)
    per_pair = 0.5 * n_ij * (logdet - p * _LOG2PI) - 0.5 * tr_ps - 0.5 * n_ij * tr_pr + lin - 0.5 * quad
    value = float(np.sum(per_pair))
    if not grad:
        return value, None
    cov = _sym(sol[..., info.shape[-1]:])
    # (I, J, p, p) <- (I, J, p, d), (I, J, p, d): beta S_xx beta^T
    bsb = np.einsum("ijae,ijbe->ijab", bs, beta)
    g_prec = 0.5 * n_ij[..., None, None] * (cov - reg_mat) - 0.5 * stats.s_ww + 0.5 * _sym(bsb)
    g_info = stats.s_wx - bs
    return value, (g_prec.sum(1), g_info.sum(1), g_prec.sum(0), g_info.sum(0))


def expert_objective(params, stats, reg=0.0):
    """Regularised expert cost l2 (Eq. 54) of ``params`` on ``stats``.

    ``reg = 0`` gives the plain l2 = sum_n sum_ij gamma_nij log N(w_n | mu_ij(x_n), Sigma_ij).

    Parameters
    ----------
    params : ExpertParams
    stats : ExpertStats
    reg : float, >= 0

    Returns
    -------
    float
    """
    _check_stats_params(params, stats)
    reg = check_positive("reg", reg, allow_zero=True)
    value, _ = natural_objective_and_grad(*params.to_natural(), stats, reg=reg, grad=False)
    return value


# --------------------------------------------------------------------------------------------
# Cholesky parametrisation (Eq. 56)
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# convex solver (Drake) and its cvxpy reference
# --------------------------------------------------------------------------------------------


def _matrix_sqrt_factor(s_xx, rtol=1e-12):
    """L (d, r) with L L^T = s_xx (symmetric PSD), dropping numerically zero directions."""
    eig, vec = np.linalg.eigh(s_xx)
    keep = eig > rtol * max(float(eig[-1]), 1e-300)
    return vec[:, keep] * np.sqrt(eig[keep])


def _default_eps(stats, reg, min_precision):
    """Lower bound eps on every factor precision: min_precision / (average data variance + reg)."""
    n_tot = float(stats.n.sum())
    s_ww = stats.s_ww.sum(axis=(0, 1))
    s_w = stats.s_wx[..., -1].sum(axis=(0, 1))
    mean = s_w / n_tot
    var = (np.trace(s_ww) / n_tot - mean @ mean) / stats.shape[2]
    return min_precision / (max(var, 0.0) + reg + 1e-300)


def _reg_matrix(reg, p):
    """Regulariser as a (p, p) matrix (scalar reg -> reg * I)."""
    reg = np.asarray(reg, dtype=float)
    return reg * np.eye(p) if reg.ndim == 0 else reg


class _Whitening:
    """Affine change of coordinates that preconditions the convex M-step.

    w' = M (w - B x_b) and x_b = T x_b', with B the global weighted least-squares fit,
    M = L^-1 for L L^T = (global residual covariance + reg I) and T centring/scaling x. The
    objective changes by the constant N log|det M| only; factor natural parameters map as
    P' = M^-T P M^-1, H' = M^-T (H - P B) T, and back as P = M^T P' M, H = M^T H' T^-1 + P B.
    The regulariser reg I becomes reg M M^T. Interior-point solvers then see residual
    variances of order one instead of a spread of many decades (needed on near-deterministic data).
    """

    def __init__(self, stats, reg):
        n_i, n_j, p, d = stats.shape
        n_tot = float(stats.n.sum())
        s_xx = stats.s_xx.sum(axis=(0, 1))
        s_wx = stats.s_wx.sum(axis=(0, 1))
        s_ww = stats.s_ww.sum(axis=(0, 1))
        mean_x = s_xx[:-1, -1] / n_tot
        var_x = np.diag(s_xx)[:-1] / n_tot - mean_x**2
        scale_x = np.sqrt(np.where(var_x > 1e-12 * max(1.0, float(np.max(var_x, initial=0.0))), var_x, 1.0))
        self.t = np.eye(d)
        self.t[:-1, :-1] = np.diag(scale_x)
        self.t[:-1, -1] = mean_x
        t_inv = np.linalg.solve(self.t, np.eye(d))
        # global fit in the scaled x coordinates (well conditioned), mapped back: B = B' T^-1
        sxx_s = t_inv @ s_xx @ t_inv.T
        swx_s = s_wx @ t_inv.T
        ridge = 1e-10 * np.trace(sxx_s) / d
        b_s = np.linalg.solve(sxx_s + ridge * np.eye(d), swx_s.T).T
        self.b = b_s @ t_inv
        resid = s_ww - self.b @ s_wx.T - s_wx @ self.b.T + self.b @ s_xx @ self.b.T
        cov = _sym(resid) / n_tot + _reg_matrix(reg, p)
        jitter = 1e-12 * max(float(np.trace(s_ww)) / (n_tot * p), 1e-300)
        low = np.linalg.cholesky(cov + jitter * np.eye(p))
        self.m = np.linalg.solve(low, np.eye(p))  # M = L^-1 (p x p, lower triangular)
        self.m_inv = low
        self.t_inv = t_inv
        self.reg = reg * self.m @ self.m.T

    def stats(self, stats):
        """Statistics of the whitened data, computed from the raw ones (exact algebra)."""
        m, b, t_inv = self.m, self.b, self.t_inv
        # (I, J, p, p): [I, -B] S_zz [I, -B]^T with z = [w; x_b]
        sw_b = np.einsum("ijad,bd->ijab", stats.s_wx, b)
        bsb = np.einsum("ad,ijde,be->ijab", b, stats.s_xx, b)
        r_ww = stats.s_ww - sw_b - np.swapaxes(sw_b, -1, -2) + bsb
        # (I, J, p, d) <- S_wx - B S_xx
        r_wx = stats.s_wx - np.einsum("ad,ijde->ijae", b, stats.s_xx)
        return ExpertStats(
            n=stats.n,
            s_ww=_sym(m @ r_ww @ m.T),
            s_wx=m @ r_wx @ t_inv.T,
            s_xx=_sym(t_inv @ stats.s_xx @ t_inv.T),
        )

    def forward(self, nat):
        """Raw factor natural parameters -> whitened."""
        out = []
        for k in (0, 2):
            prec, info = nat[k], nat[k + 1]
            # P' = M^-T P M^-1 = L^T P L ; H' = L^T (H - P B) T
            out += [_sym(self.m_inv.T @ prec @ self.m_inv), self.m_inv.T @ (info - prec @ self.b) @ self.t]
        return tuple(out)

    def backward(self, nat):
        """Whitened factor natural parameters -> raw."""
        out = []
        for k in (0, 2):
            prec_w, info_w = nat[k], nat[k + 1]
            prec = _sym(self.m.T @ prec_w @ self.m)
            out += [prec, self.m.T @ info_w @ self.t_inv + prec @ self.b]
        return tuple(out)


def _active_mask(stats, tol=1e-12):
    """(I, J) bool: pairs whose weight is not negligible (relative to the largest, at least 1)."""
    return stats.n > tol * max(1.0, float(stats.n.max()))


def _active_pairs(stats, tol=1e-12):
    return [(i, j) for i, j in zip(*np.nonzero(_active_mask(stats, tol)))]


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

    def __init__(self, stats, reg, eps, rtol=1e-12):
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
            keep = eig > rtol * max(float(eig[-1]), 1e-300)
            vec, eig = vec[:, keep], eig[keep]
            swx_v = stats.s_wx[i, j] @ vec
            beta = swx_v / eig @ vec.T  # S_wx S_xx^+
            resid = _sym(stats.s_ww[i, j] - swx_v / eig @ swx_v.T) + stats.n[i, j] * reg_mat
            fits.append((beta, resid, vec * np.sqrt(eig)))
            pooled += resid
        n_tot = float(sum(stats.n[i, j] for i, j in self.pairs))
        cov = _sym(pooled) / max(n_tot, 1e-300)
        jitter = 1e-12 * max(float(np.trace(cov)) / p, 1e-300)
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


def _solve_convex_drake(stats, reg, eps, backend="clarabel", verbose=False, tol=1e-10, scs_tol=1e-7, fill=None):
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
            opts.SetOption(ScsSolver.id(), "max_iters", 200000)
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


def _regauge(nat_new, nat_ref, eps):
    """Pick the factor split of ``nat_new`` closest to ``nat_ref`` (pairs unchanged).

    Shift C (symmetric), D: P_1i + tC, P_2j - tC, H_1i + D, H_2j - D, with the least-squares C, D
    towards the reference and the largest t in [0, 1] that keeps every precision >= eps I.
    """
    p1, h1, p2, h2 = nat_new
    r1, g1, r2, g2 = nat_ref
    n_i, n_j = len(p1), len(p2)
    c = ((r1 - p1).sum(0) - (r2 - p2).sum(0)) / (n_i + n_j)
    dm = ((g1 - h1).sum(0) - (g2 - h2).sum(0)) / (n_i + n_j)

    def ok(t):
        mins = np.concatenate([np.linalg.eigvalsh(p1 + t * c)[:, 0], np.linalg.eigvalsh(p2 - t * c)[:, 0]])
        return np.all(mins >= 0.999 * eps)

    t = 1.0
    if not ok(1.0):
        lo, hi = 0.0, 1.0
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
        t = lo
    return p1 + t * c, h1 + dm, p2 - t * c, h2 - dm


# --------------------------------------------------------------------------------------------
# convex solver: structured Newton barrier method (numpy)
# --------------------------------------------------------------------------------------------


class _NewtonLayout:
    """Flat vector of the Newton solver: per factor [upper triangle of P (p(p+1)/2), H (p*d)].

    Factors k = 0..I-1 are set 1, I..I+J-1 set 2. Only ``free`` factors (those with at least one
    active pair) are optimised, the others keep their start. The information matrix of the last
    free factor is held at its start value: that removes the gauge (H_1i + D, H_2j - D), which
    leaves every pair unchanged, so the optimum value is the same.
    """

    def __init__(self, n_i, n_j, p, d, free):
        self.n_i, self.n_j, self.p, self.d = n_i, n_j, p, d
        self.iu = np.triu_indices(p)
        self.n_p = len(self.iu[0])
        self.m = self.n_p + p * d
        # row-major flat indices of (a, b) and (b, a) for every upper-triangle entry (a <= b)
        self.idx_ab = self.iu[0] * p + self.iu[1]
        self.idx_ba = self.iu[1] * p + self.iu[0]
        self.half_diag = np.where(self.iu[0] == self.iu[1], 0.5, 1.0)
        local = np.zeros((n_i + n_j, self.m), dtype=bool)
        local[free] = True
        local[int(np.flatnonzero(free)[-1]), self.n_p:] = False
        self.mask = local.ravel()  # variables among the (I + J) * m entries
        self.size = int(self.mask.sum())

    def reduce(self, x, axis):
        """U^T along ``axis`` (length p*p, row-major symmetric-matrix variations) -> upper triangle.

        U maps upper-triangle coordinates y to vec(P) (P_ab = P_ba = y_ab); for a symmetric
        matrix gradient G, U^T vec(G) is G_aa on the diagonal and G_ab + G_ba off it.
        """
        x = np.moveaxis(x, axis, -1)
        out = (x[..., self.idx_ab] + x[..., self.idx_ba]) * self.half_diag
        return np.moveaxis(out, -1, axis)

    def unpack(self, vec, start):
        """Flat variables + start (n_f, m) -> precisions (n_f, p, p), information (n_f, p, d)."""
        full = start.copy().ravel()
        full[self.mask] = vec
        full = full.reshape(-1, self.m)
        prec = np.zeros((len(full), self.p, self.p))
        prec[:, self.iu[0], self.iu[1]] = full[:, : self.n_p]
        prec = prec + np.swapaxes(np.triu(prec, 1), -1, -2)
        return prec, full[:, self.n_p:].reshape(-1, self.p, self.d)

    def pack(self, prec, info):
        """(n_f, p, p), (n_f, p, d) -> the full (n_f, m) block array."""
        return np.concatenate([prec[:, self.iu[0], self.iu[1]], info.reshape(len(info), -1)], axis=1)


def _pair_curvature(prec, info, stats, layout):
    """Negated Hessian of every pair's l2 in [upper(P), vec(H)] coordinates, (I, J, m, m).

    With P = L L^T, A = L^-T (so Sigma = P^-1 = A A^T), B = Sigma H and S_xx = F F^T, the
    second differential of a pair's l2 along (dP, dH) is minus

        N/2 ||A^T dP A||_F^2 + ||A^T (dH - dP B) F||_F^2,

    (log det part, matrix-fractional part). Both are squared norms of linear maps of (dP, dH), so
    the curvature is assembled as a Gram matrix G^T G -- positive semidefinite by construction,
    however ill-conditioned P is (the expanded Kronecker form cancels large terms and loses
    definiteness in round-off). Row-major vec: (X Y Z).ravel() = kron(X, Z^T) Y.ravel().
    """
    p, d = layout.p, layout.d
    low = np.linalg.cholesky(prec)  # (I, J, p, p)
    eye = np.broadcast_to(np.eye(p), prec.shape)
    a_t = np.linalg.solve(low, eye)  # A^T = L^-1, lower triangular
    beta = np.linalg.solve(np.swapaxes(low, -1, -2), a_t @ info)  # Sigma H
    # F: per pair square-root factor of S_xx (d x d, eigen-based: S_xx may be singular)
    eig, vec = np.linalg.eigh(stats.s_xx)
    fac = vec * np.sqrt(np.clip(eig, 0.0, None))[..., None, :]  # (I, J, d, d)

    def kron(x, y):
        # (..., rx*ry, cx*cy) <- (..., rx, cx), (..., ry, cy), batched Kronecker product
        out = x[..., :, None, :, None] * y[..., None, :, None, :]
        sh = out.shape
        return out.reshape(*sh[:-4], sh[-4] * sh[-3], sh[-2] * sh[-1])

    bf_t = np.swapaxes(beta @ fac, -1, -2)  # (I, J, d, p): (B F)^T
    g_fp = -layout.reduce(kron(a_t, bf_t), -1)  # (I, J, p*d, n_p): dP part of A^T dP B F
    g_fh = kron(a_t, np.swapaxes(fac, -1, -2))  # (I, J, p*d, p*d)
    g_fp_t = np.swapaxes(g_fp, -1, -2)
    k_pp = g_fp_t @ g_fp + 0.5 * stats.n[..., None, None] * _sym_kron_reduced(a_t, layout)
    k_hp = np.swapaxes(g_fh, -1, -2) @ g_fp  # (I, J, p*d, n_p)
    k_hh = np.swapaxes(g_fh, -1, -2) @ g_fh
    top = np.concatenate([k_pp, np.swapaxes(k_hp, -1, -2)], axis=-1)
    return np.concatenate([top, np.concatenate([k_hp, k_hh], axis=-1)], axis=-2)


def _sym_kron_reduced(a_t, layout):
    """U^T kron(Sigma, Sigma) U for Sigma = A A^T, in upper-triangle coordinates, (..., n_p, n_p).

    Entry (ab, cd) is h_ab h_cd (2 Sigma_ac Sigma_bd + 2 Sigma_ad Sigma_bc), h = 1/2 on the
    diagonal (a = b) and 1 off it: the quadratic form tr(Sigma dP Sigma dP) in those coordinates.
    """
    cov = np.swapaxes(a_t, -1, -2) @ a_t  # Sigma = A A^T, PSD by construction
    ia, ib = layout.iu
    s_ac = cov[..., ia[:, None], ia[None, :]]
    s_bd = cov[..., ib[:, None], ib[None, :]]
    s_ad = cov[..., ia[:, None], ib[None, :]]
    s_bc = cov[..., ib[:, None], ia[None, :]]
    h = layout.half_diag
    return 2.0 * (h[:, None] * h[None, :]) * (s_ac * s_bd + s_ad * s_bc)


def _block_psd_solve(a_blocks, cross, d_blocks, g1, g2, active=None):
    """Solve [[A, C], [C^T, D]] [x1; x2] = [g1; g2] for the PSD Newton matrix of the pair structure.

    A = blockdiag(a_blocks) (I, m, m), D = blockdiag(d_blocks) (J, m, m), C = cross (I, m, J, m).
    Symmetric Jacobi scaling first (the factor blocks differ by many decades), then block
    elimination of A: with A_i = L_i L_i^T and F_i = L_i^-1 C_i, the Schur complement
    S = D - sum_i F_i^T F_i is factorised. A growing ridge is added if round-off makes a
    pivot non-positive (the matrix is PSD in exact arithmetic); None if that does not help.
    ``active`` (I, J) bool (default all): the blocks C_ij that may be non-zero (the active pairs;
    the others must be zero): F_i and F_i^T F_i are formed on factor i's active columns only (a
    few of the J on the sparse pair graphs of expert learning), and S is factorised per group of
    coupled set-2 factors (:func:`_sparse_schur_solve`).

    Returns
    -------
    ndarray, shape (I + J, m), or None
    """
    n_i, m = a_blocks.shape[:2]
    n_j = d_blocks.shape[0]
    active = np.ones((n_i, n_j), dtype=bool) if active is None else active
    da = np.sqrt(np.maximum(np.einsum("kii->ki", a_blocks), 1e-300))  # (I, m)
    dd = np.sqrt(np.maximum(np.einsum("kii->ki", d_blocks), 1e-300))  # (J, m)
    a_s = a_blocks / (da[:, :, None] * da[:, None, :])
    d_s = d_blocks / (dd[:, :, None] * dd[:, None, :])
    c_s = cross / (da[:, :, None, None] * dd[None, None, :, :])
    g1s, g2s = g1 / da, g2 / dd
    for ridge in (1e-14, 1e-12, 1e-10, 1e-8):
        try:
            low = np.linalg.cholesky(a_s + ridge * np.eye(m))  # (I, m, m)
        except np.linalg.LinAlgError:
            continue
        out = _sparse_schur_solve(low, c_s, d_s, g1s, g2s, active, ridge)
        if out is not None:
            return np.concatenate([out[0] / da, out[1] / dd])
    return None


def _central_start(shape, white, whitened):
    """Well-centred start of the cold Newton solve: every pair at the global least-squares fit.

    In whitened coordinates every factor gets P = I / 2 and H = 0 (each pair: precision I, the
    global residual covariance, and mean the global fit); ``whitened`` False maps that back to
    raw coordinates. The solve does not start at the caller's parameters: the naive product's
    factors have precisions at the bound eps in the directions the other set models and 1e4 above
    it in others, and from such a point on the boundary the primal barrier method jams (steps
    halved against the boundary, 0.04 nats per step, iteration limit on Task1 at reg_covar 1e-4).
    The objective is concave, so the optimum does not depend on the start; the caller's
    parameters only pick the factor split (:func:`_regauge`).
    """
    n_i, n_j, p, d = shape
    half = 0.5 * np.eye(p)
    nat = (np.broadcast_to(half, (n_i, p, p)).copy(), np.zeros((n_i, p, d)),
           np.broadcast_to(half, (n_j, p, p)).copy(), np.zeros((n_j, p, d)))
    return nat if whitened else white.backward(nat)


def _sparse_schur_solve(low, c_s, d_s, g1s, g2s, active, ridge):
    """The elimination of :func:`_block_psd_solve` on the non-zero blocks of C only.

    ``low`` (I, m, m): Cholesky factors of the scaled A blocks; returns (x1 (I, m), x2 (J, m)) or
    None if the Schur complement is not positive definite.
    """
    n_i, m = g1s.shape
    n_j = g2s.shape[0]
    schur = np.zeros((n_j, m, n_j, m))
    rhs2 = g2s.copy()
    pieces = []
    for k in range(n_i):
        cols = np.flatnonzero(active[k])
        rhs = np.concatenate([c_s[k][:, cols, :].reshape(m, len(cols) * m), g1s[k][:, None]], axis=1)
        sol = scipy.linalg.solve_triangular(low[k], rhs, lower=True, check_finite=False)
        f_k, y_k = sol[:, :-1], sol[:, -1]
        if len(cols):
            a = len(cols)
            schur[cols[:, None], :, cols[None, :], :] -= (f_k.T @ f_k).reshape(a, m, a, m).transpose(0, 2, 1, 3)
            rhs2[cols] -= (f_k.T @ y_k).reshape(a, m)
        pieces.append((cols, f_k, y_k))
    ii = np.arange(m)
    for k in range(n_j):
        schur[k, :, k, :] += d_s[k]
        schur[k, ii, k, ii] += ridge
    # set-2 factors that share no set-1 factor do not couple in S: factorise each group's block
    linked = (active.T.astype(int) @ active.astype(int)) > 0
    _, label = scipy.sparse.csgraph.connected_components(linked, directed=False)
    x2 = np.empty((n_j, m))
    for g in np.unique(label):
        idx = np.flatnonzero(label == g)
        block = schur[idx[:, None], :, idx[None, :], :].transpose(0, 2, 1, 3).reshape(len(idx) * m, -1)
        try:
            cf = scipy.linalg.cho_factor(block, lower=False, overwrite_a=True, check_finite=False)
        except np.linalg.LinAlgError:
            return None
        x2[idx] = scipy.linalg.cho_solve(cf, rhs2[idx].ravel(), check_finite=False).reshape(len(idx), m)
    x1 = np.empty((n_i, m))
    for k, (cols, f_k, y_k) in enumerate(pieces):
        r1 = y_k - f_k @ x2[cols].ravel() if len(cols) else y_k
        x1[k] = scipy.linalg.solve_triangular(low[k], r1, lower=True, trans="T", check_finite=False)
    return x1, x2


def _solve_convex_newton(stats, reg, eps, start, tol=NEWTON_TOL, max_newton=300, mu_factor=0.01, mu0=None, loose=0.1):
    """Maximise the regularised l2 over factor natural parameters with P_k >= eps I: barrier Newton.

    A primal log-barrier method on F_mu = l2 + mu sum_k log det(P_k - eps I): Newton steps with
    the exact Hessian (assembled pair by pair: pair (i, j) couples only factors 1i and 2j, so
    the system is sum over pairs of 2 x 2 factor blocks), backtracking to stay strictly feasible
    and to increase F_mu, mu reduced by ``mu_factor`` after every centring until the duality gap
    bound mu * (I + J) * p is below ``tol`` times the total weight. The objective is concave, so
    the result is the global optimum to that gap.

    Two choices set the number of Newton steps. The first barrier weight (``mu0`` None) gives a
    gap bound of ``NEWTON_GAP0`` nats per unit of weight: a large mu0 only adds centrings, since the
    start (the central point of :func:`_central_start`, under-confident) is far from every centre anyway. And a full Newton
    step that increases F_mu is stretched (t = 2, 4, ...) while F_mu keeps increasing: from
    precisions too small by a factor s, Newton on N/2 log det P - 1/2 tr(P S) only doubles them
    per step (about log2 s damped steps of N p/2 log 2 each); forward tracking covers that
    distance in a few. Any step that increases F_mu keeps the method's convergence guarantee.

    Parameters
    ----------
    stats : ExpertStats
    reg : float or ndarray (p, p)
    eps : float
    start : tuple (P1, H1, P2, H2)
        Start (need not be strictly feasible: precisions are lifted to >= 2 eps).
    tol, max_newton, mu_factor : float, int, float
    mu0 : float, optional
        First barrier weight; None: from ``NEWTON_GAP0`` (a warm start passes a small one).

    Returns
    -------
    nat : tuple (P1, H1, P2, H2) or None
    status : str
    details : dict
        ``iterations`` (Newton steps), ``centrings``, ``gap_bound``.
    """
    n_i, n_j, p, d = stats.shape
    active = _active_mask(stats)
    free = np.concatenate([active.any(axis=1), active.any(axis=0)])
    if not free.any():
        return tuple(start), "newton: no data", {"iterations": 0}
    # dead pairs contribute nothing: zero their statistics so they drop out of sums and curvature
    st = ExpertStats(n=np.where(active, stats.n, 0.0),
                     s_ww=np.where(active[..., None, None], stats.s_ww, 0.0),
                     s_wx=np.where(active[..., None, None], stats.s_wx, 0.0),
                     s_xx=np.where(active[..., None, None], stats.s_xx, 0.0))
    layout = _NewtonLayout(n_i, n_j, p, d, free)
    act_i, act_j = np.nonzero(active)
    act_stats = ExpertStats(n=st.n[act_i, act_j][:, None], s_ww=st.s_ww[act_i, act_j][:, None],
                            s_wx=st.s_wx[act_i, act_j][:, None], s_xx=st.s_xx[act_i, act_j][:, None])
    eye = np.eye(p)
    prec0 = np.concatenate([start[0], start[2]])
    info0 = np.concatenate([start[1], start[3]])
    # lift the start into the strict interior (P_k - eps I >= eps I)
    low = np.linalg.eigvalsh(prec0)[:, 0]
    prec0 = prec0 + np.maximum(2.0 * eps - low, 0.0)[:, None, None] * eye
    base = layout.pack(prec0, info0)
    x = base.ravel()[layout.mask].copy()
    n_f = n_i + n_j
    n_tot = float(st.n.sum())
    n_barrier = int(free.sum()) * p
    gap_target = tol * max(n_tot, 1.0)
    if mu0 is None:
        mu0 = NEWTON_GAP0 * max(n_tot, 1.0) / n_barrier

    def split(prec, info):
        return prec[:n_i], info[:n_i], prec[n_i:], info[n_i:]

    def value(vec, mu):
        prec, info = layout.unpack(vec, base)
        try:
            low_b = np.linalg.cholesky(prec[free] - eps * eye)
        except np.linalg.LinAlgError:
            return -np.inf
        try:
            val, _ = natural_objective_and_grad(*split(prec, info), st, reg=reg, grad=False)
        except ValueError:
            return -np.inf
        return val + mu * 2.0 * float(np.sum(np.log(np.diagonal(low_b, axis1=-2, axis2=-1))))

    def grad_curv(vec, mu):
        prec, info = layout.unpack(vec, base)
        p1, h1, p2, h2 = split(prec, info)
        val, (gp1, gh1, gp2, gh2) = natural_objective_and_grad(p1, h1, p2, h2, st, reg=reg)
        # barrier: gradient mu (P_k - eps I)^-1 and curvature mu ||C^-1 dP C^-T||^2 (Gram form,
        # PSD by construction) with P_k - eps I = C C^T
        c_inv = np.linalg.solve(np.linalg.cholesky(prec[free] - eps * eye), np.broadcast_to(eye, prec[free].shape))
        slack_inv = np.swapaxes(c_inv, -1, -2) @ c_inv  # (F, p, p)
        g_prec = np.concatenate([gp1, gp2])
        g_prec[free] += mu * slack_inv
        g_info = np.concatenate([gh1, gh2])
        g_full = np.concatenate([layout.reduce(g_prec.reshape(n_f, p * p), -1),
                                 g_info.reshape(n_f, p * d)], axis=1)  # (n_f, m)
        # curvature blocks: set-1 factors couple only to set-2 factors (through their pair), so
        # the matrix is [[A, C], [C^T, D]] with A (I blocks) and D (J blocks) block-diagonal
        # only active pairs have curvature (a dead pair's statistics are zero): assembled for
        # those alone, scattered into the factor blocks
        curv = _pair_curvature((p1[act_i] + p2[act_j])[:, None], (h1[act_i] + h2[act_j])[:, None],
                               act_stats, layout)[:, 0]  # (n_active, m, m)
        mm = layout.m
        diag_blocks = np.zeros((n_f, mm, mm))
        for k, (i, j) in enumerate(zip(act_i, n_i + act_j)):  # the active pairs: a handful
            diag_blocks[i] += curv[k]
            diag_blocks[j] += curv[k]
        n_p = layout.n_p
        # barrier curvature mu U^T kron(S^-1, S^-1) U on the P block of every free factor
        diag_blocks[free, :n_p, :n_p] += mu * _sym_kron_reduced(c_inv, layout)
        cross = np.zeros((n_i, mm, n_j, mm))
        cross[act_i, :, act_j, :] = curv  # (I, m, J, m), zero outside the active pairs
        # fixed entries (frozen factors, the gauge-fixing H): zero rows/columns, unit diagonal
        fixed = ~layout.mask.reshape(n_f, layout.m)
        diag_blocks[np.broadcast_to(fixed[:, :, None], diag_blocks.shape)] = 0.0
        diag_blocks[np.broadcast_to(fixed[:, None, :], diag_blocks.shape)] = 0.0
        ii = np.arange(layout.m)
        diag_blocks[:, ii, ii] += fixed
        cross[fixed[:n_i]] = 0.0
        cross[:, :, fixed[n_i:]] = 0.0
        g_full[fixed] = 0.0
        return g_full, diag_blocks, cross

    def newton_step(g_full, diag_blocks, cross):
        step = _block_psd_solve(diag_blocks[:n_i], cross, diag_blocks[n_i:], g_full[:n_i], g_full[n_i:],
                                active=active)
        return None if step is None else step.ravel()[layout.mask], g_full.ravel()[layout.mask]

    mu = mu0
    n_newton = 0
    centrings = 0
    per_centring = []
    status = "newton: iteration limit"
    f_cur = value(x, mu)
    while n_newton < max_newton:
        # centring: Newton on F_mu to a small decrement
        centred = False
        while n_newton < max_newton:
            step, g = newton_step(*grad_curv(x, mu))
            if step is None:
                return None, "newton: curvature not positive definite", {"iterations": n_newton}
            decrement = float(g @ step)
            n_newton += 1
            final = mu * n_barrier <= gap_target
            # centred enough (Newton decrement), or below what round-off in F lets us resolve
            if decrement <= max(2e-3 * gap_target if final else loose * mu * n_barrier,
                                1e-14 * abs(f_cur)):
                centred = True
                break
            t = 1.0
            while t > 1e-10:
                f_new = value(x + t * step, mu)
                if f_new > f_cur and f_new >= f_cur + 0.25 * t * decrement:
                    break
                t *= 0.5
            else:
                break  # no progress possible at this mu (round-off): move on
            for _ in range(_MAX_EXPAND if t == 1.0 else 0):  # forward tracking (see docstring)
                f_try = value(x + 2.0 * t * step, mu)
                if not f_try > f_new:
                    break
                t, f_new = 2.0 * t, f_try
            x = x + t * step
            f_cur = f_new
        centrings += 1
        per_centring.append(n_newton - sum(per_centring))
        if mu * n_barrier <= gap_target:
            # stalled by round-off, but the Newton decrement bounds the distance to the centre
            # (lambda^2 / 2) below the gap target or the resolution of F: also optimal
            ok = centred or 0.5 * decrement <= max(gap_target, 1e-10 * abs(f_cur))
            status = "newton: optimal" if ok else "newton: stalled in the last centring (round-off)"
            break
        mu *= mu_factor
        f_cur = value(x, mu)
    prec, info = layout.unpack(x, base)
    return split(prec, info), status, {"iterations": n_newton, "centrings": per_centring,
                                       "gap_bound": mu * n_barrier}


# --------------------------------------------------------------------------------------------
# Cholesky-form solvers
# --------------------------------------------------------------------------------------------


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

    options = {"maxiter": int(max_iter), "gtol": float(tol), "ftol": 1e-15}
    if maxfun is not None:
        options["maxfun"] = int(maxfun)
    res = minimize(fun, theta0, jac=not fd, method="L-BFGS-B", callback=callback, options=options)
    trace.extend(iters)
    return res.x, f"lbfgs: {res.message}", {"iterations": int(res.nit), "evaluations": int(res.nfev)}


# --------------------------------------------------------------------------------------------
# memory
# --------------------------------------------------------------------------------------------

#: Default cap on the working memory one M-step may need (bytes); larger problems are refused up
#: front with the estimate (option ``max_memory`` of :func:`solve_expert_mstep`).
MAX_MEMORY = 4 << 30


def mstep_memory(solver, n_experts1, n_experts2, n_weights, n_task_b, backend="auto", full_triangle=False):
    """Estimated peak working memory (bytes) of one expert M-step, from the problem's shape alone.

    ``"cholesky"``: Drake hands the cost an AutoDiff vector whose gradient is the identity over
    all (I + J) * (p * (dx + 1) + p(p+1)/2 + 1) variables, i.e. a dense n_var x n_var matrix,
    the cost's AutoDiff temporaries hold at least two more of that size, and SNOPT keeps a dense
    quasi-Newton matrix of the same size: 4 * 8 * n_var^2 (two copies underestimated it: a 2 x 2
    M-step at p = 80 estimated at 2.9 GiB ran out of a 6 GiB address space).
    ``"convex"`` (Newton): per pair an m x m curvature block (m = p(p+1)/2 + p(dx+1)) in a few
    copies and its Kronecker pieces (p^2 x p d), the I m x J m eliminated coupling and the
    J m x J m Schur complement of the block solve.
    ``"convex"`` with a Drake conic backend: one dense (2p)(2p+1)/2 block per pair (log-det
    cone) in the KKT factor. ``"lbfgs"``/``"lbfgs-fd"``: O(I * J * p^2) (analytic gradient).
    """
    n_i, n_j, p, d = (int(v) for v in (n_experts1, n_experts2, n_weights, n_task_b))
    n_f, n_pairs = n_i + n_j, n_i * n_j
    if solver == "cholesky":
        n_a = p * p if full_triangle else p * (p + 1) // 2
        n_var = n_f * (p * d + n_a + 1)
        return 4 * 8 * n_var**2
    if solver == "convex":
        if backend in ("auto", "newton"):
            m = p * (p + 1) // 2 + p * d
            return 8 * (4 * n_pairs * m * m + 2 * n_pairs * p**3 * d + 3 * (n_i * m) * (n_j * m)
                        + 2 * (n_j * m) ** 2)
        cone = (2 * p) * (2 * p + 1) // 2
        return 8 * 2 * n_pairs * cone**2
    return 8 * 20 * (n_pairs + n_f) * (p * p + p * d)


def check_mstep_memory(solver, shape, limit=None, **kwargs):
    """Raise ValueError naming the estimated memory if one M-step would need more than ``limit``.

    Parameters
    ----------
    solver : str
    shape : tuple (I, J, p, dx + 1)
    limit : int, optional
        Bytes (default :data:`MAX_MEMORY`).
    **kwargs
        ``backend``, ``full_triangle`` as for :func:`mstep_memory`.
    """
    limit = MAX_MEMORY if limit is None else int(check_positive("max_memory", limit))
    need = mstep_memory(solver, *shape, **kwargs)
    if need > limit:
        n_i, n_j, p, _ = shape
        raise ValueError(
            f"the {solver!r} expert M-step at weight dimension p = {p} with {n_i} x {n_j} experts would "
            f"need about {need / 2**30:.1f} GiB of memory (limit {limit / 2**30:.1f} GiB, option "
            "max_memory); project the weights losslessly to their numerical rank (pca='rank') or use "
            "solver='lbfgs' (analytic gradient, O(p^2) memory per pair)"
        )
    return need


# --------------------------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------------------------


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
    allowed = {
        "convex": {"backend", "eps", "min_precision", "regauge", "verbose", "whiten", "tol", "scs_tol",
                   "warm_start"},
        "cholesky": {"whiten", "nlp", "max_iter", "tol", "full_triangle"},
        "lbfgs": {"whiten", "max_iter", "tol", "maxfun", "full_triangle"},
        "lbfgs-fd": {"whiten", "max_iter", "tol", "maxfun", "full_triangle"},
    }[solver] | {"max_memory"}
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

    _check_total_weight(stats)
    check_mstep_memory(solver, stats.shape, opts.get("max_memory"), backend=opts.get("backend", "auto"),
                       full_triangle=bool(opts.get("full_triangle", False)))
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
            whiten = bool(opts.get("whiten", True))
            white = _Whitening(stats, reg) if whiten else None
            s_solve = white.stats(stats) if whiten else stats
            reg_solve = white.reg if whiten else reg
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
                    verbose=opts.get("verbose", False), tol=opts.get("tol", 1e-10),
                    scs_tol=opts.get("scs_tol", 1e-7), fill=start,
                )
            info["details"] = details | {"eps": eps, "whiten": whiten}
            if nat is not None:
                if opts.get("regauge", True):
                    nat = _regauge(nat, start, eps)
                candidate = ExpertParams.from_natural(*(white.backward(nat) if whiten else nat))
        else:
            full = bool(opts.get("full_triangle", False))
            whiten = bool(opts.get("whiten", False))
            white = _Whitening(stats, reg) if whiten else None
            s_solve = white.stats(stats) if whiten else stats
            reg_solve = white.reg if whiten else reg
            start = ExpertParams.from_natural(*white.forward(init_params.to_natural())) if whiten else init_params
            theta0, layout = params_to_cholesky(start, full=full)
            max_iter = opts.get("max_iter", 500 if solver == "cholesky" else 15000)
            tol = opts.get("tol", 1e-8)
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
                offset = l2_before - natural_objective_and_grad(
                    *white.forward(init_params.to_natural()), s_solve, reg=reg_solve, grad=False)[0]
                info["l2_trace"][:] = [v + offset for v in info["l2_trace"]]
            if np.all(np.isfinite(theta)):
                candidate = cholesky_to_params(theta, layout)
                if whiten:
                    candidate = ExpertParams.from_natural(*white.backward(candidate.to_natural()))
    except ValueError as exc:  # options were checked above: this is an invalid solver result
        status = f"solver returned invalid parameters: {exc}"
        candidate = None
    info["time"] = time.perf_counter() - t0
    info["status"] = status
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
