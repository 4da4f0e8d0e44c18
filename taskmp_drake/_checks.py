"""Input validation shared by every module: one clear ValueError/TypeError per bad argument."""

import numbers

import numpy as np


def check_random_state(seed):
    """scikit-learn's ``check_random_state`` (None, int or RandomState -> RandomState).

    Imported on first use, so that importing the package's light modules (the command line's
    help, the study configurations) does not load scikit-learn.
    """
    from sklearn.utils import check_random_state as _check

    return _check(seed)

#: log(2 pi), the constant of every Gaussian log-density in the package
LOG_2PI = float(np.log(2.0 * np.pi))

#: largest |value| accepted in model inputs: squares and sums of squares of n <= 1e8 such values
#: stay finite in float64 (sqrt(max float) / 1e4)
MAX_ABS_INPUT = float(np.sqrt(np.finfo(float).max) / 1e4)


class ComplexInputError(TypeError, ValueError):
    """Complex input where real numbers are needed (a TypeError; also a ValueError, which is what
    scikit-learn's estimator checks expect for "Complex data not supported")."""


def reject_complex(**arrays):
    """Raise :class:`ComplexInputError` if any given array-like holds complex numbers.

    Dropping the imaginary part silently (numpy's ComplexWarning) would fit or predict on data
    the caller did not give.
    """
    for name, value in arrays.items():
        dtype = getattr(value, "dtype", None)
        if dtype is None and value is not None and not hasattr(value, "__array__"):
            try:
                dtype = np.asarray(value).dtype
            except (TypeError, ValueError):
                continue
        if dtype is not None and np.issubdtype(dtype, np.complexfloating):
            raise ComplexInputError(
                f"Complex data not supported: {name} has dtype {dtype}; pass the real part "
                "explicitly if that is what is meant"
            )


def check_scale(**arrays):
    """Raise ValueError if an array has entries so large that second moments overflow float64."""
    for name, arr in arrays.items():
        if arr.size and np.max(np.abs(arr)) > MAX_ABS_INPUT:
            raise ValueError(
                f"{name} has entries up to {np.max(np.abs(arr)):.3e}; beyond {MAX_ABS_INPUT:.1e} "
                "the covariances overflow float64 -- rescale the data (e.g. to unit variance)"
            )


def as_float_array(name, value, ndim=None, shape=None, allow_nonfinite=False):
    """Return ``value`` as a float ndarray after checking dimensionality, shape and finiteness.

    Parameters
    ----------
    name : str
        Argument name used in error messages.
    value : array_like
    ndim : int or tuple of int, optional
        Allowed numbers of dimensions.
    shape : tuple, optional
        Expected shape; ``None`` entries match any size.
    allow_nonfinite : bool
        If False (default) NaN or inf raise ``ValueError``.

    Complex input raises :class:`ComplexInputError` (a TypeError) instead of losing its
    imaginary part.
    """
    reject_complex(**{name: value})
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a numeric array, got {type(value).__name__}: {exc}") from None
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
        if arr.ndim not in allowed:
            raise ValueError(
                f"{name} must have {' or '.join(map(str, allowed))} dimension(s), "
                f"got shape {arr.shape}"
            )
    if shape is not None:
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
            expected = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
            raise ValueError(f"{name} must have shape {expected}, got {arr.shape}")
    if not allow_nonfinite and not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise ValueError(f"{name} contains {bad} NaN or inf value(s); all entries must be finite")
    return arr


def as_trailing_array(name, value, n, context=""):
    """``value`` as a float array of shape (..., n) (checked by :func:`as_float_array`); the
    error names the wanted shape, then ``context`` (e.g. " for a 7-joint arm"), then the shape."""
    value = as_float_array(name, value)
    if value.ndim < 1 or value.shape[-1] != n:
        raise ValueError(f"{name} must have shape (..., {n}){context}, got {value.shape}")
    return value


def check_int(name, value, minimum=None, maximum=None):
    """Return ``value`` as int, raising TypeError for non-integers and ValueError out of range."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be <= {maximum}, got {value}")
    return value


def check_positive(name, value, allow_zero=False):
    """Return ``value`` as float, raising ValueError unless it is finite and > 0 (or >= 0)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__} {value!r}")
    value = float(value)
    ok = value >= 0 if allow_zero else value > 0
    if not np.isfinite(value) or not ok:
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {value}")
    return value


def check_via_time(via_time):
    """The via time as float, raising unless it is a real number in the open interval (0, 1)."""
    if isinstance(via_time, bool) or not isinstance(via_time, numbers.Real):
        raise TypeError(f"via_time must be a real number, got {type(via_time).__name__} "
                        f"{via_time!r}")
    t_v = float(via_time)
    if not 0.0 < t_v < 1.0:  # also refuses NaN
        raise ValueError(f"via_time must lie in the open interval (0, 1), got {t_v}")
    return t_v


def check_same_length(**arrays):
    """Raise ValueError unless all given arrays have the same first dimension."""
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) > 1:
        desc = ", ".join(f"{k} has {n}" for k, n in lengths.items())
        raise ValueError(f"inputs must have the same number of rows: {desc}")


def cholesky(name, matrix):
    """Cholesky factor (lower) of a symmetric positive-definite matrix or stack of them.

    Raises ``ValueError`` naming ``name`` and the smallest eigenvalue when a matrix is not
    positive definite, instead of numpy's bare LinAlgError.
    """
    try:
        return np.linalg.cholesky(matrix)
    except np.linalg.LinAlgError:
        eig = np.linalg.eigvalsh(matrix)
        raise ValueError(
            f"{name} is not positive definite (smallest eigenvalue {np.min(eig):.3e}); "
            "increase the regulariser or check the data for duplicates/collinearity"
        ) from None
