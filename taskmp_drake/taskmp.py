"""TaskMP: a mixture of linear Gaussian experts with a Gaussian gating network, trained by EM.

Thesis Sec. 3.1-3.2 (Eq. 23-29) and the prediction rule of Sec. 3.5 (Eq. 30-32)::

    p(w | x) = sum_k p(k | x) N(w | beta_k x_b, Sigma_k)            (Eq. 23)
    p(k | x) = pi_k N(x | mu_k, G_k) / sum_j pi_j N(x | mu_j, G_j)    (Eq. 24)

with ``x_b = [x, 1]`` (bias LAST), so ``beta_k`` has shape (dim_w, dim_x + 1).

The model behind the EM of Eq. 25-29 is the *joint* generative model
``p(x, w) = sum_k pi_k N(x | mu_k, G_k) N(w | beta_k x_b, Sigma_k)``; p(w|x) of Eq. 23 is its
conditional. Eq. 25's responsibilities are exactly this joint model's posteriors, and the M-step of
Eq. 27-29 maximises its expected complete-data log-likelihood, so EM never decreases the joint
log-likelihood -- see the Notes of :class:`TaskMP` for the precise regularised objective that is
tracked, and why the thesis's Eq. 26 is not it.

Module-level helpers (``add_bias``, ``factorize``, ``gaussian_log_density``, ``logsumexp``, and
the Gaussian M/E-step pieces ``weighted_scatter``, ``gate_log_terms``, ``kmeans_responsibilities``)
are public so that the product-of-TaskMPs code and the gates can reuse them.
"""

import json
import os
import warnings
import zipfile
import zlib

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import blas, lapack, qr
from sklearn.base import BaseEstimator
from sklearn.cluster import KMeans
from sklearn.exceptions import ConvergenceWarning
from sklearn.utils.validation import check_array, check_is_fitted, validate_data

from taskmp_drake._checks import (
    LOG_2PI,
    check_int,
    check_positive,
    check_random_state,
    check_same_length,
    check_scale,
    cholesky,
    reject_complex,
)
from taskmp_drake.em import EMMixture
from taskmp_drake.fileio import atomic_open, content_digest
from taskmp_drake.promp import ProMP

__all__ = [
    "TaskMP",
    "GaussianGatedMixture",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "INIT_PARAMS",
    "LOG_2PI",
    "add_bias",
    "factorize",
    "expert_log_density",
    "factored_parameters",
    "gate_log_terms",
    "gaussian_log_density",
    "gaussian_log_density_relative",
    "gate_log_relative",
    "kmeans_responsibilities",
    "standardize_columns",
    "weighted_scatter",
    "logsumexp",
    "low_rank_tolerance",
]

FORMAT_NAME = "taskmp_drake.TaskMP"
FORMAT_VERSION = 1

#: initialisations of :class:`TaskMP` (besides ``warm_start``)
INIT_PARAMS = ("kmeans", "kmeans_x", "random")

# optional: the span structure of a projected fit (``weight_basis_``), see TaskMP.low_rank
_SPAN_KEYS = ("weight_basis_", "weight_offset_")

_ARRAY_KEYS = (
    "weights_",
    "gate_means_",
    "gate_covariances_",
    "betas_",
    "expert_covariances_",
    "log_likelihood_history_",
    "q_history_",
)


# --------------------------------------------------------------------------------------------
# small numerical helpers (module level so the product-of-TaskMPs code can reuse them)
# --------------------------------------------------------------------------------------------
def logsumexp(a: ArrayLike, axis: int | None = 1, keepdims: bool = False) -> np.ndarray:
    """log sum exp along ``axis``, stable (max shift); rows of all -inf give -inf.

    A lean numpy version: scipy.special.logsumexp's array-API dispatch costs about as much as a
    small EM iteration (``benchmarks/bench_taskmp.py`` times the iterations).

    Parameters
    ----------
    a : ndarray
    axis : int
    keepdims : bool

    Returns
    -------
    out : ndarray
    """
    m = np.max(a, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(a - m), axis=axis, keepdims=True)) + m
    return out if keepdims else np.squeeze(out, axis=axis)


def add_bias(X: ArrayLike) -> np.ndarray:
    """Return ``x_b = [x, 1]`` for every row.

    Parameters
    ----------
    X : ndarray, shape (n, dx)

    Returns
    -------
    Xb : ndarray, shape (n, dx + 1)
        Bias column last.
    """
    return np.hstack([X, np.ones((X.shape[0], 1))])


def factorize(name: str, covs: ArrayLike) -> tuple:
    """Cholesky factors and their inverses (the precision Cholesky factors) of a stack.

    Mahalanobis distances are computed as ||L^-1 r||^2 with the triangular inverse (LAPACK
    dtrtri, d^3/3 flops) applied by a triangular multiply. This is a deliberate exception to
    "solve, never invert": a triangular solve per component was several times slower than
    dtrtri plus the multiply (RESULTS.md, "TaskMP design measurements"), and the inverse is
    also what the log-prior's tr(Sigma^-1) needs. The inverse of a Cholesky factor is as accurate as a triangular solve
    with it (both are backward stable; scikit-learn's GaussianMixture does the same).

    Parameters
    ----------
    name : str
        Used in the error message if a covariance is not positive definite.
    covs : ndarray, shape (K, d, d)

    Returns
    -------
    chol : ndarray, shape (K, d, d)
        Lower L_k with Sigma_k = L_k L_k^T.
    prec_chol : ndarray, shape (K, d, d)
        Lower L_k^-1, so Sigma_k^-1 = L_k^-T L_k^-1.
    """
    chol = cholesky(name, covs)
    prec = chol.copy()
    for k in range(chol.shape[0]):
        # prec[k].T is the upper factor L^T as a Fortran-ordered view (no copy for LAPACK),
        # inverted in place: (L^T)^-1 transposed is L^-1, lower with a zero upper triangle
        inv_upper, info = lapack.dtrtri(prec[k].T, lower=0, overwrite_c=1)
        if not np.shares_memory(inv_upper, prec):  # (a LAPACK wrapper that copied)
            prec[k] = inv_upper.T
        if info != 0:
            raise ValueError(f"{name} {k} is singular (LAPACK dtrtri info={info})")
    return chol, prec


def gaussian_log_density(X: ArrayLike, means: ArrayLike, prec_chol: ArrayLike) -> np.ndarray:
    """log N(x_n | mu_k, Sigma_k) for all n and k, given the precision Cholesky factors.

    Parameters
    ----------
    X : ndarray, shape (n, d)
    means : ndarray, shape (K, d)
    prec_chol : ndarray, shape (K, d, d)
        L_k^-1 as returned by :func:`factorize`.

    Returns
    -------
    log_dens : ndarray, shape (n, K)
    """
    d = X.shape[1]
    # (K, n, d) = (x_n - mu_k) L_k^-T   (batched GEMM)
    z = (X[None, :, :] - means[:, None, :]) @ prec_chol.transpose(0, 2, 1)
    maha = np.einsum("knd,knd->nk", z, z)
    # (K,): log |Sigma_k| = -2 sum log diag L_k^-1
    logdet = -2.0 * np.log(np.diagonal(prec_chol, axis1=1, axis2=2)).sum(axis=1)
    return -0.5 * (maha + logdet[None, :] + d * LOG_2PI)


def gaussian_log_density_relative(X, means, prec_chol):
    """log N(x_n | mu_k, Sigma_k) up to a constant per row, finite where the densities underflow.

    For posteriors over k (gates, ``argmax``): far from every component the Mahalanobis
    distances overflow (|z| > 1e154), :func:`gaussian_log_density` gives -inf for every k and a
    normalisation would give NaN. Those rows are recomputed on the standardised scale: with
    s_n = max_k |z_kn|_inf and m_kn = |z_kn / s_n|^2, row n is
    -0.5 (s_n^2 (m_kn - min_k m_kn) + log|Sigma_k| + d log 2 pi), the exact density shifted by
    0.5 s_n^2 min_k m_kn (so the nearest component in Mahalanobis terms keeps a finite value and
    the others their exact difference, which may be -inf). Other rows are exactly
    :func:`gaussian_log_density`'s.

    Raises
    ------
    ValueError
        If x - mu itself overflows (|x| near the float64 limit): no posterior can be computed.
    """
    out = gaussian_log_density(X, means, prec_chol)
    bad = ~np.all(np.isfinite(out), axis=1) & np.all(np.isfinite(X), axis=1)
    if not np.any(bad):
        return out
    d = X.shape[1]
    with np.errstate(over="ignore", invalid="ignore"):
        z = (X[bad][None, :, :] - means[:, None, :]) @ prec_chol.transpose(0, 2, 1)  # (K, b, d)
    if not np.all(np.isfinite(z)):
        raise ValueError(
            f"{int(np.sum(~np.all(np.isfinite(z), axis=(0, 2))))} point(s) of X are too far from "
            f"the model (|x - mean| / scale overflows float64, |x| up to "
            f"{np.max(np.abs(X[bad])):.3g}); no probability can be computed there")
    scale = np.max(np.abs(z), axis=(0, 2))  # (b,), > 0: these rows overflowed
    zs = z / scale[None, :, None]
    m = np.einsum("kbd,kbd->bk", zs, zs)
    gap = m - m.min(axis=1, keepdims=True)
    with np.errstate(over="ignore", invalid="ignore"):
        rel = (gap * scale[:, None]) * scale[:, None]
    rel = np.where(gap == 0, 0.0, rel)
    logdet = -2.0 * np.log(np.diagonal(prec_chol, axis1=1, axis2=2)).sum(axis=1)
    out[bad] = -0.5 * (rel + logdet[None, :] + d * LOG_2PI)
    return out


def gate_log_relative(X, weights, means, prec_chol):
    """log pi_k + log N(x_n | mu_k, G_k) up to a constant per row (for posteriors over k; see
    :func:`gaussian_log_density_relative`). Zero weights give -inf."""
    with np.errstate(divide="ignore"):
        log_w = np.log(weights)
    return log_w[None, :] + gaussian_log_density_relative(X, means, prec_chol)


def expert_log_density(Xb, W, betas, prec_chol):
    """log N(w_n | beta_k x_bn, Sigma_k) for all n and k.

    One residual and one triangular multiply per component: a fully batched version would hold
    the (K, n, dw) residual array at once for no speed gain.

    Parameters
    ----------
    Xb : ndarray, shape (n, dx + 1)
    W : ndarray, shape (n, dw)
    betas : ndarray, shape (K, dw, dx + 1)
    prec_chol : ndarray, shape (K, dw, dw)
        L_k^-1 as returned by :func:`factorize`.

    Returns
    -------
    log_dens : ndarray, shape (n, K)
    """
    n, dw = W.shape
    K = betas.shape[0]
    maha = np.empty((K, n))
    resid = np.empty((n, dw))
    for k in range(K):  # reused buffers: no (n, dw) allocation per component
        np.matmul(Xb, betas[k].T, out=resid)
        np.subtract(W, resid, out=resid)  # r_nk = w_n - beta_k x_bn
        # L_k^-1 r^T in place by a triangular multiply (half a GEMM's flops): resid.T is the
        # Fortran view BLAS wants, prec_chol[k].T the upper factor (L^-1)^T, applied transposed
        zt = blas.dtrmm(1.0, prec_chol[k].T, resid.T, side=0, lower=0, trans_a=1, overwrite_b=1)
        if not np.shares_memory(zt, resid):  # (an unusual BLAS build copied instead)
            resid[...] = zt.T
        np.einsum("nd,nd->n", resid, resid, out=maha[k])  # one pass: square and sum
    logdet = -2.0 * np.log(np.diagonal(prec_chol, axis1=1, axis2=2)).sum(axis=1)
    return -0.5 * (maha.T + logdet[None, :] + dw * LOG_2PI)


def weighted_scatter(X: ArrayLike, resp: ArrayLike) -> tuple:
    """Weighted counts, means, centred points and scatter matrices of every column of ``resp``.

    The closed-form Gaussian M-step shared by the gates of :class:`TaskMP` (Eq. 27) and
    ``gates.GaussianGate`` (Eq. 45-46). A column with N_k = 0 (a dead component) gets a zero
    scatter and the unweighted mean 0 (finite placeholders).

    Parameters
    ----------
    X : ndarray, shape (n, d)
    resp : ndarray, shape (n, K)

    Returns
    -------
    Nk : ndarray, shape (K,)
        sum_n gamma_nk.
    means : ndarray, shape (K, d)
        sum_n gamma_nk x_n / N_k.
    diff : ndarray, shape (K, n, d)
        x_n - mean_k.
    rdiff : ndarray, shape (K, n, d)
        gamma_nk (x_n - mean_k).
    scatter : ndarray, shape (K, d, d)
        sum_n gamma_nk (x_n - mean_k)(x_n - mean_k)^T.
    """
    Nk = resp.sum(axis=0)
    safe = np.where(Nk > 0, Nk, 1.0)
    means = (resp.T @ X) / safe[:, None]
    diff = X[None, :, :] - means[:, None, :]
    rdiff = diff * resp.T[:, :, None]
    # batched GEMM (faster than einsum here: benchmarks/bench_taskmp.py times the iterations)
    return Nk, means, diff, rdiff, rdiff.transpose(0, 2, 1) @ diff


def gate_log_terms(X: ArrayLike, weights: ArrayLike, means: ArrayLike, prec_chol: ArrayLike) -> tuple:
    """log pi_k + log N(x_n | mu_k, G_k) and tr(G_k^-1), the gate's part of a regularised E-step.

    The tracked objectives of :class:`TaskMP` and ``gates.GaussianGate`` use the jittered
    density log Ñ = log N - (reg_covar / 2) tr(G^-1); both terms come from the precision
    Cholesky factors (tr G^-1 = ||L^-1||_F^2). Zero weights give -inf (dead components).

    Parameters
    ----------
    X : ndarray, shape (n, d)
    weights : ndarray, shape (K,)
    means : ndarray, shape (K, d)
    prec_chol : ndarray, shape (K, d, d)

    Returns
    -------
    log_gate_joint : ndarray, shape (n, K)
    trace : ndarray, shape (K,)
    """
    with np.errstate(divide="ignore"):
        log_w = np.log(weights)
    return (log_w[None, :] + gaussian_log_density(X, means, prec_chol),
            np.sum(prec_chol**2, axis=(1, 2)))


def factored_parameters(weights: ArrayLike, gate_means, gate_covs, betas: ArrayLike, expert_covs) -> dict:
    """TaskMP's parameter dict with the Cholesky factors of both covariance stacks.

    Returns
    -------
    params : dict of ndarray
        weights, gate_means, gate_covs, gate_chol, gate_prec, betas, expert_covs, expert_chol,
        expert_prec (``*_chol`` lower L, ``*_prec`` lower L^-1, see :func:`factorize`).
    """
    gate_chol, gate_prec = factorize("gate covariance", gate_covs)
    expert_chol, expert_prec = factorize("expert covariance", expert_covs)
    return dict(weights=weights, gate_means=gate_means, gate_covs=gate_covs, gate_chol=gate_chol,
                gate_prec=gate_prec, betas=betas, expert_covs=expert_covs, expert_chol=expert_chol,
                expert_prec=expert_prec)


def kmeans_responsibilities(Z: ArrayLike, n_components: int, seed: int) -> np.ndarray:
    """Hard responsibilities (n, K) from one scikit-learn k-means run on the rows of Z.

    Parameters
    ----------
    Z : ndarray, shape (n, d)
        Already scaled as the caller wants distances measured.
    n_components : int
    seed : int

    Returns
    -------
    resp : ndarray, shape (n, K)
        One-hot rows; a column may be all zero if k-means leaves a cluster empty (duplicates).
    """
    with warnings.catch_warnings():
        # "Number of distinct clusters found smaller than n_clusters": the empty clusters are
        # dropped by the EM loop, which reports it in its own warning.
        warnings.simplefilter("ignore", ConvergenceWarning)
        labels = KMeans(n_clusters=n_components, n_init=1, random_state=seed).fit_predict(Z)
    resp = np.zeros((Z.shape[0], n_components))
    resp[np.arange(Z.shape[0]), labels] = 1.0
    return resp


def standardize_columns(X: ArrayLike):
    """Every column of X to zero mean and unit variance (constant columns only centred)."""
    scale = X.std(axis=0)
    scale[scale == 0] = 1.0
    return (X - X.mean(axis=0)) / scale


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


class GaussianGatedMixture:
    """Gaussian gating p(k|x) ∝ pi_k N(x | mu_k, G_k) shared by the mixture models (Eq. 24, 50).

    A subclass sets ``weights_`` (K,), ``gate_means_`` (K, dx), ``_gate_prec`` (K, dx, dx) (the
    lower inverse Cholesky factors of :func:`factorize`), implements ``_check_X`` and
    ``log_likelihood(X, W)``; a component with weight 0 is absent (log-gate -inf).
    """

    def _log_gate_joint(self, X):
        # (n, K): log pi_k + log N(x_n | mu_k, G_k); zero-weight components -inf
        return gate_log_terms(X, self.weights_, self.gate_means_, self._gate_prec)[0]

    def _log_gate_relative(self, X):
        # (n, K): _log_gate_joint up to a constant per row, finite far from the data (posteriors)
        return gate_log_relative(X, self.weights_, self.gate_means_, self._gate_prec)

    def log_gating_proba(self, X):
        """log p(k|x), normalised in log space.

        Parameters
        ----------
        X : array_like, shape (n, dx)

        Returns
        -------
        log_gate : ndarray, shape (n, K)
        """
        X = self._check_X(X)
        lj = self._log_gate_relative(X)
        return lj - logsumexp(lj, axis=1, keepdims=True)

    def gating_proba(self, X: ArrayLike) -> np.ndarray:
        """p(k|x); rows sum to one.

        Parameters
        ----------
        X : array_like, shape (n, dx)

        Returns
        -------
        gate : ndarray, shape (n, K)
        """
        return np.exp(self.log_gating_proba(X))

    def score(self, X: ArrayLike, y: ArrayLike) -> float:
        """Mean per-sample log p(y|x), y the weights (as ``GaussianMixture.score`` is for its density).

        Parameters
        ----------
        X : array_like, shape (n, dx)
        y : array_like, shape (n, dw)

        Returns
        -------
        score : float
        """
        return float(np.mean(self.log_likelihood(X, y)))


class TaskMP(GaussianGatedMixture, EMMixture, BaseEstimator):
    r"""Task-dependent ProMP p(w|x): mixture of linear Gaussian experts with Gaussian gating.

    ``p(w|x) = sum_k p(k|x) N(w | beta_k x_b, Sigma_k)`` (Eq. 23) with ``x_b = [x, 1]`` and
    ``p(k|x) ∝ pi_k N(x | mu_k, G_k)`` (Eq. 24), trained by EM (Eq. 25-29).

    Parameters
    ----------
    n_components : int, default 5
        Number of experts K (1 <= K <= n_samples).
    ridge : float >= 0, default 1e-6
        Ridge A of Eq. 28 on the expert slopes. The bias (last column of ``betas_``) is *not*
        penalised, so the fit is equivariant under translations of x and of w (a penalised bias
        would pull every expert's offset towards w = 0). The bias-free normal matrix stays
        positive definite whenever N_k > 0.
    reg_covar : float >= 0, default 1e-6
        Added to the diagonal of every gate and expert covariance in the M-step, as
        scikit-learn's ``reg_covar`` (in the units of the data EM sees: the standardised ones
        with ``standardize=True``, where it is relative to the data's variance); see Notes for
        the objective that makes this exact. 0 is allowed, but then singular data raise a
        ValueError. (Not a Wishart scale: ``ProductOfMixtures`` calls its prior on the pair
        covariances ``wishart_scale``.)
    standardize : bool, default False
        If True, EM runs on standardised data -- every column of X scaled to zero mean and
        unit variance, W centred and divided by one scalar ``sqrt(tr Cov(W) / dw)`` -- so that
        ``reg_covar`` and ``ridge`` are *relative* to the data's scale; the fitted parameters
        are mapped back exactly (an affine change of variables), so every fitted attribute,
        prediction and density is in the original units. Recommended for demonstration data,
        whose scale differs by orders of magnitude between tasks and ranges (RESULTS.md,
        ``benchmarks/task2_gap.py``).
    tol : float >= 0, default 1e-5
        EM stops when the per-sample objective changes by less than ``tol``.
    max_iter : int >= 0, default 200
        EM iterations per initialisation (0: keep the k-means initialisation's M-step).
    n_init : int >= 1, default 1
        Restarts (each its own k-means seed); the one with the highest final objective is kept.
    init_params : {"kmeans", "kmeans_x", "random"}, default "kmeans"
        Initial responsibilities (see Notes, Initialisation). "kmeans": hard k-means labels of
        the standardised joint data [x, w], the space the joint model p(x, w) lives in (x per
        column to unit variance, w by one scalar to unit mean variance per dimension of its
        span); "kmeans_x": hard k-means labels of the standardised X alone; "random": uniform
        draws normalised per row (as scikit-learn's ``"random"``).
    warm_start : bool, default False
        If True and the model is fitted, ``fit`` starts from the current parameters: the first
        M-step uses the fitted model's posteriors p(k | x_n, w_n) on the new data (one run,
        ``n_init`` ignored; ``n_components`` must equal ``n_components_``).
    low_rank : bool or float, default True
        Fit in the span of the (standardised) weight vectors: W = Z V^T with V (dw, p)
        orthonormal, p the numerical rank of W -- singular values above ``s_max * max(n, dw) *
        eps`` for True (numpy's ``matrix_rank`` rule), above ``low_rank * s_max`` for a float in
        (0, 1). EM then runs on Z (n, p) and the parameters are mapped back exactly:
        beta = V beta_Z and Sigma = V Sigma_Z V^T + reg_covar (I - V V^T). This is the full
        model's fit, not an approximation: the model is equivariant under rotations of w, and in
        the rotated coordinates [Z, 0] the null block's M-step gives beta = 0 and covariance
        reg_covar I, which adds the same constant to every component's log-density (so the
        responsibilities, hence every iterate, are those of the full fit; the constant is added
        back to the histories). Used only when reg_covar > 0 and p < dw; ``rank_`` reports p.
    random_state : None, int or RandomState
        Seeds the initialisation of every restart (and nothing else: E- and M-steps are
        deterministic).
    verbose : int, default 0
        1 prints one line per initialisation, 2 one per iteration.

    Attributes
    ----------
    weights_ : ndarray, shape (K,)
        Gate priors pi_k = N_k / N (Eq. 27).
    gate_means_ : ndarray, shape (K, dx)
    gate_covariances_ : ndarray, shape (K, dx, dx)
    betas_ : ndarray, shape (K, dw, dx + 1)
        Expert means are ``betas_[k] @ x_b``, bias last.
    expert_covariances_ : ndarray, shape (K, dw, dw)
    n_components_ : int
        Components left after dropping dead ones (= K unless some lost all responsibility).
    n_features_in_ : int
        dx.
    n_outputs_ : int
        dw (1 for a 1-D y).
    rank_ : int
        Dimension p of the weight space EM ran in (dw unless ``low_rank`` projected).
    weight_basis_ : ndarray, shape (dw, p), or None
        With the projection: the orthonormal V; every expert mean lies in ``weight_offset_`` +
        span(V) and every expert covariance is V S_k V^T + ``null_variance_`` (I - V V^T).
        Products of TaskMPs sharing V work in p dimensions. None without the projection.
    null_variance_ : float or None
    weight_offset_ : ndarray, shape (dw,), or None
        The component of the weights' mean orthogonal to span(V).
    converged_ : bool
    n_iter_ : int
        EM iterations (M-step + E-step) of the kept initialisation.
    lower_bound_ : float
        Final per-sample objective of the kept initialisation (that of the returned parameters).
    log_likelihood_history_ : ndarray, shape (n_iter_ + 1,)
        Per-sample objective after the k-means M-step and after every EM iteration; never
        decreases in exact arithmetic (up to the O(1e-6) effect of dropping a dead component).
        In float64 the guarantee holds to round-off when every covariance's condition number is
        far below 1 / eps, which reg_covar ensures if reg_covar >= 1e-10 times the largest
        variance of the data EM sees (any reg_covar >= 1e-10 with ``standardize=True``). Below
        that -- e.g. x ~ 1e5 unstandardised with reg_covar = 1e-6, a ratio of 1e-16 -- a
        component collapsed on duplicated points has a covariance below the round-off of its
        scatter matrix, and decreases of ~1e-4 nats per sample have been seen.
        With ``standardize=True`` it is the standardised problem's objective plus the constant
        log-Jacobian of the change of variables (so its likelihood part is in original units).
    q_history_ : ndarray, shape (n_iter_ + 1,)
        The thesis's Eq. 26 (per sample) at the same points, for comparison only: it is *not*
        guaranteed to be monotone.

    Notes
    -----
    **Objective (what EM increases).** The E-step (Eq. 25) uses
    ``p(k|x_n) N(w_n|k, x_n) ∝ pi_k N(x_n|k) N(w_n|k, x_n)``, the posterior of the joint model
    ``p(x, w) = sum_k pi_k N(x|mu_k, G_k) N(w|beta_k x_b, Sigma_k)``, and Eq. 27-29 maximise that
    joint model's expected complete-data log-likelihood. With the two regularisers the tracked
    objective is the *regularised joint log-likelihood* per sample::

        L = (1/N) [ sum_n log sum_k pi_k Ñ(x_n | mu_k, G_k) Ñ(w_n | beta_k x_bn, Sigma_k)
                    - (A/2) sum_k tr(Sigma_k^-1 beta_k D beta_k^T) ]

        log Ñ(v | m, S) = log N(v | m, S) - (r/2) tr(S^-1),   r = reg_covar,

    with D = diag(1, ..., 1, 0). ``log Ñ`` is the expected log-density of a point jittered by
    N(0, r I) noise, E_eps[log N(v + eps | m, S)]. The closed-form M-step is then the *exact*
    maximiser of the expected complete-data objective:

    - pi_k = N_k / N, mu_k = weighted mean, G_k = S_x,k / N_k + r I (Eq. 27 + reg_covar);
    - beta_k = W^T R_k X_b (X_b^T R_k X_b + A D)^-1 (Eq. 28). It maximises for *every* Sigma_k
      because the ridge penalty is Sigma_k-scaled (a matrix-normal prior); an isotropic
      A ||beta||^2 penalty would make Eq. 28 only approximate and break monotonicity;
    - Sigma_k = (sum_n gamma_nk r_nk r_nk^T + A beta_k D beta_k^T) / N_k + r I (Eq. 29 +
      reg_covar; the A-term is below A |beta|^2 / N_k, negligible at the default A).

    So ``reg_covar`` means what it means in scikit-learn (added to the diagonal), yet L provably
    never decreases (EM's Jensen argument needs only non-negative component factors, not
    normalised ones) and is bounded above (every covariance ⪰ r I). The E-step's
    responsibilities carry the matching factor exp(-(r/2)(tr G_k^-1 + tr Sigma_k^-1)); it is
    the same for components with equal spectra and vanishes as r -> 0, where L becomes the
    plain joint log-likelihood. Predictions, gates and densities use the plain Gaussians.

    Why not a fixed Wishart prior (Sigma_k = (S_k + c I) / N_k)? Its floor c / N_k shrinks as
    a component grows; on rank-deficient data (W spanning 5 of 30 dimensions) that favours big
    components by (null dims / 2) log(N_j / N_k) nats per point, and components collapsed in
    practice (RESULTS.md). Adding r I after an unregularised M-step (scikit-learn) is not an
    exact maximiser of anything and carries no monotonicity guarantee.

    **Eq. 26 is not that objective.** The thesis's Q = sum_nk gamma_nk (ln p(k|x_n) +
    ln p(w_n|k, x_n)) uses the *conditional* gate p(k|x), while Eq. 27 maximises
    sum gamma ln pi_k N(x|k); so Q can decrease under Eq. 27-29 (it does, slightly, on smooth
    deterministic data). It is kept as :meth:`complete_data_q` and ``q_history_`` for
    comparison, with gamma of Eq. 25.

    **Initialisation.** Hard responsibilities from one scikit-learn ``KMeans`` run per restart
    on the standardised joint data [x, w] (``init_params="kmeans"``): EM fits the joint model,
    and its posteriors depend on w as much as on x. Where the weights are a multi-valued or
    discontinuous function of x (posture branches: the same x reached by different postures),
    clusters compact in x alone (``"kmeans_x"``) mix the branches, and their linear experts
    average postures from different branches; EM does not always separate them afterwards
    (``benchmarks/bench_taskmp.py`` prints both on the Task1 and Task2 demonstrations). The w
    block is scaled per dimension of its *span* (its numerical rank p), not per weight
    dimension, so that the start is the same with and without the ``low_rank`` projection and
    the dw - p empty directions do not count as if they carried variance. ``n_init`` restarts
    draw new k-means seeds and keep the highest training objective.

    **Degenerate cases.**

    - A component whose responsibility N_k drops below 1e-6 points (or an empty k-means cluster,
      e.g. with duplicate points and K near N) is *dropped*, not re-seeded (re-seeding would
      break the monotone objective); the responsibilities are renormalised, ``n_components_``
      reports the final count and a UserWarning says so.
    - Collapsing or singular covariances (rank-deficient, deterministic or duplicate data, one
      point per component): every covariance is ⪰ reg_covar I, so Cholesky succeeds for
      reg_covar > 0. With reg_covar = 0 a singular covariance raises a ValueError that names it.
    - K close to N: allowed (K <= N); a component may hold one point, its gate covariance is
      then reg_covar I and its expert fits that point (covariance ≈ reg_covar I).
    """

    def __init__(
        self,
        n_components: int = 5,
        ridge: float = 1e-6,
        reg_covar: float = 1e-6,
        standardize: bool = False,
        tol: float = 1e-5,
        max_iter: int = 200,
        n_init: int = 1,
        init_params: str = "kmeans",
        warm_start: bool = False,
        low_rank: bool | float = True,
        random_state: int | np.random.RandomState | None = None,
        verbose: int = 0,
    ) -> None:
        self.n_components = n_components
        self.ridge = ridge
        self.reg_covar = reg_covar
        self.standardize = standardize
        self.tol = tol
        self.max_iter = max_iter
        self.n_init = n_init
        self.init_params = init_params
        self.warm_start = warm_start
        self.low_rank = low_rank
        self.random_state = random_state
        self.verbose = verbose

    # ---------------------------------------------------------------------------------------
    # fitting
    # ---------------------------------------------------------------------------------------
    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.required = True
        tags.target_tags.single_output = True
        tags.target_tags.multi_output = True
        return tags

    def _check_params(self, n_samples):
        K = check_int("n_components", self.n_components, minimum=1)
        if K > n_samples:
            raise ValueError(
                f"n_components must be <= n_samples, got n_components={K} with n_samples={n_samples}"
            )
        check_positive("ridge", self.ridge, allow_zero=True)
        check_positive("reg_covar", self.reg_covar, allow_zero=True)
        for name in ("standardize", "warm_start"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise TypeError(f"{name} must be a bool, got {getattr(self, name)!r}")
        if self.init_params not in INIT_PARAMS:
            raise ValueError(f"init_params must be one of {INIT_PARAMS}, got {self.init_params!r}")
        check_positive("tol", self.tol, allow_zero=True)
        check_int("max_iter", self.max_iter, minimum=0)
        check_int("n_init", self.n_init, minimum=1)
        check_int("verbose", self.verbose, minimum=0)
        low_rank_tolerance(self.low_rank)
        return K

    def fit(self, X: ArrayLike, y: ArrayLike) -> "TaskMP":
        """Fit by EM (the shared driver of :mod:`taskmp_drake.em`); keep the best of ``n_init``.

        Parameters
        ----------
        X : array_like, shape (n, dx)
            Task variables.
        y : array_like, shape (n, dw) or (n,)
            ProMP weight vectors (a 1-D y is one output: predictions are then 1-D too).

        Returns
        -------
        self : TaskMP
        """
        warm = bool(self.warm_start) and hasattr(self, "betas_")
        prev_shape = (self.n_features_in_, self.n_outputs_) if warm else None
        X, W = self._validate_fit_data(X, y)
        n = X.shape[0]
        K = self._check_params(n)
        if warm:
            if (X.shape[1], W.shape[1]) != prev_shape:
                raise ValueError(
                    f"warm_start needs data of the fitted shape (dx, dw) = {prev_shape}, got "
                    f"{(X.shape[1], W.shape[1])}"
                )
            self._warm_resp = self._posterior(X, W, K)
        # EM always runs on centred data (exact: the model is translation-equivariant in x and w,
        # the bias being unpenalised); this avoids cancellation when |x| or |w| is far from 0
        scaling = _Scaling.of(X, W) if self.standardize else _Scaling.centring(X, W)
        X, W = scaling.forward(X, W)
        proj = _Projection.of(W, low_rank_tolerance(self.low_rank), float(self.reg_covar))
        Wp = proj.forward(W) if proj is not None else W
        try:
            result = self._run_em((add_bias(X), Wp), self.random_state, n_init=1 if warm else None)
        finally:
            self._warm_resp = None
        params = result.params
        obj_shift, q_shift = 0.0, 0.0
        if proj is not None:
            params, obj_shift, q_shift = proj.backward(params, float(self.reg_covar))
        params = scaling.backward(params)
        obj_shift += scaling.log_jacobian
        q_shift += scaling.log_jacobian
        _check_fitted_parameters(params)
        self._set_parameters(params)
        self.n_features_in_ = X.shape[1]
        self.n_outputs_ = W.shape[1]
        self.rank_ = W.shape[1] if proj is None else proj.rank
        # the span structure, for products of TaskMPs: every expert mean lies in
        # weight_offset_ + span(weight_basis_), every expert covariance is
        # V S V^T + null_variance_ (I - V V^T)  (None without the projection)
        if proj is None:
            self.weight_basis_, self.null_variance_, self.weight_offset_ = None, None, None
        else:
            V = proj.V
            self.weight_basis_ = V
            self.null_variance_ = float(self.reg_covar) * scaling.w_scale**2
            self.weight_offset_ = scaling.w_mean - V @ (V.T @ scaling.w_mean)
        self._store_em_result(result, obj_shift, {"q": q_shift})
        return self

    def _posterior(self, X, W, n_components):
        """Responsibilities p(k | x_n, w_n) of the fitted joint model (the warm-start initialisation).

        Parameters
        ----------
        X : ndarray, shape (n, dx)
        W : ndarray, shape (n, dw)
        n_components : int
            The K the new fit asks for; must equal ``n_components_``.

        Returns
        -------
        resp : ndarray, shape (n, K)
        """
        if n_components != self.n_components_:
            raise ValueError(
                f"warm_start needs n_components == the fitted n_components_ ({self.n_components_}), "
                f"got {n_components}"
            )
        lj = self._log_gate_joint(X) + expert_log_density(
            add_bias(X), W, self.betas_, self._expert_prec
        )
        return np.exp(lj - logsumexp(lj, axis=1, keepdims=True))

    def _validate_fit_data(self, X, y):
        reject_complex(X=X, y=y)
        X, y = validate_data(self, X, y, multi_output=True, y_numeric=True, dtype=np.float64)
        self._y_1d = y.ndim == 1
        W = y.reshape(-1, 1) if y.ndim == 1 else y
        check_scale(X=X, y=W)
        return X, W

    # EM hooks (see taskmp_drake.em) -------------------------------------------------------------
    def _em_initial_resp(self, data, seed):
        Xb, W = data
        K = int(self.n_components)
        if getattr(self, "_warm_resp", None) is not None:
            return self._warm_resp
        if self.init_params == "random":
            r = check_random_state(seed).uniform(size=(Xb.shape[0], K))
            return r / r.sum(axis=1, keepdims=True)
        if self.init_params == "kmeans_x":
            return kmeans_responsibilities(standardize_columns(Xb[:, :-1]), K, seed)
        return kmeans_responsibilities(_joint_init_data(Xb[:, :-1], W), K, seed)

    def _m_step(self, data, resp, alive, previous):
        Xb, W = data
        r = resp if alive.all() else resp[:, alive]
        return _m_step_arrays(Xb, W, r, float(self.reg_covar), float(self.ridge))

    def _e_step(self, data, params, alive):
        Xb, W = data
        obj, q, r = _e_step_arrays(Xb, W, params, float(self.reg_covar), float(self.ridge))
        if not alive.all():
            full = np.zeros((r.shape[0], alive.size))
            full[:, alive] = r
            r = full
        return obj, r, {"q": q}

    def _get_parameters(self):
        return self._params()

    def _set_parameters(self, params):
        # C order, as a loaded model has it: predictions are then bit-identical after save/load
        self.weights_ = np.ascontiguousarray(params["weights"])
        self.gate_means_ = np.ascontiguousarray(params["gate_means"])
        self.gate_covariances_ = np.ascontiguousarray(params["gate_covs"])
        self.betas_ = np.ascontiguousarray(params["betas"])
        self.expert_covariances_ = np.ascontiguousarray(params["expert_covs"])
        self.n_components_ = int(self.weights_.size)
        self._gate_chol = params["gate_chol"]
        self._gate_prec = params["gate_prec"]
        self._expert_chol = params["expert_chol"]
        self._expert_prec = params["expert_prec"]

    # ---------------------------------------------------------------------------------------
    # validation helpers
    # ---------------------------------------------------------------------------------------
    def _check_X(self, X):
        check_is_fitted(self, "betas_")
        reject_complex(X=X)
        return validate_data(self, X, reset=False, dtype=np.float64)

    def _check_XW(self, X, W, name="y"):
        X = self._check_X(X)
        reject_complex(**{name: W})
        W = check_array(W, ensure_2d=False, dtype=np.float64, input_name=name)
        if W.ndim == 1 and self.n_outputs_ == 1:
            W = W[:, None]
        if W.ndim != 2 or W.shape[1] != self.n_outputs_:
            raise ValueError(
                f"{name} has shape {W.shape}, but this TaskMP was fitted with "
                f"{self.n_outputs_} outputs (shape (n, {self.n_outputs_}) expected)"
            )
        check_same_length(X=X, **{name: W})
        return X, W

    def _out(self, W):
        """Predictions as fitted: 1-D when the model was fitted on a 1-D y."""
        return W[..., 0] if getattr(self, "_y_1d", False) else W

    # ---------------------------------------------------------------------------------------
    # gating
    # ---------------------------------------------------------------------------------------
    def predict_expert(self, X: ArrayLike) -> np.ndarray:
        """Index of the expert with the highest gate, k_best (Eq. 30).

        Parameters
        ----------
        X : array_like, shape (n, dx)

        Returns
        -------
        k_best : ndarray of int, shape (n,)
        """
        return np.argmax(self.log_gating_proba(X), axis=1)

    # ---------------------------------------------------------------------------------------
    # prediction
    # ---------------------------------------------------------------------------------------
    def expert_means(self, X: ArrayLike) -> np.ndarray:
        """Every expert's mean beta_k x_b.

        Parameters
        ----------
        X : array_like, shape (n, dx)

        Returns
        -------
        means : ndarray, shape (n, K, dw)
        """
        X = self._check_X(X)
        K, dw, dxb = self.betas_.shape
        # (n, K*dw) = x_b (n, dx+1) @ betas reshaped (dx+1, K*dw)
        return (add_bias(X) @ self.betas_.reshape(K * dw, dxb).T).reshape(X.shape[0], K, dw)

    def predict(self, X: ArrayLike) -> np.ndarray:
        """Best-expert mean w_new = beta_kbest x_b (Eq. 30-32).

        Parameters
        ----------
        X : array_like, shape (n, dx)

        Returns
        -------
        W_pred : ndarray, shape (n, dw)
        """
        X = self._check_X(X)
        k = np.argmax(self._log_gate_relative(X), axis=1)
        # (n, dw) = betas[k_n] (n, dw, dx+1) . x_bn (n, dx+1)
        return self._out(np.einsum("ndi,ni->nd", self.betas_[k], add_bias(X)))

    def predict_proba(self, X: ArrayLike) -> np.ndarray:
        """Gate probabilities p(k|x) (Eq. 24), as ``GaussianMixture.predict_proba``; rows sum to one.

        Parameters
        ----------
        X : array_like, shape (n, dx)

        Returns
        -------
        proba : ndarray, shape (n, K)
        """
        return self.gating_proba(X)

    def score_samples(self, X: ArrayLike, y: ArrayLike | None = None) -> np.ndarray:
        """Per-sample log-density of what is given: log p(y|x) (Eq. 23), or log p(x) without y.

        Parameters
        ----------
        X : array_like, shape (n, dx)
        y : array_like, shape (n, dw), optional
            The weights. Without it, the log-density of x under the gating mixture
            sum_k pi_k N(x | mu_k, G_k) (the x-marginal of the joint model EM fits).

        Returns
        -------
        log_p : ndarray, shape (n,)
        """
        if y is not None:
            return self.log_likelihood(X, y)
        return logsumexp(self._log_gate_joint(self._check_X(X)), axis=1)

    def predict_mixture_mean(self, X: ArrayLike) -> np.ndarray:
        """Mean of the full mixture, E[w|x] = sum_k p(k|x) beta_k x_b.

        Parameters
        ----------
        X : array_like, shape (n, dx)

        Returns
        -------
        W_mean : ndarray, shape (n, dw)
        """
        X = self._check_X(X)
        gate = self.gating_proba(X)
        K, dw, dxb = self.betas_.shape
        # (n, K*(dx+1)): gate_nk * x_bn,i -- then one matmul with betas as (K*(dx+1), dw)
        gx = (gate[:, :, None] * add_bias(X)[:, None, :]).reshape(X.shape[0], K * dxb)
        return self._out(gx @ self.betas_.transpose(0, 2, 1).reshape(K * dxb, dw))

    def sample(self, X: ArrayLike, random_state: int | np.random.RandomState | None = None) -> np.ndarray:
        """Draw one w ~ p(w|x) per row of X (component from the gate, then the expert).

        Parameters
        ----------
        X : array_like, shape (n, dx)
        random_state : None, int or RandomState

        Returns
        -------
        W_sample : ndarray, shape (n, dw)
        """
        X = self._check_X(X)
        rng = check_random_state(random_state)
        n = X.shape[0]
        gate = np.exp(self.log_gating_proba(X))
        cdf = np.cumsum(gate, axis=1)
        u = rng.uniform(size=(n, 1))
        k = np.minimum((u > cdf).sum(axis=1), self.n_components_ - 1)
        z = rng.standard_normal((n, self.n_outputs_))
        Xb = add_bias(X)
        out = np.empty((n, self.n_outputs_))
        for comp in np.unique(k):  # one BLAS call per component that was drawn
            idx = np.flatnonzero(k == comp)
            out[idx] = Xb[idx] @ self.betas_[comp].T + z[idx] @ self._expert_chol[comp].T
        return self._out(out)

    def to_promp(self, x: ArrayLike, basis, n_dofs: int, mode="expert",
                 obs_cov: float | ArrayLike = 0.0) -> "ProMP":
        """The weight distribution for one task x as a :class:`~taskmp_drake.promp.ProMP`.

        The bridge to ProMP operations: the returned primitive conditions (e.g. on the start
        state), samples and gives marginals like any other.

        Parameters
        ----------
        x : array_like, shape (dx,) or (1, dx)
        basis : promp.Basis
            The basis the weights were computed with (``dw = n_dofs * basis.n_basis``).
        n_dofs : int
        mode : {"expert", "mixture"}, default "expert"
            "expert": the gate's most probable expert, N(beta_k x_b, Sigma_k) -- the prediction
            rule of Eq. 30-32, so ``to_promp(x).mean == predict(x)``. "mixture": the
            moment-matched Gaussian of the whole mixture p(w|x): mean m = sum_k g_k mu_k,
            covariance sum_k g_k (Sigma_k + mu_k mu_k^T) - m m^T (g_k = p(k|x)); it keeps the
            spread between experts, but for multi-modal p(w|x) its mean may lie between modes.
        obs_cov : float or array_like
            Observation noise of the ProMP (see ``ProMP``).

        Returns
        -------
        ProMP
        """
        if mode not in ("expert", "mixture"):
            raise ValueError(f"mode must be 'expert' or 'mixture', got {mode!r}")
        check_is_fitted(self, "betas_")
        reject_complex(x=x)
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[0] != 1:
            raise ValueError(f"x must be one task, shape ({self.n_features_in_},), got {x.shape}")
        X = self._check_X(x)
        means = self.expert_means(X)[0]  # (K, dw)
        if mode == "expert":
            k = int(np.argmax(self._log_gate_relative(X)[0]))
            mean, cov = means[k], self.expert_covariances_[k]
        else:
            g = self.gating_proba(X)[0]  # (K,)
            mean = g @ means
            d = means - mean  # (K, dw): sum_k g_k (Sigma_k + d_k d_k^T), stable form
            cov = np.einsum("k,kij->ij", g, self.expert_covariances_) + (d * g[:, None]).T @ d
            cov = 0.5 * (cov + cov.T)
        return ProMP(basis, n_dofs, mean, cov, obs_cov=obs_cov)

    # ---------------------------------------------------------------------------------------
    # likelihoods
    # ---------------------------------------------------------------------------------------
    def log_likelihood(self, X: ArrayLike, W: ArrayLike) -> np.ndarray:
        """Per-sample conditional log-density log p(w_n | x_n) (Eq. 23).

        Parameters
        ----------
        X : array_like, shape (n, dx)
        W : array_like, shape (n, dw)

        Returns
        -------
        log_p : ndarray, shape (n,)
        """
        X, W = self._check_XW(X, W, "W")
        lj = self._log_gate_relative(X)
        log_gate = lj - logsumexp(lj, axis=1, keepdims=True)
        log_exp = expert_log_density(add_bias(X), W, self.betas_, self._expert_prec)
        return logsumexp(log_gate + log_exp, axis=1)

    def joint_log_likelihood(self, X: ArrayLike, W: ArrayLike) -> np.ndarray:
        """Per-sample log p(x_n, w_n) of the joint generative model EM maximises.

        Parameters
        ----------
        X : array_like, shape (n, dx)
        W : array_like, shape (n, dw)

        Returns
        -------
        log_p : ndarray, shape (n,)
        """
        X, W = self._check_XW(X, W, "W")
        lj = self._log_gate_joint(X)
        log_exp = expert_log_density(add_bias(X), W, self.betas_, self._expert_prec)
        return logsumexp(lj + log_exp, axis=1)

    def objective(self, X: ArrayLike, W: ArrayLike) -> float:
        """The per-sample MAP objective tracked by ``fit`` (see Notes), at the fitted parameters.

        Parameters
        ----------
        X : array_like, shape (n, dx)
        W : array_like, shape (n, dw)

        Returns
        -------
        objective : float
            Equals ``lower_bound_`` on the training data.
        """
        X, W = self._check_XW(X, W, "W")
        obj, _, _ = _e_step_arrays(add_bias(X), W, self._params(), self.reg_covar, self.ridge)
        return obj

    def complete_data_q(self, X: ArrayLike, W: ArrayLike) -> float:
        """The thesis's Eq. 26 per sample, with gamma from the current parameters (Eq. 25).

        ``(1/N) sum_nk gamma_nk (ln p(k|x_n) + ln N(w_n | beta_k x_bn, Sigma_k))`` with the
        *conditional* gate p(k|x). Not what the M-step of Eq. 27 maximises, hence not monotone in
        EM; kept for comparison with the thesis.

        Parameters
        ----------
        X : array_like, shape (n, dx)
        W : array_like, shape (n, dw)

        Returns
        -------
        q : float
        """
        X, W = self._check_XW(X, W, "W")
        _, q, _ = _e_step_arrays(add_bias(X), W, self._params(), self.reg_covar, self.ridge)
        return q

    def _params(self):
        return dict(
            weights=self.weights_,
            gate_means=self.gate_means_,
            gate_covs=self.gate_covariances_,
            gate_chol=self._gate_chol,
            gate_prec=self._gate_prec,
            betas=self.betas_,
            expert_covs=self.expert_covariances_,
            expert_chol=self._expert_chol,
            expert_prec=self._expert_prec,
        )

    @classmethod
    def from_parameters(cls, weights: ArrayLike, gate_means, gate_covariances, betas: ArrayLike,
                        expert_covariances, **params) -> "TaskMP":
        """A fitted TaskMP from given parameters (checked), e.g. a known model or another fit's.

        Parameters
        ----------
        weights : array_like, shape (K,)
            Non-negative, summing to one.
        gate_means : array_like, shape (K, dx)
        gate_covariances : array_like, shape (K, dx, dx)
            Symmetric positive definite.
        betas : array_like, shape (K, dw, dx + 1)
            Bias last.
        expert_covariances : array_like, shape (K, dw, dw)
            Symmetric positive definite.
        **params
            Constructor parameters (used by a later ``fit``, e.g. with ``warm_start=True``).

        Returns
        -------
        model : TaskMP
            With ``n_iter_ = 0``, empty histories, ``lower_bound_ = nan`` and ``converged_ =
            False`` (it was not fitted); it predicts, scores, saves and loads like a fitted one.
        """
        model = cls(**params)
        arrays = dict(weights_=weights, gate_means_=gate_means, gate_covariances_=gate_covariances,
                      betas_=betas, expert_covariances_=expert_covariances)
        for key, value in arrays.items():
            reject_complex(**{key: value})
            arrays[key] = np.array(value, dtype=float)
        K = arrays["weights_"].shape[0] if arrays["weights_"].ndim == 1 else -1
        gm = arrays["gate_means_"]
        be = arrays["betas_"]
        if K < 1 or gm.ndim != 2 or be.ndim != 3:
            raise ValueError(
                "from_parameters needs weights (K,), gate_means (K, dx), betas (K, dw, dx + 1); got "
                f"shapes {arrays['weights_'].shape}, {gm.shape}, {be.shape}"
            )
        try:
            model._install(arrays, K, gm.shape[1], be.shape[1])
        except _LoadError as exc:
            raise ValueError(str(exc)) from None
        model.converged_, model.n_iter_ = False, 0
        model.log_likelihood_history_ = np.empty(0)
        model.q_history_ = np.empty(0)
        model.lower_bound_ = np.nan
        model.rank_ = be.shape[1]
        model._y_1d = False
        return model

    def _install(self, arrays, K, dx, dw):
        """Check parameter arrays (shapes, finiteness, weights, SPD covariances) and set them."""
        expected = {
            "weights_": (K,),
            "gate_means_": (K, dx),
            "gate_covariances_": (K, dx, dx),
            "betas_": (K, dw, dx + 1),
            "expert_covariances_": (K, dw, dw),
        }
        for key, shape in expected.items():
            if arrays[key].shape != shape:
                raise _LoadError(f"{key} has shape {arrays[key].shape}, expected {shape}")
            if not np.all(np.isfinite(arrays[key])):
                raise _LoadError(f"{key} contains NaN or inf")
        w = arrays["weights_"]
        if np.any(w < 0) or abs(w.sum() - 1.0) > 1e-9:
            raise _LoadError(f"weights_ must be non-negative and sum to one, sum {w.sum()!r}")
        factors = {}
        for key in ("gate_covariances_", "expert_covariances_"):
            c = arrays[key]
            asym = np.max(np.abs(c - np.swapaxes(c, 1, 2)))
            if asym > 1e-12 * max(1.0, float(np.max(np.abs(c)))):
                raise _LoadError(f"{key} is not symmetric (max asymmetry {asym:.3e})")
            try:
                factors[key] = factorize(key, c)
            except ValueError as exc:
                raise _LoadError(str(exc)) from None
        self._set_parameters(
            dict(
                weights=w,
                gate_means=arrays["gate_means_"],
                gate_covs=arrays["gate_covariances_"],
                gate_chol=factors["gate_covariances_"][0],
                gate_prec=factors["gate_covariances_"][1],
                betas=arrays["betas_"],
                expert_covs=arrays["expert_covariances_"],
                expert_chol=factors["expert_covariances_"][0],
                expert_prec=factors["expert_covariances_"][1],
            )
        )
        self.n_features_in_ = dx
        self.n_outputs_ = dw
        self.weight_basis_, self.null_variance_, self.weight_offset_ = None, None, None

    # ---------------------------------------------------------------------------------------
    # persistence
    # ---------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike):
        """Save a fitted model as a versioned ``.npz`` file (no pickle), atomically.

        Format ``taskmp_drake.TaskMP`` version 1: an uncompressed npz holding

        - ``header``: a 0-d unicode array with a JSON object ``{"format":
          "taskmp_drake.TaskMP", "version": 1, "params": get_params() (random_state only if it
          is an int or None, else null), "n_features_in": dx, "n_outputs": dw,
          "n_components": K, "converged": bool, "n_iter": int, "lower_bound": float,
          "y_1d": bool}`` (``y_1d`` optional, default false);
        - float64 arrays ``weights_`` (K,), ``gate_means_`` (K, dx), ``gate_covariances_``
          (K, dx, dx), ``betas_`` (K, dw, dx+1), ``expert_covariances_`` (K, dw, dw),
          ``log_likelihood_history_`` (T,), ``q_history_`` (T,);
        - optional, for a fit in the span of its data (``weight_basis_`` not None): arrays
          ``weight_basis_`` (dw, p), ``weight_offset_`` (dw,) and ``"null_variance"`` in the header;
        - ``"sha256"`` in the header: :func:`taskmp_drake.fileio.content_digest` of every array,
          checked on load (a finite, valid edit of an array is refused too).

        The bytes go to a temporary file in the target's folder, fsynced, then renamed over
        ``path`` (``fileio.atomic_open``): a kill at any moment leaves the old file or the new one.

        Parameters
        ----------
        path : str or path-like
            Written exactly as given (no ``.npz`` suffix is added).
        """
        check_is_fitted(self, "betas_")
        params = self.get_params()
        rs = params["random_state"]
        if not (rs is None or isinstance(rs, (int, np.integer))):
            params["random_state"] = None
        elif rs is not None:
            params["random_state"] = int(rs)
        header = dict(
            format=FORMAT_NAME,
            version=FORMAT_VERSION,
            params=params,
            n_features_in=int(self.n_features_in_),
            n_outputs=int(self.n_outputs_),
            n_components=int(self.n_components_),
            converged=bool(self.converged_),
            n_iter=int(self.n_iter_),
            lower_bound=float(self.lower_bound_) if np.isfinite(self.lower_bound_) else None,
            y_1d=bool(getattr(self, "_y_1d", False)),
        )
        arrays = {key: np.asarray(getattr(self, key), dtype=float) for key in _ARRAY_KEYS}
        if getattr(self, "weight_basis_", None) is not None:
            header["null_variance"] = float(self.null_variance_)
            arrays["weight_basis_"] = np.asarray(self.weight_basis_, dtype=float)
            arrays["weight_offset_"] = np.asarray(self.weight_offset_, dtype=float)
        header["sha256"] = content_digest(arrays)
        with atomic_open(path, "wb") as fh:
            np.savez(fh, header=np.array(json.dumps(header)), **arrays)

    @classmethod
    def load(cls, path: str | os.PathLike) -> tuple:
        """Load a model written by :meth:`save`, checking everything it reads.

        Parameters
        ----------
        path : str or path-like

        Returns
        -------
        model : TaskMP

        Raises
        ------
        ValueError
            Naming the file and the problem, if the file is missing, empty, truncated or
            corrupted, not a ``taskmp_drake.TaskMP`` file, of another version, or holds
            parameters that are inconsistent in shape, not finite, not real, with weights that
            are negative or do not sum to one, or covariances that are not symmetric positive
            definite.
        """
        try:
            return cls._load(path)
        except _LoadError as exc:
            raise ValueError(f"{path!s}: {exc}") from None
        except (OSError, EOFError, KeyError, TypeError, ValueError, zipfile.BadZipFile,
                zlib.error, UnicodeError) as exc:
            raise ValueError(
                f"{path!s} is not a readable {FORMAT_NAME} .npz file ({type(exc).__name__}: {exc})"
            ) from None

    @classmethod
    def _load(cls, path):
        data = np.load(path, allow_pickle=False)
        if not hasattr(data, "files"):
            raise _LoadError(f"holds a single array, not a {FORMAT_NAME} .npz archive")
        with data:
            if "header" not in data.files:
                raise _LoadError(f"has no 'header' entry: not a {FORMAT_NAME} file")
            raw = data["header"]
            if raw.shape != () or raw.dtype.kind != "U":
                raise _LoadError("header is not a 0-d unicode array")
            try:
                header = json.loads(str(raw[()]))
            except ValueError as exc:
                raise _LoadError(f"header is not valid JSON ({exc})") from None
            if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
                fmt = header.get("format") if isinstance(header, dict) else None
                raise _LoadError(f"is a {fmt!r} file, expected format {FORMAT_NAME!r}")
            if header.get("version") != FORMAT_VERSION:
                raise _LoadError(
                    f"is {FORMAT_NAME} version {header.get('version')!r}; this code "
                    f"reads version {FORMAT_VERSION} only"
                )
            missing = [k for k in _ARRAY_KEYS if k not in data.files]
            if missing:
                raise _LoadError(f"lacks arrays {missing}")
            arrays = {}
            for k in _ARRAY_KEYS:
                a = data[k]
                if a.dtype != np.float64:
                    raise _LoadError(f"{k} has dtype {a.dtype}, expected float64")
                arrays[k] = np.array(a)
            for k in _SPAN_KEYS:
                if k in data.files:
                    if data[k].dtype != np.float64:
                        raise _LoadError(f"{k} has dtype {data[k].dtype}, expected float64")
                    arrays[k] = np.array(data[k])
        model = cls._from_header(header)
        K, dx, dw = (header[k] for k in ("n_components", "n_features_in", "n_outputs"))
        # a model built by from_parameters has no history (and a null lower bound)
        T = 0 if np.isnan(header["lower_bound"]) else header["n_iter"] + 1
        if T == 0 and arrays["log_likelihood_history_"].size:
            raise _LoadError("header 'lower_bound' is null but the file holds a fit history")
        for key in ("log_likelihood_history_", "q_history_"):
            if arrays[key].shape != (T,):
                raise _LoadError(f"{key} has shape {arrays[key].shape}, expected {(T,)}")
            if not np.all(np.isfinite(arrays[key])):
                raise _LoadError(f"{key} contains NaN or inf")
        model._install(arrays, K, dx, dw)
        model.rank_ = dw
        if "weight_basis_" in arrays:
            model._install_span(arrays, header.get("null_variance"))
        model._y_1d = header["y_1d"]
        model.converged_ = header["converged"]
        model.n_iter_ = header["n_iter"]
        model.lower_bound_ = header["lower_bound"]
        model.log_likelihood_history_ = arrays["log_likelihood_history_"]
        model.q_history_ = arrays["q_history_"]
        if "sha256" not in header:
            raise _LoadError("header has no content hash 'sha256'; save the model again")
        if header["sha256"] != content_digest(arrays):
            raise _LoadError("content hash mismatch: its arrays were changed after it was saved")
        return model

    def _install_span(self, arrays, nu):
        """Check and set the optional span structure of a saved projected fit."""
        V, off = arrays.get("weight_basis_"), arrays.get("weight_offset_")
        dw = self.n_outputs_
        if V is None or off is None or V.ndim != 2 or V.shape[0] != dw or not 0 < V.shape[1] < dw:
            raise _LoadError("weight_basis_ (dw, p) with 0 < p < dw and weight_offset_ (dw,) go together")
        if off.shape != (dw,) or not (np.all(np.isfinite(V)) and np.all(np.isfinite(off))):
            raise _LoadError("weight_offset_ must be a finite (dw,) array and weight_basis_ finite")
        if isinstance(nu, bool) or not isinstance(nu, (int, float)) or not np.isfinite(nu) or nu <= 0:
            raise _LoadError(f"header 'null_variance' must be a positive number, got {nu!r}")
        if np.max(np.abs(V.T @ V - np.eye(V.shape[1]))) > 1e-10:
            raise _LoadError("weight_basis_ is not orthonormal")
        # the structure a product relies on: Sigma_k = V S V^T + nu (I - V V^T), means in off + span
        N = np.eye(dw) - V @ V.T
        scale = max(1.0, float(np.max(np.abs(self.expert_covariances_))))
        if (np.max(np.abs(N @ self.expert_covariances_ @ N - nu * N)) > 1e-8 * scale
                or np.max(np.abs(N @ self.expert_covariances_ @ V)) > 1e-8 * scale):
            raise _LoadError("expert_covariances_ do not have the saved span structure")
        bscale = max(1.0, float(np.max(np.abs(self.betas_))))
        if (np.max(np.abs(N @ self.betas_[:, :, :-1])) > 1e-8 * bscale
                or np.max(np.abs(N @ self.betas_[:, :, -1:] - off[None, :, None])) > 1e-8 * bscale):
            raise _LoadError("betas_ do not have the saved span structure")
        self.weight_basis_, self.null_variance_, self.weight_offset_ = V, float(nu), off
        self.rank_ = V.shape[1]

    @classmethod
    def _from_header(cls, header):
        """The unfitted model of a header, with every field's type checked."""
        params = header.get("params")
        if not isinstance(params, dict):
            raise _LoadError("header 'params' is not an object")
        unknown = set(params) - set(cls._get_param_names())
        if unknown:
            raise _LoadError(f"header 'params' has unknown names {sorted(unknown)}")
        for key in ("n_components", "n_features_in", "n_outputs", "n_iter"):
            v = header.get(key)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if key == "n_iter" else 1):
                raise _LoadError(f"header {key!r} must be a positive integer, got {v!r}")
        for key in ("converged", "y_1d"):
            header.setdefault("y_1d", False)
            if not isinstance(header.get(key), bool):
                raise _LoadError(f"header {key!r} must be true or false, got {header.get(key)!r}")
        lb = header.get("lower_bound")
        if lb is not None and (isinstance(lb, bool) or not isinstance(lb, (int, float))
                               or not np.isfinite(lb)):
            raise _LoadError(f"header 'lower_bound' must be a finite number or null, got {lb!r}")
        header["lower_bound"] = np.nan if lb is None else float(lb)
        model = cls(**params)
        try:
            model._check_params(header["n_components"])
        except (TypeError, ValueError) as exc:
            raise _LoadError(f"header 'params' are invalid: {exc}") from None
        return model


class _LoadError(Exception):
    """A problem found in a model file (reported as ValueError with the file's name)."""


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
