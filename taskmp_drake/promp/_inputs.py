"""Validated inputs of the ProMP operators: fast float arrays, derivative orders, PSD matrices, demo grids."""

import numbers

import numpy as np

from taskmp_drake._checks import as_float_array

_ASYM_RTOL = 1e-10  # relative asymmetry of a covariance accepted as rounding
_PSD_RTOL = 1e-9  # relative negative eigenvalue of a covariance accepted as rounding


def _floats(name, value, ndim):
    """Fast path of :func:`as_float_array` for the per-call arguments of the operators.

    Accepts real numeric input of the allowed dimensionality with finite entries; anything else
    (complex, non-numeric, wrong ndim, NaN/inf) is handed to :func:`as_float_array`, which raises
    its usual error.
    """
    kind = getattr(getattr(value, "dtype", None), "kind", None)
    if kind in ("f", "i", "u") or (kind is None and isinstance(value, (float, int, list, tuple))):
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            arr = None
        if arr is not None and arr.ndim in ndim and np.isfinite(arr).all():
            return arr
    return as_float_array(name, value, ndim=ndim)



def _check_derivatives(derivative):
    """Normalise ``derivative`` (0, 1, or a sequence of them) to a tuple such as (0,) or (0, 1)."""
    if type(derivative) is int and derivative in (0, 1):  # the common case, decided cheaply
        return (derivative,)
    if isinstance(derivative, numbers.Integral) and not isinstance(derivative, bool):
        derivs = (int(derivative),)
    elif isinstance(derivative, (tuple, list)) and len(derivative) > 0:
        derivs = tuple(derivative)
    else:
        raise ValueError(
            f"derivative must be 0, 1 or a non-empty sequence of them such as (0, 1), got {derivative!r}"
        )
    if any(isinstance(d, bool) or d not in (0, 1) for d in derivs) or len(set(derivs)) != len(derivs):
        raise ValueError(
            f"derivative entries must be distinct values from {{0 (positions), 1 (velocities)}}, "
            f"got {derivative!r}"
        )
    return tuple(int(d) for d in derivs)


def _check_psd(name, matrix, shape, copy=True, checked=False):
    """Validate a symmetric positive semi-definite matrix; return it symmetrised.

    Tolerances are relative to ``max(1, max |M_ij|)``: asymmetry up to 1e-10 and eigenvalues down
    to -1e-9 of it are accepted as rounding. The common case (exactly symmetric, positive
    definite) is decided by one Cholesky factorisation; eigenvalues are computed only for
    singular or indefinite input. With ``copy=False`` an exactly symmetric input may be returned
    as is (callers that only read it).
    """
    M = matrix if checked else _floats(name, matrix, (2,))
    if M.shape != shape:
        M = as_float_array(name, M, ndim=2, shape=shape)  # raises the shape error
    if not M.size:
        return M.copy()
    if (M == M.T).all():
        from scipy.linalg.lapack import dpotrf

        if dpotrf(M, lower=1)[1] == 0:  # positive definite (dpotrf works on its own copy)
            return M.copy() if copy else M
        M = M.copy()
        scale = max(1.0, float(np.abs(M).max()))
    else:
        scale = max(1.0, float(np.abs(M).max()))
        asym = float(np.abs(M - M.T).max())
        if asym > _ASYM_RTOL * scale:
            raise ValueError(f"{name} must be symmetric; max |M - M^T| = {asym:.3e}")
        M = 0.5 * (M + M.T)
    lo = float(np.linalg.eigvalsh(M)[0])
    if lo < -_PSD_RTOL * scale:
        raise ValueError(f"{name} must be positive semi-definite; its smallest eigenvalue is {lo:.3e}")
    return M


def _per_demo_grids(t, Y):
    """``None`` for one shared time grid, else (times, Y, starts) concatenated over demos.

    Per-demonstration grids are a 2-D ``t`` of shape (N, T) with ``Y`` of shape (N, T, D), or
    sequences of N 1-D time arrays and N (T_n, D) arrays. ``times`` is (sum T_n,), ``Y`` is
    (sum T_n, D) and ``starts`` (N,) the first row of each demonstration.
    """
    if isinstance(t, (list, tuple)) and not isinstance(Y, (list, tuple)):
        t = as_float_array("t", t, ndim=(1, 2))
        if t.ndim == 1:
            return None
    if isinstance(t, np.ndarray) and t.ndim == 2 and not isinstance(Y, (list, tuple)):
        t = as_float_array("t", t, ndim=2)
        Y = as_float_array("Y", Y, ndim=3)
        if Y.shape[:2] != t.shape:
            raise ValueError(
                f"with one time grid per demonstration t has shape (N, T) = {t.shape}, so Y must "
                f"have shape (N, T, D) = ({t.shape[0]}, {t.shape[1]}, D); got {Y.shape}"
            )
        N, T, D = Y.shape
        return t.reshape(N * T), Y.reshape(N * T, D), np.arange(N) * T
    if isinstance(Y, (list, tuple)):
        if not isinstance(t, (list, tuple)) or len(t) != len(Y):
            raise ValueError(
                "when Y is a sequence of demonstrations, t must be a sequence of the same length "
                f"(one time grid per demonstration); got {type(t).__name__} for {len(Y)} demos"
            )
        if len(Y) == 0:
            raise ValueError("Y must contain at least one demonstration")
        ts = [as_float_array(f"t[{n}]", tn, ndim=1) for n, tn in enumerate(t)]
        ys = [as_float_array(f"Y[{n}]", yn, ndim=2) for n, yn in enumerate(Y)]
        D = ys[0].shape[1]
        for n, (tn, yn) in enumerate(zip(ts, ys)):
            if yn.shape != (tn.shape[0], D):
                raise ValueError(
                    f"Y[{n}] must have shape (len(t[{n}]), D) = ({tn.shape[0]}, {D}), got {yn.shape}"
                )
        lengths = np.array([tn.shape[0] for tn in ts])
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        return np.concatenate(ts), np.concatenate(ys), starts
    return None

