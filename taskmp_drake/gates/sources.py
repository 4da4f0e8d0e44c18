"""Expert sources: what a gate chooses among (a ProductTaskMP's pairs, a TaskMP's experts)."""

import numpy as np
from numpy.typing import ArrayLike
from sklearn.base import BaseEstimator, clone
from sklearn.exceptions import NotFittedError
from sklearn.utils.validation import check_is_fitted
from taskmp_drake._checks import as_float_array
from taskmp_drake.product import check_pairs, factor_arrays
from taskmp_drake.taskmp import add_bias, expert_log_density, factorize


# ============================================================================ expert sources
class TaskMPExperts:
    """A single fitted TaskMP seen as an expert source (its K experts are the "pairs").

    Parameters
    ----------
    taskmp : fitted TaskMP
        Needs ``betas_`` (K, dw, dx + 1), ``expert_covariances_`` (K, dw, dw),
        ``expert_means(X)`` and ``log_gating_proba(X)``.

    Attributes
    ----------
    n_experts : int
        K.
    n_features_in_ : int
        dx.
    n_weights : int
        dw.
    """

    def __init__(self, taskmp) -> None:
        betas, covs = factor_arrays(taskmp, "taskmp")
        self.taskmp = taskmp
        self.n_experts, self.n_weights, dxb = betas.shape
        self.n_features_in_ = dxb - 1
        self._betas = betas
        _, self._prec_chol = factorize("taskmp.expert_covariances_", covs)  # L_k^-1: (K, dw, dw)

    def _check_X(self, X):
        X = as_float_array("X", X, ndim=2)
        if X.shape[1] != self.n_features_in_:
            raise ValueError(f"X must have shape (n, {self.n_features_in_}), got {X.shape}")
        return X

    def expert_means(self, X: ArrayLike) -> np.ndarray:
        """Every expert's mean, (n, K, dw) for X (n, dx)."""
        X = self._check_X(X)
        # einsum: (K, dw, dx+1) x (n, dx+1) -> (n, K, dw)
        return np.einsum("kdi,ni->nkd", self._betas, add_bias(X))

    def pair_means(self, X: ArrayLike, pairs: ArrayLike) -> np.ndarray:
        """Means of chosen experts, (n, dw) for pairs (n,) or (n, m, dw) for pairs (n, m)."""
        X = self._check_X(X)
        pairs = check_pairs(pairs, X.shape[0], self.n_experts)
        Xb = add_bias(X)
        if pairs.ndim == 1:
            # einsum: (n, dw, dx+1) x (n, dx+1) -> (n, dw)
            return np.einsum("ndi,ni->nd", self._betas[pairs], Xb)
        # einsum: (n, m, dw, dx+1) x (n, dx+1) -> (n, m, dw)
        return np.einsum("nmdi,ni->nmd", self._betas[pairs], Xb)

    def expert_log_prob(self, X: ArrayLike, W: ArrayLike) -> np.ndarray:
        """log N(w_n | beta_k x_bn, Sigma_k), (n, K) for X (n, dx), W (n, dw).

        The TaskMP's own expert density (``taskmp.expert_log_density``), not a second copy.
        """
        X = self._check_X(X)
        W = as_float_array("W", W, ndim=2)
        if W.shape != (X.shape[0], self.n_weights):
            raise ValueError(f"W must have shape ({X.shape[0]}, {self.n_weights}), got {W.shape}")
        return expert_log_density(add_bias(X), W, self._betas, self._prec_chol)

    def log_gating_proba(self, X: ArrayLike) -> np.ndarray:
        """The TaskMP's own gating log p(k|x), (n, K)."""
        X = self._check_X(X)
        lg = as_float_array("taskmp.log_gating_proba(X)", self.taskmp.log_gating_proba(X),
                            shape=(X.shape[0], self.n_experts), allow_nonfinite=True)
        if np.any(np.isnan(lg)) or np.any(lg == np.inf):
            raise ValueError("taskmp.log_gating_proba(X) returned NaN or +inf")
        return lg

    def __repr__(self):
        return f"TaskMPExperts(K={self.n_experts}, dx={self.n_features_in_}, dw={self.n_weights})"


_SOURCE_API = ("n_experts", "n_features_in_", "expert_means", "pair_means", "expert_log_prob", "log_gating_proba")


def as_expert_source(obj):
    """Return ``obj`` if it is an expert source, wrap a fitted TaskMP, else raise TypeError."""
    if all(hasattr(obj, a) for a in _SOURCE_API):
        return obj
    if hasattr(obj, "betas_") or hasattr(obj, "n_components"):
        return TaskMPExperts(obj)
    raise TypeError(
        f"expected an expert source (ProductTaskMP, TaskMPExperts) or a fitted TaskMP, got "
        f"{type(obj).__name__}; an expert source needs {', '.join(_SOURCE_API)}"
    )


def _is_data(obj):
    """Whether ``obj`` is an array of data (scikit-learn's X) rather than an expert source."""
    return isinstance(obj, (np.ndarray, list, tuple)) or hasattr(obj, "__array__") or hasattr(obj, "shape")


def _fitted_source(source, X, W):
    """The fitted expert source of scikit-learn's ``fit(X, y)``: ``source`` itself when fitted,
    else a clone of it fitted on (X, W)."""
    if source is None:
        raise ValueError("fit(X, y) needs the gate's source parameter (a fitted TaskMP, ProductTaskMP "
                         "or ProductOfMixtures, or an unfitted estimator to fit on (X, y)); or call "
                         "fit(source, X, W, errors)")
    if isinstance(source, BaseEstimator):
        try:
            check_is_fitted(source)
        except NotFittedError:
            return clone(source).fit(X, W)
    return source


def _nearest_mean_errors(source, X, W):
    """(n, P) squared distance of every pair's mean to the demonstration's w (weight-space labels)."""
    return np.sum((source.expert_means(X) - W[:, None, :]) ** 2, axis=2)


def _check_source_X(source, X, name="X"):
    X = as_float_array(name, X, ndim=2)
    if X.shape[1] != source.n_features_in_:
        raise ValueError(f"{name} must have shape (n, {source.n_features_in_}), got {X.shape}")
    return X
