"""Gaussian building blocks of the mixture models: log-densities, Cholesky factors, Gaussian M-step.

Log-densities of Gaussians and of linear Gaussian experts from precision Cholesky factors, the
stable ``logsumexp``, the closed-form weighted scatter of a Gaussian M-step and the k-means
initial responsibilities. Shared by :class:`~taskmp_drake.taskmp.TaskMP`, the products of TaskMPs,
the jointly learned product and the gates (``taskmp_drake.gates``); every name is also importable
from ``taskmp_drake.taskmp``, where it lived first.
"""

import warnings

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import blas, lapack
from sklearn.cluster import KMeans
from sklearn.exceptions import ConvergenceWarning

from taskmp_drake._checks import LOG_2PI, cholesky

__all__ = [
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
]


def logsumexp(a: ArrayLike, axis: int | None = 1, keepdims: bool = False) -> np.ndarray:
    """log sum exp along ``axis``, stable (max shift); rows of all -inf give -inf.

    A lean numpy version: scipy.special.logsumexp's array-API dispatch is expensive next to a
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
    "solve, never invert": a triangular solve per component was slower than dtrtri plus the
    multiply (RESULTS.md, "TaskMP design measurements"), and the inverse is also what the
    log-prior's tr(Sigma^-1) needs. The inverse of a Cholesky factor is as accurate as a
    triangular solve with it (both are backward stable; scikit-learn's GaussianMixture does the
    same).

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
