"""The factors of a product of TaskMPs: their fitted parameters, their bases, their columns of x.

Checks shared by :class:`~taskmp_drake.product.ProductTaskMP` and the gates: a factor's fitted
expert parameters, whether two factors live in the same weight space, and which columns of the main
task x a factor reads.
"""

import numpy as np

from taskmp_drake._checks import as_float_array, check_int

__all__ = ["as_columns", "components_per_factor", "factor_arrays", "factor_basis", "same_basis"]


def factor_arrays(factor, name: str = "factor") -> tuple:
    """Fitted parameters of a TaskMP-like object, checked.

    Parameters
    ----------
    factor : object
        Needs ``betas_`` (K, dw, dx + 1), bias last, and ``expert_covariances_`` (K, dw, dw).
    name : str
        Used in error messages.

    Returns
    -------
    betas : ndarray, shape (K, dw, dx + 1)
    covariances : ndarray, shape (K, dw, dw)
    """
    missing = [a for a in ("betas_", "expert_covariances_") if not hasattr(factor, a)]
    if missing:
        raise ValueError(
            f"{name} ({type(factor).__name__}) is not fitted: it has no {', '.join(missing)}; "
            "call fit(X, W) first"
        )
    betas = as_float_array(f"{name}.betas_", factor.betas_, ndim=3)
    K, dw, dx1 = betas.shape
    if dx1 < 2:
        raise ValueError(f"{name}.betas_ must have shape (K, dw, dx + 1) with dx >= 1, got {betas.shape}")
    covs = as_float_array(f"{name}.expert_covariances_", factor.expert_covariances_, shape=(K, dw, dw))
    return betas, covs


def factor_basis(factor):
    """The basis a factor carries as ``basis_`` or ``basis`` (None if neither)."""
    for attr in ("basis_", "basis"):
        if hasattr(factor, attr):
            return getattr(factor, attr)
    return None


def same_basis(a, b):
    """True when two factors' bases are the same weight space.

    A type with its own ``__eq__`` (``promp.Basis`` compares count, kind, exact width and phase)
    is trusted; otherwise (identity equality only) the reprs are compared.
    """
    if a is b:
        return True
    if type(a).__eq__ is not object.__eq__:
        try:
            eq = a == b
            if eq is not NotImplemented:
                return bool(eq)
        except Exception:  # noqa: BLE001  (an __eq__ that cannot compare: judge by repr)
            pass
    return repr(a) == repr(b)


def as_columns(name, sel, n_features=None):
    """A column selector (int, slice, sequence of int) as an int array."""
    if isinstance(sel, slice):
        if n_features is None:
            if sel.stop is None or (sel.start is not None and sel.start < 0) or sel.stop < 0:
                raise ValueError(f"{name}: a slice needs explicit non-negative start/stop, got {sel}")
            cols = np.arange(sel.stop)[sel]
        else:
            cols = np.arange(n_features)[sel]
    else:
        arr = np.atleast_1d(np.asarray(sel))
        if arr.ndim != 1 or arr.size == 0 or not np.issubdtype(arr.dtype, np.integer):
            raise TypeError(f"{name} must be an int, a slice or a non-empty sequence of ints, got {sel!r}")
        cols = arr.astype(np.intp)
    if cols.size == 0:
        raise ValueError(f"{name} selects no columns: {sel!r}")
    if np.any(cols < 0):
        raise ValueError(f"{name} must use non-negative column indices, got {cols.tolist()}")
    if len(np.unique(cols)) != cols.size:
        raise ValueError(f"{name} repeats a column: {cols.tolist()}")
    return cols


def components_per_factor(n_components, M):
    """K_m of every one of M factors from an int (the same K) or a sequence, checked."""
    if isinstance(n_components, (int, np.integer)) and not isinstance(n_components, bool):
        ks = [int(n_components)] * M
    else:
        try:
            ks = list(n_components)
        except TypeError:
            raise TypeError(f"n_components must be an int or a sequence of ints, got {n_components!r}") from None
    if len(ks) != M:
        raise ValueError(f"n_components must give one K per factor ({M}), got {len(ks)}")
    return [check_int(f"n_components[{m}]", k, minimum=1) for m, k in enumerate(ks)]
