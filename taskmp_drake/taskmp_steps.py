"""TaskMP's EM as pure functions of arrays, and the exact changes of variables it runs in.

The closed-form penalised M-step (Eq. 27-29 with the priors of :class:`~taskmp_drake.taskmp.TaskMP`)
and its E-step (Eq. 25, the tracked objective and the thesis's Eq. 26); the k-means start on the
joint data; the affine standardisation (``standardize``) and the span projection (``low_rank``)
with their exact inverses. ``docs/design.md`` ("TaskMP: the estimator") explains the objective.
"""

import numpy as np
from scipy.linalg import qr

from taskmp_drake._checks import LOG_2PI
from taskmp_drake.gaussian import (
    expert_log_density,
    factored_parameters,
    gate_log_terms,
    logsumexp,
    standardize_columns,
    weighted_scatter,
)

__all__ = ["low_rank_tolerance"]


def _joint_init_data(X, W):
    """The points k-means clusters for ``init_params="kmeans"``: standardised [x, w].

    x column-wise to unit variance; w centred and divided by one scalar so that its mean variance
    per dimension *of its span* is one: ``tr Cov(W) / p`` with p the numerical rank of W (numpy's
    ``matrix_rank`` rule). Measured per span dimension, the result is the same whether W is given
    in the full weight space or in span coordinates (the ``low_rank`` projection), so a projected
    fit starts -- and stays -- where the full one does; measured per weight dimension, the dw - p
    empty directions would count as if they carried variance.
    """
    Wc = W - W.mean(axis=0)
    total = float(np.sum(Wc**2)) / W.shape[0]
    if total <= 0:
        return standardize_columns(X)
    p = max(1, int(np.linalg.matrix_rank(Wc)))
    return np.hstack([standardize_columns(X), Wc / np.sqrt(total / p)])


class _Scaling:
    """Affine standardisation of (X, W) for ``TaskMP(standardize=True)`` and its exact inverse.

    x' = (x - mx) / sx per column, w' = (w - mw) / s with one scalar s = sqrt(tr Cov(W) / dw).
    A model fitted on (x', w') maps back to the original units exactly: gate means
    mu = sx * mu' + mx, gate covariances D G' D (D = diag sx), expert slopes s * B' / sx, bias
    s * (b' - B' mx / sx) + mw, expert covariances s^2 Sigma'. Densities of the mapped-back
    model differ from the standardised ones by the constant log-Jacobian.
    """

    def __init__(self, x_mean, x_scale, w_mean, w_scale):
        self.x_mean, self.x_scale, self.w_mean, self.w_scale = x_mean, x_scale, w_mean, w_scale

    @classmethod
    def of(cls, X, W):
        x_scale = X.std(axis=0)
        x_scale[x_scale <= 0] = 1.0  # a constant column stays as it is
        w_scale = float(np.sqrt(np.mean(W.var(axis=0))))
        return cls(X.mean(axis=0), x_scale, W.mean(axis=0), w_scale if w_scale > 0 else 1.0)

    @classmethod
    def centring(cls, X, W):
        """Translation only (unit scales, log-Jacobian 0)."""
        return cls(X.mean(axis=0), np.ones(X.shape[1]), W.mean(axis=0), 1.0)

    def forward(self, X, W):
        return (X - self.x_mean) / self.x_scale, (W - self.w_mean) / self.w_scale

    @property
    def log_jacobian(self):
        """log |d(x', w') / d(x, w)| per sample: add it to standardised log-densities."""
        return -float(np.sum(np.log(self.x_scale))) - self.w_mean.size * np.log(self.w_scale)

    def backward(self, params):
        sx, s = self.x_scale, self.w_scale
        slopes = params["betas"][:, :, :-1]  # (K, dw, dx)
        bias = params["betas"][:, :, -1]  # (K, dw)
        betas = np.concatenate(
            [
                s * slopes / sx,
                (s * (bias - slopes @ (self.x_mean / sx)) + self.w_mean)[:, :, None],
            ],
            axis=2,
        )
        gate_covs = params["gate_covs"] * sx[None, :, None] * sx[None, None, :]
        return factored_parameters(params["weights"], params["gate_means"] * sx + self.x_mean,
                                   gate_covs, betas, s**2 * params["expert_covs"])


def low_rank_tolerance(low_rank: bool | float):
    """The relative singular-value tolerance of a ``low_rank`` option (None: no projection).

    Parameters
    ----------
    low_rank : bool or float
        True: numpy's ``matrix_rank`` rule (returned as the string "auto", resolved per data set
        to ``max(n, d) * eps``); False: None; a float in (0, 1): itself.

    Returns
    -------
    tol : None, "auto" or float
    """
    if isinstance(low_rank, (bool, np.bool_)):
        return "auto" if low_rank else None
    if isinstance(low_rank, (float, np.floating)) and 0.0 < float(low_rank) < 1.0:
        return float(low_rank)
    raise ValueError(f"low_rank must be a bool or a float in (0, 1), got {low_rank!r}")


class _Projection:
    """Exact reduction of TaskMP's EM to the span of the weight vectors (the ``low_rank`` option).

    W = Z V^T with V (dw, p) orthonormal (the leading right singular vectors of W). A model fitted
    on Z maps back by beta = V beta_Z, Sigma = V Sigma_Z V^T + r (I - V V^T); each of the dw - p
    null directions adds log N(0 | 0, r) - 1/2 (its jitter term) to every component's
    log-density, so the per-sample objective of the full problem is the reduced one plus
    -(dw - p)/2 (log(2 pi r) + 1), and the thesis's Q plus -(dw - p)/2 log(2 pi r).
    """

    def __init__(self, V):
        self.V = V

    @property
    def rank(self):
        return int(self.V.shape[1])

    @classmethod
    def of(cls, W, rtol, reg):
        """The projection for W (n, dw), or None when it would not be exact or not help."""
        if rtol is None or reg <= 0:
            return None
        n, dw = W.shape
        # W = Q R first (the triangular R has W's singular values and right singular vectors):
        # for n > dw this is cheaper than the SVD of W itself
        R = qr(W, mode="r", check_finite=False)[0][: min(n, dw)] if n > dw else W
        _, s, Vt = np.linalg.svd(R, full_matrices=False)
        if s.size == 0 or s[0] == 0:
            return None
        tol = s[0] * (max(n, dw) * np.finfo(float).eps if rtol == "auto" else rtol)
        p = max(1, int(np.sum(s > tol)))
        if p >= dw:
            return None
        return cls(np.ascontiguousarray(Vt[:p].T))

    def forward(self, W):
        return W @ self.V

    def backward(self, params, reg):
        V = self.V
        dw, p = V.shape
        betas = V[None] @ params["betas"]  # (K, dw, dx+1)
        null = reg * (np.eye(dw) - V @ V.T)
        expert_covs = V[None] @ params["expert_covs"] @ V.T[None] + null[None]
        expert_covs = 0.5 * (expert_covs + np.swapaxes(expert_covs, 1, 2))
        # (the factors are recomputed once, by _Scaling.backward, from the final covariances)
        out = dict(params, betas=betas, expert_covs=expert_covs, expert_chol=None, expert_prec=None)
        n_null = dw - p
        q_shift = -0.5 * n_null * (LOG_2PI + np.log(reg))
        return out, q_shift - 0.5 * n_null, q_shift


def _check_fitted_parameters(params):
    """Refuse parameters that are not finite (e.g. data whose scale overflows float64)."""
    for key in ("weights", "gate_means", "gate_covs", "betas", "expert_covs"):
        if not np.all(np.isfinite(params[key])):
            raise ValueError(
                f"the fitted {key} are not finite: the data's scale overflows float64 in the "
                "model's units; rescale X and y (standardize=True does not help when the "
                "original-unit covariances themselves overflow)"
            )


# --------------------------------------------------------------------------------------------
# EM steps (module level: pure functions of arrays)
# --------------------------------------------------------------------------------------------
def _m_step_arrays(Xb, W, resp, reg, ridge):
    """Closed-form penalised M-step (Eq. 27-29 with the priors of :class:`TaskMP`).

    Parameters
    ----------
    Xb : ndarray, shape (n, dx + 1)
    W : ndarray, shape (n, dw)
    resp : ndarray, shape (n, K)
    reg : float
        reg_covar, added to every covariance's diagonal.
    ridge : float
        A of Eq. 28.

    Returns
    -------
    params : dict of ndarray
        weights (K,), gate_means (K, dx), gate_covs/gate_chol (K, dx, dx),
        betas (K, dw, dx+1), expert_covs/expert_chol (K, dw, dw).
    """
    n, dxb = Xb.shape
    dx = dxb - 1
    dw = W.shape[1]
    K = resp.shape[1]
    X = Xb[:, :dx]
    # gate (Eq. 27): (K, dx) weighted means, (K, dx, dx) weighted scatter
    Nk, gate_means, diff, rdiff, Sx = weighted_scatter(X, resp)
    weights = Nk / Nk.sum()
    gate_covs = Sx / Nk[:, None, None] + reg * np.eye(dx)

    # experts (Eq. 28) in centred form: with the bias unpenalised, the ridge solution is
    # slopes B_k = (S_xw,k)^T (S_x,k + A I)^-1 on the component-centred data and bias
    # b_k = wbar_k - B_k xbar_k -- the same minimiser as the [x, 1] normal equations, without
    # their conditioning loss when |x| is far from 0 (cancellation between slope and bias terms).
    wbar = (resp.T @ W) / Nk[:, None]  # (K, dw)
    Sxw = rdiff.transpose(0, 2, 1) @ W  # (K, dx, dw); sum_n gamma_nk d_kn = 0, so W needs no centring
    # Jacobi scaling d_i = sqrt(S_ii + A) makes the solve scale-free (exactly equivalent system)
    d = np.sqrt(np.diagonal(Sx, axis1=1, axis2=2) + ridge)  # (K, dx)
    d = np.where(d > 0, d, 1.0)
    A = Sx / (d[:, :, None] * d[:, None, :]) + ridge * np.eye(dx) / (d[:, :, None] * d[:, None, :])
    slopes_t = _ridge_solve(A, Sxw / d[:, :, None], n) / d[:, :, None]  # (K, dx, dw) = B_k^T
    bias = wbar - np.einsum("kid,ki->kd", slopes_t, gate_means)  # (K, dw) = wbar_k - B_k xbar_k
    betas = np.concatenate([slopes_t.transpose(0, 2, 1), bias[:, :, None]], axis=2)  # (K, dw, dx+1)

    # experts (Eq. 29): one residual scatter per component (SYRK into a reused buffer);
    # batching would hold the (K, n, dw) residuals at once. Residuals in centred form,
    # r_nk = (w_n - wbar_k) - B_k (x_n - xbar_k). The last dx rows of the buffer hold
    # sqrt(A) B_k^T, so that one SYRK gives sum_n gamma_nk r_nk r_nk^T + A B_k B_k^T.
    expert_covs = np.empty((K, dw, dw))
    sqrt_resp = np.sqrt(resp)
    buf = np.empty((n + dx, dw))
    top = buf[:n]
    sqrt_ridge = np.sqrt(ridge)
    # [x_n - xbar_k, 1] @ [B_k^T; wbar_k] = wbar_k + B_k (x_n - xbar_k) in one product
    diff1 = np.concatenate([diff, np.ones((K, n, 1))], axis=2)  # (K, n, dx+1)
    maps = np.concatenate([slopes_t, wbar[:, None, :]], axis=1)  # (K, dx+1, dw)
    for k in range(K):
        np.matmul(diff1[k], maps[k], out=top)
        np.subtract(W, top, out=top)
        np.multiply(top, sqrt_resp[:, k : k + 1], out=top)  # sqrt(gamma_nk) r_nk
        np.multiply(slopes_t[k], sqrt_ridge, out=buf[n:])
        np.matmul(buf.T, buf, out=expert_covs[k])
    expert_covs /= Nk[:, None, None]
    expert_covs[:, np.arange(dw), np.arange(dw)] += reg
    return factored_parameters(weights, gate_means, gate_covs, betas, expert_covs)


def _ridge_solve(A, B, n):
    """Solve the Jacobi-scaled ridge systems A_k X_k = B_k of Eq. 28, also where A_k is singular.

    A component whose task variables are collinear to round-off (e.g. one on two distinct
    points with |x| ~ 1e5, where a ridge of 1e-6 is below the round-off of S_x) has a
    numerically singular A_k. Along its null directions B_k is zero in exact arithmetic (the
    centred points have no extent there), so the exact ridge solution has no component there:
    the pseudo-inverse with the cutoff max(n, dx) * eps * largest eigenvalue (the round-off of a
    scatter matrix summed over n points, as ``numpy.linalg.lstsq``'s default) gives it. Components with a
    well-conditioned A_k keep the LU solve (bit-identical results); a zero A_k (every point of
    the component on one point) gives zero slopes.

    Parameters
    ----------
    A : ndarray, shape (K, dx, dx)
        Symmetric positive semi-definite (unit diagonal up to the ridge).
    B : ndarray, shape (K, dx, dw)
    n : int
        Number of points the scatter matrices sum over.

    Returns
    -------
    X : ndarray, shape (K, dx, dw)
    """
    dx = A.shape[1]
    lam, U = np.linalg.eigh(A)
    cutoff = max(n, dx) * np.finfo(float).eps * np.maximum(lam[:, -1:], 0.0)
    rank_deficient = np.any(lam <= cutoff, axis=1)
    X = np.empty(B.shape)
    ok = ~rank_deficient
    if np.any(ok):
        X[ok] = np.linalg.solve(A[ok], B[ok])
    if np.any(rank_deficient):
        keep = lam[rank_deficient] > cutoff[rank_deficient]
        inv = np.where(keep, 1.0 / np.where(keep, lam[rank_deficient], 1.0), 0.0)
        Ur = U[rank_deficient]
        X[rank_deficient] = Ur @ (inv[:, :, None] * (Ur.transpose(0, 2, 1) @ B[rank_deficient]))
    return X


def _e_step_arrays(Xb, W, params, reg, ridge):
    """E-step (Eq. 25) in log space, plus the tracked objective and the thesis's Eq. 26.

    Parameters
    ----------
    Xb : ndarray, shape (n, dx + 1)
    W : ndarray, shape (n, dw)
    params : dict
        As returned by :func:`_m_step_arrays`.
    reg, ridge : float
        reg_covar and A.

    Returns
    -------
    objective : float
        Per-sample regularised joint log-likelihood (see :class:`TaskMP` Notes).
    q : float
        Eq. 26 per sample.
    resp : ndarray, shape (n, K)
    """
    n, dxb = Xb.shape
    dx = dxb - 1
    # (n, K): log pi_k + log N(x_n | k); (K,) tr(G_k^-1)
    log_gate_joint, tr = gate_log_terms(Xb[:, :dx], params["weights"], params["gate_means"],
                                        params["gate_prec"])
    log_exp = expert_log_density(Xb, W, params["betas"], params["expert_prec"])  # (n, K)
    tr = tr + np.sum(params["expert_prec"] ** 2, axis=(1, 2))  # + tr(Sigma_k^-1)
    # regularised factors pi_k Ñ(x|k) Ñ(w|k): the jitter term -(r/2) tr(S^-1) per component
    log_joint = log_gate_joint + log_exp - 0.5 * reg * tr[None, :]
    log_norm = logsumexp(log_joint, axis=1)  # (n,)
    resp = np.exp(log_joint - log_norm[:, None])
    # ridge prior: -(A/2) sum_k ||L_k^-1 beta_k D^(1/2)||_F^2 ; (K, dw, dx) = L_k^-1 beta_k D^(1/2)
    lb = params["expert_prec"] @ params["betas"][:, :, :dx]
    objective = (log_norm.sum() - 0.5 * ridge * np.sum(lb**2)) / n

    # thesis Eq. 26 with the plain Eq. 25 responsibilities, for comparison only
    log_cond_gate = log_gate_joint - logsumexp(log_gate_joint, axis=1, keepdims=True)
    log_plain = log_cond_gate + log_exp
    gamma = np.exp(log_plain - logsumexp(log_plain, axis=1, keepdims=True))
    q = float(np.sum(gamma * log_plain)) / n
    return float(objective), q, resp
