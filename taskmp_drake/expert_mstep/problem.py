"""The expert M-step's problem: parameters, sufficient statistics and the regularised l2.

:class:`ExpertParams` (the two expert sets), :class:`ExpertStats` (per-pair weighted sums, all the
data the M-step needs), the E-step's pair log-likelihood and the objective with its gradient in
natural parameters, which every solver of the package maximises.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from taskmp_drake._checks import as_float_array, check_positive

_LOG2PI = np.log(2.0 * np.pi)
#: relative asymmetry a covariance may have (round-off) before it is refused
_SYMMETRY_RTOL = 1e-8
#: pairs with weight at most this fraction of the largest (at least 1) count as inactive
_ACTIVE_RTOL = 1e-12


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
            if np.max(np.abs(c - np.swapaxes(c, -1, -2))) > _SYMMETRY_RTOL * scale:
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

    n_experts1 = property(lambda self: self.betas1.shape[0], doc="I, the number of factor-1 experts.")
    n_experts2 = property(lambda self: self.betas2.shape[0], doc="J, the number of factor-2 experts.")
    n_weights = property(lambda self: self.betas1.shape[1], doc="p, the weight dimension.")
    n_task_b = property(lambda self: self.betas1.shape[2], doc="dx + 1, the task dimension with bias.")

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
    """log N(w_n | mu_ij(x_n), Sigma_ij) of every point under every pair (for the E-step), (n, I, J).

    ``params`` is an :class:`ExpertParams`, ``X`` the main task (n, dx), ``W`` the weights (n, p).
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

def _reg_matrix(reg, p):
    """Regulariser as a (p, p) matrix (scalar reg -> reg * I)."""
    reg = np.asarray(reg, dtype=float)
    return reg * np.eye(p) if reg.ndim == 0 else reg


def _active_mask(stats, tol=_ACTIVE_RTOL):
    """(I, J) bool: pairs whose weight is not negligible (relative to the largest, at least 1)."""
    return stats.n > tol * max(1.0, float(stats.n.max()))


def _active_pairs(stats, tol=_ACTIVE_RTOL):
    return [(i, j) for i, j in zip(*np.nonzero(_active_mask(stats, tol)))]

