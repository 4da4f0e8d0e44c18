"""Combining ProMPs per time step: blending (Eq. 19-21) and co-activation (Eq. 18, 20-21)."""

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from taskmp_drake._checks import as_float_array

from ._inputs import _check_derivatives
from .primitive import Marginal, ProMP


def _marginals_of(promps, t, derivs):
    """Stack the marginals of ProMPs (or ready Marginals): means (I, T, m), covs (I, T, m, m)."""
    if isinstance(promps, (ProMP, Marginal)) or not isinstance(promps, (list, tuple)):
        raise TypeError("promps must be a list or tuple of ProMP or Marginal objects")
    if len(promps) == 0:
        raise ValueError("promps must contain at least one primitive")
    means, covs = [], []
    for i, p in enumerate(promps):
        if isinstance(p, ProMP):
            mean, cov = p.marginal(t, derivative=derivs)
        elif isinstance(p, Marginal):
            mean = as_float_array(f"promps[{i}].mean", p.mean, ndim=2)
            cov = as_float_array(f"promps[{i}].cov", p.cov, ndim=3)
            if cov.shape != mean.shape + mean.shape[-1:]:
                raise ValueError(
                    f"promps[{i}] has mean {mean.shape} and cov {cov.shape}; expected (T, m) and (T, m, m)"
                )
        else:
            raise TypeError(f"promps[{i}] must be a ProMP or a Marginal, got {type(p).__name__}")
        if means and mean.shape != means[0].shape:
            raise ValueError(
                f"all primitives must give marginals of the same shape (same T and DoFs); "
                f"promps[0] gives {means[0].shape}, promps[{i}] gives {mean.shape}"
            )
        means.append(mean)
        covs.append(cov)
    return np.stack(means), np.stack(covs)


def blend(promps, t: ArrayLike, activations: ArrayLike, derivative: int | Sequence[int] = 0) -> "Marginal":
    """Blend primitives with time-varying activations (Eq. 19-21), per time step.

    ``p_new(y_t) ∝ prod_i p_i(y_t)^{alpha_t^i}`` is the Gaussian with precision
    ``Lambda_t = sum_i alpha_t^i Sigma_t^i^{-1}`` and mean
    ``mu_t = Lambda_t^{-1} sum_i alpha_t^i Sigma_t^i^{-1} mu_t^i`` (Eq. 21 with its slip fixed,
    ``(Sigma/alpha)^{-1}`` written as ``alpha Sigma^{-1}``). A primitive with ``alpha_t^i = 0`` is
    absent at t (its covariance there is not even factorised).

    Parameters
    ----------
    promps : list of ProMP or Marginal
        Primitives with the same number of DoFs; a :class:`Marginal` must have T = len(t).
    t : array_like, shape (T,)
    activations : array_like, shape (I,) or (T, I)
        ``alpha_t^i >= 0``; a 1-D array is used at every time. Every time needs at least one
        positive activation.
    derivative : 0, 1 or sequence, default 0
        Which derivatives form ``y_t`` (``(0, 1)`` for positions and velocities).

    Returns
    -------
    Marginal
        ``mean`` (T, m) and ``cov`` (T, m, m).
    """
    derivs = _check_derivatives(derivative)
    means, covs = _marginals_of(promps, t, derivs)  # (I, T, m), (I, T, m, m)
    I, T, m = means.shape
    times = np.array(as_float_array("t", t, ndim=(0, 1)), dtype=float, ndmin=1)
    if times.shape != (T,):
        raise ValueError(f"t must have shape ({T},) to match the primitives' marginals, got {times.shape}")
    alpha = as_float_array("activations", activations, ndim=(1, 2))
    if alpha.ndim == 1:
        if alpha.shape != (I,):
            raise ValueError(f"activations must have shape ({I},) or ({T}, {I}), got {alpha.shape}")
        alpha = np.broadcast_to(alpha, (T, I))
    elif alpha.shape != (T, I):
        raise ValueError(f"activations must have shape ({I},) or ({T}, {I}), got {alpha.shape}")
    if np.any(alpha < 0):
        raise ValueError("activations must be >= 0")
    dead = ~np.any(alpha > 0, axis=1)
    if np.any(dead):
        raise ValueError(
            f"at {int(dead.sum())} time(s) (first t={times[np.argmax(dead)]:g}) every activation is "
            "zero; at least one primitive must be active at each time"
        )
    a = alpha.T  # (I, T)
    active = a > 0
    # absent primitives get a harmless identity covariance so their factorisation cannot fail
    covs = np.where(active[:, :, None, None], covs, np.eye(m))
    try:
        np.linalg.cholesky(covs)
    except np.linalg.LinAlgError:
        lowest = np.linalg.eigvalsh(covs)[..., 0]  # (I, T)
        i, k = np.unravel_index(np.argmin(lowest), lowest.shape)
        raise ValueError(
            f"the marginal covariance of primitive {i} at t={times[k]:g} is not positive definite; "
            "its precision is undefined (give the ProMP obs_cov > 0 or fit with reg_covar > 0)"
        ) from None
    # per primitive and time: (I, T, m, m) \ [I_m | mu] -> precisions and information vectors
    rhs = np.concatenate([np.broadcast_to(np.eye(m), (I, T, m, m)), means[..., None]], axis=-1)
    sol = np.linalg.solve(covs, rhs)  # (I, T, m, m+1)
    # (I, T) x (I, T, m, m+1) -> (T, m, m+1): sum_i alpha_i [Sigma_i^{-1} | Sigma_i^{-1} mu_i]
    info = np.einsum("it,itmn->tmn", a * active, sol)
    precision = 0.5 * (info[..., :m] + info[..., :m].transpose(0, 2, 1))
    out = np.linalg.solve(precision, np.concatenate([np.broadcast_to(np.eye(m), (T, m, m)),
                                                     info[..., m:]], axis=-1))  # (T, m, m+1)
    cov = 0.5 * (out[..., :m] + out[..., :m].transpose(0, 2, 1))
    return Marginal(out[..., m], cov)


def coactivate(promps, t: ArrayLike, derivative: int | Sequence[int] = 0):
    """Co-activate primitives: the normalised product ``prod_i p_i(y_t)`` per time (Eq. 18, 20-21).

    Same as :func:`blend` with every ``alpha = 1``. Returns a :class:`Marginal` with ``mean``
    (T, m) and ``cov`` (T, m, m).
    """
    if isinstance(promps, (list, tuple)):
        return blend(promps, t, np.ones(len(promps)), derivative)
    return blend(promps, t, [], derivative)  # raises the TypeError of _marginals_of
