"""The interface every gate shares (:class:`_Gate`) and the decision surface of a fitted gate."""

import numpy as np
from numpy.typing import ArrayLike
from sklearn.base import BaseEstimator
from taskmp_drake._checks import as_float_array, check_int
from taskmp_drake.expert_source import weights_as_target
from taskmp_drake.taskmp import TaskMP
from taskmp_drake.gates.sources import (_check_source_X, _fitted_source, _is_data,
                                        _nearest_mean_errors, as_expert_source)


class _Gate(BaseEstimator):
    """Shared interface: subclasses implement ``_fit`` and ``log_pair_proba``."""

    #: learns from the training points' (n, P) error table (best-pair labels)
    _learns_from_errors = False

    def __sklearn_tags__(self):
        return weights_as_target(super().__sklearn_tags__())

    def fit(self, X, y=None, W=None, errors=None):
        """Fit the gate; returns self. Two forms (see the module docstring):

        * ``fit(source, X=None, W=None, errors=None)``: the first argument is the expert source (a
          fitted TaskMP, ProductTaskMP, ProductOfMixtures or TaskMPExperts); every gate uses what
          it needs of X (n, dx), W (n, dw) and errors (n, P) and says what is missing.
        * scikit-learn's ``fit(X, y, errors=None)``: X (n, dx), y = W (n, dw) or (n,); the source
          is the ``source`` parameter (fitted: used as is; unfitted: a clone fitted on (X, y)).
        """
        if not _is_data(X):
            source, X = X, y
        else:
            if W is not None:
                raise TypeError("fit(X, y) takes the weights as y; W is for fit(source, X, W)")
            X, W = TaskMP._validate_fit_data(self, X, y)
            source = as_expert_source(_fitted_source(self.source, X, W))
            if errors is None and self._learns_from_errors:
                errors = _nearest_mean_errors(source, _check_source_X(source, X), W)
        check_int("verbose", self.verbose, minimum=0)
        self.source_ = as_expert_source(source)
        self.n_experts_ = int(self.source_.n_experts)
        self.n_features_in_ = int(self.source_.n_features_in_)
        if X is not None:
            X = _check_source_X(self.source_, X)
        if W is not None:
            W = as_float_array("W", W, ndim=2)
            if X is None or W.shape[0] != X.shape[0]:
                raise ValueError("W needs X with the same number of rows")
        if errors is not None:
            errors = as_float_array("errors", errors, ndim=2, allow_nonfinite=True)
            if X is None or errors.shape != (X.shape[0], self.n_experts_):
                raise ValueError(
                    f"errors must have shape (n, {self.n_experts_}) matching X, got {errors.shape}"
                )
            if np.any(np.isnan(errors)):
                raise ValueError("errors contain NaN; a NaN would be taken as a pair's best error")
        self._fit(X, W, errors)
        self.fitted_ = True
        return self

    def _check_fitted(self):
        if not getattr(self, "fitted_", False):
            raise ValueError(f"this {type(self).__name__} is not fitted; call fit(source, X, ...) first")

    def _check_X(self, X):
        self._check_fitted()
        X = as_float_array("X", X, ndim=2)
        if X.shape[1] != self.n_features_in_:
            raise ValueError(f"X must have shape (n, {self.n_features_in_}), got {X.shape}")
        return X

    def pair_proba(self, X):
        """Probability of every pair, (n, P) for X (n, dx); rows sum to one."""
        return np.exp(self._checked_log_pair_proba(X))

    def choose(self, X):
        """Chosen pair per point, (n,) int (argmax of the pair probabilities; ties: lowest index)."""
        return np.argmax(self._checked_log_pair_proba(X), axis=1)

    def _checked_log_pair_proba(self, X):
        """``log_pair_proba`` with a clear error instead of NaN (never an arbitrary choice)."""
        lp = self.log_pair_proba(X)
        bad = np.isnan(lp).any(axis=1) | ~np.isfinite(lp).any(axis=1)
        if np.any(bad):
            raise ValueError(
                f"{type(self).__name__}: the pair probabilities of {int(bad.sum())} point(s) are "
                "not defined (NaN or every pair -inf: inputs too far from the training data?)")
        return lp

    @staticmethod
    def _need(what, value, name):
        if value is None:
            raise ValueError(f"{name}.fit needs {what}")


# ============================================================================ decision surfaces
def decision_surface(gate, grid_x: ArrayLike, grid_y: ArrayLike) -> np.ndarray:
    """Chosen pair of ``gate`` over a grid of the (2-D) task variable (Fig. 16).

    Parameters
    ----------
    gate : fitted gate with ``choose(X)``
    grid_x : array_like, shape (nx,)
        Values of x[:, 0] (Task1: y_11).
    grid_y : array_like, shape (ny,)
        Values of x[:, 1] (Task1: y_ee).

    Returns
    -------
    image : ndarray of int, shape (ny, nx)
        ``image[r, c]`` is the pair chosen at x = (grid_x[c], grid_y[r]); row 0 is grid_y[0].
    """
    gx = as_float_array("grid_x", grid_x, ndim=1)
    gy = as_float_array("grid_y", grid_y, ndim=1)
    if gx.size == 0 or gy.size == 0:
        raise ValueError("grid_x and grid_y must be non-empty")
    nf = getattr(gate, "n_features_in_", 2)
    if nf != 2:
        raise ValueError(f"decision_surface needs a gate over a 2-D task variable, this one has dx = {nf}")
    GX, GY = np.meshgrid(gx, gy)  # (ny, nx)
    X = np.column_stack([GX.ravel(), GY.ravel()])
    return np.asarray(gate.choose(X)).reshape(gy.size, gx.size).astype(np.intp)


# ------------------------------------------------------------------------------ registry
