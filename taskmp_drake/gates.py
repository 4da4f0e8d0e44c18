"""Gates: which expert (of a TaskMP) or which pair/tuple (of a ProductTaskMP) to use for a task x.

Every gate has the same interface, so a study can loop over gates::

    gate.fit(source, X, W=None, errors=None)   -> gate   (uses what it needs, says what is missing)
    Gate(..., source=model).fit(X, W)           -> gate   (the same in scikit-learn's form)
    gate.log_pair_proba(X)                      -> (n, P) log probabilities (where available)
    gate.pair_proba(X)                          -> (n, P)
    gate.choose(X)                              -> (n,) int, the chosen expert/pair per point

``source`` is an *expert source*: anything with ``n_experts`` (P), ``n_features_in_`` (dx),
``expert_means(X)`` (n, P, dw), ``pair_means(X, pairs)`` ((n,) -> (n, dw), (n, m) -> (n, m, dw)),
``expert_log_prob(X, W)`` (n, P) and ``log_gating_proba(X)`` (n, P, its own gating). A :class:`~taskmp_drake.product.ProductTaskMP` is one (P = prod K_m pairs);
a single fitted ``TaskMP`` becomes one through :func:`as_expert_source` (P = K experts), so every
gate, the oracle and the error functions work on either. Gates call :func:`as_expert_source`
themselves, so a TaskMP can be passed directly.

Every gate is a scikit-learn estimator: its ``__init__`` only stores parameters (``get_params``,
``set_params`` and ``clone`` work), everything fitted ends in ``_``, it takes ``verbose``, and
scikit-learn's estimator checks pass (``tests/test_sklearn_checks.py``). In scikit-learn's form
``fit(X, y)`` the source is the gate's ``source`` parameter: a fitted model is used as it is, an
unfitted estimator (e.g. ``TaskMP(n_components=3)``) is cloned and fitted on (X, y) first; y is
the demonstrations' weights W, and the gates that learn from best-pair labels (KNN,
discriminative) take ``errors=`` or else label every point by the pair whose mean lies nearest
to its w.

``errors`` is the (n, P) matrix of per-point, per-expert test-cycle errors from
:func:`pair_errors` (the best-pair oracle's raw material); gates that learn from best-pair labels
(KNN, discriminative) need it on their training points.

Gates
-----
* :class:`ProductOfGatingsGate` -- Eq. 42, the normalised product of the factors' own gatings (for
  a single TaskMP: its own Gaussian gating). The thesis's failing baseline.
* :class:`GaussianGate` -- a Gaussian gating re-learned over the P pairs by EM with the experts
  fixed (Eq. 43-46).
* :class:`KNNGate` -- scikit-learn ``KNeighborsClassifier`` over the best pair of every training
  point (Sec. 6.2).
* :class:`OracleGate` / :func:`best_pairs` -- evaluates every pair through the test cycle at the
  query points and keeps the lowest error: an upper bound (Sec. 4.2).
* :class:`DiscriminativeGate` -- beyond the thesis: a classifier on features of x trained on the
  best-pair labels, optionally cost-sensitive, or a regressor of every pair's log error that picks
  the predicted minimum (see its docstring for what was tried and what measured best).
* :class:`VerifiedGate` -- any learned gate's top-m pairs checked by the test cycle at the query x
  (m of the oracle's P evaluations; m = P is the oracle).

:func:`decision_surface` gives the chosen pair over a grid of (y_11, y_ee) as an integer image
(Fig. 16).
"""


from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import solve_triangular
from scipy.optimize import linear_sum_assignment
from sklearn.base import BaseEstimator, clone
from sklearn.exceptions import NotFittedError
from sklearn.utils.validation import check_is_fitted
from sklearn.linear_model import LogisticRegression
from sklearn.neighbors import KNeighborsClassifier, KNeighborsRegressor
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import PolynomialFeatures, StandardScaler

from taskmp_drake._checks import as_float_array, check_int, check_positive
from taskmp_drake._checks import cholesky as _cholesky
from taskmp_drake import evaluation
# the registry (name -> GateEntry) lives apart, import-light; GATES here is the same dict
from taskmp_drake.gate_registry import GATES, GateEntry
from taskmp_drake.em import EMMixture
from taskmp_drake.product import CHUNK_ELEMENTS, check_pairs, factor_arrays, weights_as_target
from taskmp_drake.taskmp import (
    TaskMP,
    add_bias,
    expert_log_density,
    factorize,
    gate_log_relative,
    gate_log_terms,
    kmeans_responsibilities,
    logsumexp,
    standardize_columns,
    weighted_scatter,
)

__all__ = [
    "TaskMPExperts",
    "as_expert_source",
    "pair_errors",
    "best_pairs",
    "chosen_errors",
    "ProductOfGatingsGate",
    "GaussianGate",
    "KNNGate",
    "OracleGate",
    "DiscriminativeGate",
    "VerifiedGate",
    "decision_surface",
    "GATES",
    "GateEntry",
]

CRITERIA = ("constraint", "task")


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


# ============================================================================ test-cycle errors
def pair_errors(source, X: ArrayLike, task=None, basis=None, criterion: str = "constraint",
                error_fn: Callable | None = None) -> np.ndarray:
    """Test-cycle error of every expert/pair at every point (the best-pair oracle's table).

    The mean w of every pair at every point goes through the test cycle in one batched call
    (``evaluation.task_errors`` / ``evaluation.constraint_errors`` with W of shape (n, P, dw)):
    w -> q(t_v) -> forward kinematics -> squared errors, summed over the error dimensions (the
    per-point error of ``evaluation.mse``, so the mean of a column is that pair's MSE).

    Parameters
    ----------
    source : expert source or fitted TaskMP
    X : array_like, shape (n, dx)
    task, basis : task and ProMP basis of the demonstrations
        Needed unless ``error_fn`` is given.
    criterion : {"constraint", "task"}
        "constraint": the whole via constraint (Task1: both heights *and* the distances of both
        points from the line x = x_c); "task": the task variable only, as in the thesis.
    error_fn : callable, optional
        ``error_fn(W_pred (n, P, dw), X (n, dx))`` -> (n, P) or (n, P, dim) squared errors;
        replaces the task/basis evaluation (synthetic problems, tests).

    Returns
    -------
    errors : ndarray, shape (n, P)
        Squared error of each pair at each point, summed over the task dimensions (criterion
        "task") or over the constraint rows (criterion "constraint").
    """
    source = as_expert_source(source)
    X = _check_source_X(source, X)
    fn = _error_function(task, basis, criterion, error_fn)
    n, P = X.shape[0], source.n_experts
    out = np.empty((n, P))
    step = max(1, CHUNK_ELEMENTS // max(1, P * getattr(source, "n_weights", 64)))
    for s in range(0, n, step):
        sl = slice(s, min(n, s + step))
        out[sl] = fn(source.expert_means(X[sl]), X[sl])  # means (c, P, dw) -> (c, P)
    return out


def _error_function(task, basis, criterion, error_fn):
    """The (W (n, m, dw), X (n, dx)) -> (n, m) per-point error used by the oracle and verifiers."""
    if error_fn is None:
        if criterion not in CRITERIA:
            raise ValueError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
        if task is None or basis is None:
            raise ValueError("the test-cycle errors need task and basis (or an error_fn)")
        fn = evaluation.constraint_errors if criterion == "constraint" else evaluation.task_errors

        def error_fn(Wp, Xc):
            return fn(task, basis, Wp, Xc)

    elif not callable(error_fn):
        raise TypeError(f"error_fn must be callable, got {type(error_fn).__name__}")

    def summed(Wp, Xc):
        E = np.asarray(error_fn(Wp, Xc), dtype=float)
        if E.ndim == 3:
            E = E.sum(axis=2)
        if E.shape != Wp.shape[:2]:
            raise ValueError(f"error_fn must return shape (n, P) or (n, P, dim), got {E.shape}")
        if np.any(np.isnan(E)):
            # argmin would take a NaN as the best pair
            raise ValueError(f"the test-cycle errors contain {int(np.isnan(E).sum())} NaN value(s)")
        return E

    return summed


def best_pairs(source, task=None, basis=None, X: ArrayLike | None = None, criterion: str = "constraint",
               error_fn: Callable | None = None, return_errors: bool = False) -> tuple:
    """Lowest-error pair of every point (Sec. 4.2): the oracle labels.

    Parameters
    ----------
    source, task, basis, X, criterion, error_fn
        As in :func:`pair_errors`.
    return_errors : bool
        Also return the (n, P) error table.

    Returns
    -------
    labels : ndarray of int, shape (n,)
        argmin over pairs (ties: the lowest index).
    errors : ndarray, shape (n, P)
        Only with ``return_errors``.
    """
    if X is None:
        raise ValueError("best_pairs needs X, shape (n, dx)")
    E = pair_errors(source, X, task=task, basis=basis, criterion=criterion, error_fn=error_fn)
    labels = np.argmin(E, axis=1)
    return (labels, E) if return_errors else labels


def chosen_errors(errors: ArrayLike, choice: ArrayLike) -> np.ndarray:
    """Errors of a choice: ``errors[n, choice[n]]``.

    Parameters
    ----------
    errors : array_like, shape (n, P)
    choice : array_like of int, shape (n,)

    Returns
    -------
    e : ndarray, shape (n,)
    """
    errors = as_float_array("errors", errors, ndim=2, allow_nonfinite=True)
    choice = np.asarray(choice)
    if choice.shape != (errors.shape[0],) or not np.issubdtype(choice.dtype, np.integer):
        raise ValueError(f"choice must be an integer array of shape ({errors.shape[0]},), got {choice.shape}")
    return errors[np.arange(errors.shape[0]), choice]


# ============================================================================ gates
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


class ProductOfGatingsGate(_Gate):
    """Eq. 42: the normalised product of the factors' own gatings p_1(i|x_1) p_2(j|x_2) ...

    For a single TaskMP this is the TaskMP's own Gaussian gating (Eq. 24). Needs nothing but the
    source: ``fit(source)``.

    Parameters
    ----------
    source : expert source or estimator, optional
        For scikit-learn's ``fit(X, y)`` (see the module docstring).
    verbose : int, default 0
        Accepted for scikit-learn's convention; this gate prints nothing.
    """

    def __init__(self, source=None, verbose: int = 0) -> None:
        self.source = source
        self.verbose = verbose

    def _fit(self, X, W, errors):
        pass

    def log_pair_proba(self, X: ArrayLike):
        X = self._check_X(X)
        lg = np.asarray(self.source_.log_gating_proba(X), dtype=float)
        return lg - logsumexp(lg, axis=1, keepdims=True)


class GaussianGate(EMMixture, _Gate):
    """Gaussian gating re-learned over the P pairs by EM with the experts fixed (Eq. 43-46).

    p(t|x) ∝ pi_t N(x | mu_t, G_t). EM (the shared driver of :mod:`taskmp_drake.em`) on the joint
    model p(x, w) = sum_t pi_t N(x | mu_t, G_t) N(w | mu_t(x), Sigma_t), where the pair density is
    the normalised product Gaussian (Eq. 44 in precision form, ``source.expert_log_prob``) and
    stays fixed. E-step in log space (Eq. 43); M-step in closed form (Eq. 45-46) with
    ``reg_covar`` in exactly the meaning it has in ``TaskMP`` -- added to the diagonal of every
    gate covariance in the units EM sees (those of x, or with ``standardize=True`` the
    column-standardised x, as ``TaskMP(standardize=True)`` standardises it):

        G_t = S_t / N_t + reg_covar I.

    This is the exact maximiser of the regularised objective that is tracked (per sample),

        L = (1/N) sum_n log sum_t pi_t Ñ(x_n|t) N(w_n|t, x_n),
        log Ñ(x | mu, G) = log N(x | mu, G) - (reg_covar / 2) tr(G^-1),

    (``log Ñ`` is the expected log-density of x jittered by N(0, reg_covar I) noise), so L never
    decreases (``log_likelihood_history_``). A pair whose responsibility N_t drops below
    ``em.MIN_COUNT`` points is switched off (pi_t = 0) and stays off (quietly: most of P pairs
    may be unused).

    Parameters
    ----------
    reg_covar : float >= 0, default 1e-6
        Added to the diagonal of every gate covariance: in units of x squared, or with
        ``standardize=True`` relative to every column's variance (the meaning of
        ``TaskMP(standardize=True).reg_covar`` for its gate, so one study value means the same
        for both). Not a Wishart scale (``ProductOfMixtures.wishart_scale``).
    standardize : bool, default False
        Run EM on x standardised per column (zero mean, unit variance) and map the fitted means
        and covariances back exactly (an affine change of variables); the objective history is
        then in original units (plus the constant log-Jacobian) with ``reg_covar`` acting in the
        standardised ones.
    tol : float >= 0, default 1e-6
        Stop when L changes by less than ``tol``.
    max_iter : int >= 0, default 200
    init : {"uniform", "gating", "kmeans"}, default "uniform"
        Initial responsibilities. "uniform": gamma_nt ∝ N(w_n | t, x_n), i.e. a uniform gate (the
        pairs that explain each demo); "gating": ∝ the source's own gating (Eq. 42) times the pair
        density; "kmeans": hard k-means clusters of the standardised x (P clusters), each matched to
        one pair by a linear assignment maximising the summed pair log-density of its points.
    random_state : None, int or RandomState
        Seeds k-means only.
    verbose : int, default 0
        EM's progress report (as ``TaskMP``).
    source : expert source or estimator, optional
        For scikit-learn's ``fit(X, y)`` (see the module docstring).

    Attributes
    ----------
    weights_ : ndarray, shape (P,)
    means_ : ndarray, shape (P, dx)
    covariances_ : ndarray, shape (P, dx, dx)
    alive_ : ndarray of bool, shape (P,)
    log_likelihood_history_ : ndarray, shape (n_iter_ + 1,)
        L after the initial M-step and after every EM iteration.
    lower_bound_ : float
    converged_ : bool
    n_iter_ : int
    """

    _em_warn_dead = False

    def __init__(self, reg_covar: float = 1e-6, standardize: bool = False, tol: float = 1e-6,
                 max_iter: int = 200, init: str = "uniform",
                 random_state: int | np.random.RandomState | None = None, verbose: int = 0,
                 source=None) -> None:
        self.source = source
        self.reg_covar = reg_covar
        self.standardize = standardize
        self.tol = tol
        self.max_iter = max_iter
        self.init = init
        self.random_state = random_state
        self.verbose = verbose

    def _fit(self, X, W, errors):
        self._need("X (n, dx) and W (n, dw)", X if W is not None else None, "GaussianGate")
        check_positive("reg_covar", self.reg_covar, allow_zero=True)
        check_positive("tol", self.tol, allow_zero=True)
        check_int("max_iter", self.max_iter, minimum=0)
        check_int("verbose", self.verbose, minimum=0)
        if self.init not in ("uniform", "gating", "kmeans"):
            raise ValueError(f"init must be 'uniform', 'gating' or 'kmeans', got {self.init!r}")
        N = X.shape[0]
        P = self.n_experts_
        L_exp = np.asarray(self.source_.expert_log_prob(X, W), dtype=float)  # (N, P), fixed
        if L_exp.shape != (N, P):
            raise ValueError(f"source.expert_log_prob returned {L_exp.shape}, expected {(N, P)}")
        if not isinstance(self.standardize, (bool, np.bool_)):
            raise TypeError(f"standardize must be a bool, got {self.standardize!r}")
        self._reg = float(self.reg_covar)
        mean, scale = np.zeros(X.shape[1]), np.ones(X.shape[1])
        if self.standardize:
            mean, scale = X.mean(axis=0), X.std(axis=0)
            scale[scale <= 0] = 1.0
        result = self._run_em(((X - mean) / scale, L_exp), self.random_state, n_init=1)
        weights, means, covs, prec_chol = result.params
        if self.standardize:  # back to the units of x: mu = s mu' + m, G = D G' D
            means = means * scale + mean
            covs = covs * scale[None, :, None] * scale[None, None, :]
            _, prec_chol = factorize("Gaussian gate covariance", covs)
        self.weights_, self.means_, self.covariances_, self._prec_chol = weights, means, covs, prec_chol
        self.alive_ = result.alive
        self._store_em_result(result, shift=-float(np.sum(np.log(scale))))

    # EM hooks (see taskmp_drake.em) -------------------------------------------------------------
    def _em_initial_resp(self, data, seed):
        X, L_exp = data
        N, P = L_exp.shape
        if self.init == "uniform":
            lj = L_exp
        elif self.init == "gating":
            lj = np.asarray(self.source_.log_gating_proba(X), dtype=float) + L_exp
        else:
            if P > N:
                raise ValueError(f"init='kmeans' needs at least P = {P} points, got {N}")
            onehot = kmeans_responsibilities(standardize_columns(X), P, seed)
            lab = np.argmax(onehot, axis=1)
            # score[c, t] = sum_{n in cluster c} log N(w_n | t, x_n); assign clusters to pairs
            score = onehot.T @ L_exp
            rows, cols = linear_sum_assignment(-score)
            perm = np.empty(P, dtype=int)
            perm[rows] = cols
            resp = np.zeros((N, P))
            resp[np.arange(N), perm[lab]] = 1.0
            return resp
        return np.exp(lj - logsumexp(lj, axis=1, keepdims=True))

    def _m_step(self, data, resp, alive, previous):
        X, _ = data
        N, d = X.shape
        Nt, means, _, _, S = weighted_scatter(X, resp)  # Nt zero for dead pairs
        weights = np.where(alive, Nt / N, 0.0)
        safe = np.where(alive, Nt, 1.0)
        covs = S / safe[:, None, None] + self._reg * np.eye(d)[None]
        if previous is not None:  # dead pairs keep finite placeholder parameters
            means[~alive] = previous[1][~alive]
            covs[~alive] = previous[2][~alive]
        else:
            covs[~alive] = np.eye(d)
        covs = 0.5 * (covs + np.swapaxes(covs, 1, 2))
        _, prec_chol = factorize("Gaussian gate covariance (raise reg_covar)", covs)
        return weights, means, covs, prec_chol

    def _e_step(self, data, params, alive):
        X, L_exp = data
        weights, means, covs, prec_chol = params
        log_gate, tr = gate_log_terms(X, weights, means, prec_chol)
        lj = log_gate - 0.5 * self._reg * tr[None, :] + L_exp  # (N, P)
        ll = logsumexp(lj, axis=1)  # (N,)
        resp = np.exp(lj - ll[:, None])
        return float(ll.sum() / X.shape[0]), resp, {}

    def log_pair_proba(self, X: ArrayLike):
        X = self._check_X(X)
        lj = gate_log_relative(X, self.weights_, self.means_, self._prec_chol)  # finite far out
        return lj - logsumexp(lj, axis=1, keepdims=True)


def _check_distances(X, name):
    """ValueError when squared distances of X overflow float64 (every neighbour would tie)."""
    with np.errstate(over="ignore"):
        sq = np.einsum("ij,ij->i", X, X)
    bad = ~np.isfinite(sq)
    if np.any(bad):
        raise ValueError(f"{name}: {int(bad.sum())} point(s) are too far from the training data "
                         f"(squared distances overflow float64, |x| up to {np.max(np.abs(X)):.3g})")


def _labels_from(errors, labels, P, name):
    if labels is not None:
        labels = np.asarray(labels)
        if not np.issubdtype(labels.dtype, np.integer) or labels.ndim != 1:
            raise ValueError(f"{name}: labels must be a 1-D integer array")
        if labels.size and (labels.min() < 0 or labels.max() >= P):
            raise ValueError(f"{name}: labels must lie in [0, {P})")
        return labels
    if errors is None:
        raise ValueError(f"{name}.fit needs errors (n, P) from pair_errors (or labels)")
    return np.argmin(errors, axis=1)


def _full_log_proba(proba, classes, P):
    out = np.zeros((proba.shape[0], P))
    out[:, classes] = proba
    with np.errstate(divide="ignore"):
        return np.log(out)


class KNNGate(_Gate):
    """Nearest-neighbour gate over the best pair of every training point (Sec. 6.2).

    ``fit(source, X, errors=E)`` with E from :func:`pair_errors` on the training points (labels =
    argmin), or ``fit(source, X, labels=...)`` via :meth:`fit_labels`.

    Parameters
    ----------
    n_neighbors : int, default 1
    weights : {"uniform", "distance"}, default "uniform"
    standardize : bool, default False
        Scale the columns of x to unit variance first (Task1's two heights share units).
    source : expert source or estimator, optional
        For scikit-learn's ``fit(X, y)`` (see the module docstring).
    verbose : int, default 0
        Accepted for scikit-learn's convention; this gate prints nothing.
    """

    _learns_from_errors = True

    def __init__(self, n_neighbors: int = 1, weights: str = "uniform", standardize: bool = False, source=None,
                 verbose: int = 0) -> None:
        self.n_neighbors = n_neighbors
        self.weights = weights
        self.standardize = standardize
        self.source = source
        self.verbose = verbose

    def fit_labels(self, source, X: ArrayLike, labels: ArrayLike) -> "KNNGate":
        """Fit on given pair labels (n,) instead of an error table; returns self."""
        self._labels = labels
        try:
            return self.fit(source, X)
        finally:
            self._labels = None

    def _fit(self, X, W, errors):
        self._need("X (n, dx)", X, "KNNGate")
        labels = _labels_from(errors, getattr(self, "_labels", None), self.n_experts_, "KNNGate")
        if labels.shape[0] != X.shape[0]:
            raise ValueError(f"labels has {labels.shape[0]} rows but X has {X.shape[0]}")
        k = check_int("n_neighbors", self.n_neighbors, minimum=1, maximum=X.shape[0])
        knn = KNeighborsClassifier(n_neighbors=k, weights=self.weights)
        self.model_ = make_pipeline(StandardScaler(), knn) if self.standardize else knn
        self.model_.fit(X, labels)
        self.labels_ = labels
        self.classes_ = knn.classes_

    def log_pair_proba(self, X: ArrayLike):
        X = self._check_X(X)
        _check_distances(X, type(self).__name__)
        return _full_log_proba(self.model_.predict_proba(X), self.classes_, self.n_experts_)


class OracleGate(_Gate):
    """Best-pair oracle (Sec. 4.2): evaluates every pair at the query points, keeps the lowest error.

    An upper bound on what any gate can reach with these experts. ``fit(source)`` only stores the
    source; ``choose(X)`` runs the test cycle for all pairs of all points (batched).

    Parameters
    ----------
    task, basis : the task and ProMP basis (unless ``error_fn``)
    criterion : {"constraint", "task"}, default "constraint"
    error_fn : callable, optional
        As in :func:`pair_errors`.
    source : expert source or estimator, optional
        For scikit-learn's ``fit(X, y)`` (see the module docstring).
    verbose : int, default 0
        Accepted for scikit-learn's convention; this gate prints nothing.
    """

    def __init__(self, task=None, basis=None, criterion: str = "constraint", error_fn: Callable | None = None,
                 source=None, verbose: int = 0) -> None:
        self.task = task
        self.basis = basis
        self.criterion = criterion
        self.error_fn = error_fn
        self.source = source
        self.verbose = verbose

    def _fit(self, X, W, errors):
        _error_function(self.task, self.basis, self.criterion, self.error_fn)  # checks the arguments

    def errors(self, X: ArrayLike) -> np.ndarray:
        """(n, P) test-cycle errors at X (see :func:`pair_errors`)."""
        X = self._check_X(X)
        return pair_errors(self.source_, X, self.task, self.basis, self.criterion, self.error_fn)

    def choose(self, X: ArrayLike):
        return np.argmin(self.errors(X), axis=1)

    def log_pair_proba(self, X: ArrayLike):
        idx = self.choose(X)
        out = np.full((idx.shape[0], self.n_experts_), -np.inf)
        out[np.arange(idx.shape[0]), idx] = 0.0
        return out


class VerifiedGate(_Gate):
    """A learned gate's top ``n_candidates`` pairs, verified by the test cycle at the query x.

    Wraps any gate: ``choose(X)`` takes the m most probable pairs of ``gate`` at every point,
    evaluates only those m means through the test cycle (FK at the asked x: no demonstration, no
    optimisation) and keeps the lowest error. With m = P it is the oracle, with m = 1 the gate
    itself; it costs m / P of the oracle's evaluations.

    Parameters
    ----------
    gate : gate
        ``fit`` fits a clone of it (``gate_``) on the same data.
    n_candidates : int, default 3
    task, basis, criterion, error_fn
        As in :class:`OracleGate`.
    source : expert source or estimator, optional
        For scikit-learn's ``fit(X, y)`` (see the module docstring).
    verbose : int, default 0
        Accepted for scikit-learn's convention; this gate prints nothing.
    """

    def __init__(self, gate, n_candidates: int = 3, task=None, basis=None, criterion: str = "constraint",
                 error_fn: Callable | None = None, source=None, verbose: int = 0) -> None:
        self.source = source
        self.verbose = verbose
        self.gate = gate
        self.n_candidates = n_candidates
        self.task = task
        self.basis = basis
        self.criterion = criterion
        self.error_fn = error_fn

    def _fit(self, X, W, errors):
        _error_function(self.task, self.basis, self.criterion, self.error_fn)  # checks the arguments
        check_int("n_candidates", self.n_candidates, minimum=1)
        if not hasattr(self.gate, "log_pair_proba"):
            raise TypeError(f"gate must have log_pair_proba(X), got {type(self.gate).__name__}")
        self.gate_ = clone(self.gate).fit(self.source_, X, W, errors)

    def candidates(self, X: ArrayLike) -> np.ndarray:
        """The inner gate's m most probable pairs, (n, m), most probable first."""
        X = self._check_X(X)
        lp = self.gate_.log_pair_proba(X)
        m = min(self.n_candidates, self.n_experts_)
        top = np.argpartition(-lp, m - 1, axis=1)[:, :m]
        order = np.argsort(-np.take_along_axis(lp, top, axis=1), axis=1, kind="stable")
        return np.take_along_axis(top, order, axis=1)

    def choose(self, X: ArrayLike):
        X = self._check_X(X)
        cand = self.candidates(X)  # (n, m)
        fn = _error_function(self.task, self.basis, self.criterion, self.error_fn)
        E = fn(self.source_.pair_means(X, cand), X)  # (n, m)
        return cand[np.arange(X.shape[0]), np.argmin(E, axis=1)]

    def log_pair_proba(self, X: ArrayLike):
        idx = self.choose(X)
        out = np.full((idx.shape[0], self.n_experts_), -np.inf)
        out[np.arange(idx.shape[0]), idx] = 0.0
        return out


class DiscriminativeGate(_Gate):
    """Discriminative gate on features of x, trained from the training points' error table.

    Methods (``method``):

    * ``"classifier"`` -- multinomial logistic regression (scikit-learn ``LogisticRegression``)
      on standardised polynomial features of x, trained on the best-pair labels. With
      ``temperature`` set it is *cost-sensitive*: every point enters once per pair with sample
      weight (e_min / e_t)^(1 / temperature) (normalised per point, weights < 1e-3 dropped),
      i.e. soft labels exp(-(log e_t - log e_min) / temperature) on the log-error scale.
    * ``"regression"`` -- regress every pair's log error on x (``KNeighborsRegressor`` with
      distance weights, or kernel ridge on RBF features) and choose the predicted minimum;
      probabilities are softmax(-predicted log error). Trains to minimise task error directly.

    The regression method with KNN (the default) was the best x-only gate among those tried;
    RESULTS.md ("Gate design measurements") lists what was tried and measured.

    Parameters
    ----------
    method : {"classifier", "regression"}, default "regression"
    degree : int, default 3
        Polynomial degree of the classifier's features.
    C : float, default 10.0
        Inverse regularisation of the logistic regression.
    temperature : float or None
        Cost-sensitive soft labels for the classifier (None: hard best-pair labels).
    regressor : {"knn", "rbf"}, default "knn"
    n_neighbors : int, default 5
        Neighbours of the KNN error regressor.
    alpha : float, default 1e-3
        Ridge of the RBF error regressor.
    gamma : float or None
        RBF width 1 / (2 l^2) on standardised x (None: 1 / dx).
    random_state : None, int or RandomState
        Passed to ``LogisticRegression`` (its default lbfgs solver is deterministic anyway; the
        regression methods draw no random numbers).
    source : expert source or estimator, optional
        For scikit-learn's ``fit(X, y)`` (see the module docstring).
    verbose : int, default 0
        Accepted for scikit-learn's convention; this gate prints nothing.
    """

    _learns_from_errors = True

    def __init__(self, method: str = "regression", degree: int = 3, C: float = 10.0,
                 temperature: float | None = None, regressor: str = "knn", n_neighbors: int = 5,
                 alpha: float = 1e-3, gamma: float | None = None,
                 random_state: int | np.random.RandomState | None = None, source=None,
                 verbose: int = 0) -> None:
        self.source = source
        self.verbose = verbose
        self.method = method
        self.degree = degree
        self.C = C
        self.temperature = temperature
        self.regressor = regressor
        self.n_neighbors = n_neighbors
        self.alpha = alpha
        self.gamma = gamma
        self.random_state = random_state

    def _fit(self, X, W, errors):
        self._need("X (n, dx)", X, "DiscriminativeGate")
        self._need("errors (n, P) from pair_errors on the training points", errors, "DiscriminativeGate")
        if self.method == "classifier":
            self._fit_classifier(X, errors)
        elif self.method == "regression":
            self._fit_regression(X, errors)
        else:
            raise ValueError(f"method must be 'classifier' or 'regression', got {self.method!r}")

    def _fit_classifier(self, X, errors):
        degree = check_int("degree", self.degree, minimum=1)
        C = check_positive("C", self.C)
        n, P = errors.shape
        labels = np.argmin(errors, axis=1)
        self.model_ = make_pipeline(
            StandardScaler(), PolynomialFeatures(degree), StandardScaler(),
            LogisticRegression(C=C, max_iter=2000, random_state=self.random_state),
        )
        if self.temperature is None:
            if np.unique(labels).size == 1:
                self._constant = int(labels[0])
                return
            self.model_.fit(X, labels)
        else:
            tau = check_positive("temperature", self.temperature)
            logE = np.log(np.maximum(errors, 1e-300))
            s = np.exp(-(logE - logE.min(axis=1, keepdims=True)) / tau)  # (n, P)
            s /= s.sum(axis=1, keepdims=True)
            rows, cols = np.nonzero(s >= 1e-3)
            if np.unique(cols).size == 1:
                self._constant = int(cols[0])
                return
            self.model_.fit(X[rows], cols, logisticregression__sample_weight=s[rows, cols])
        self._constant = None

    def _rbf_features(self, Xs):
        # (n, m): exp(-gamma |x - c_m|^2) for centres c_m (the standardised training points)
        d2 = np.sum((Xs[:, None, :] - self._centres[None, :, :]) ** 2, axis=2)
        return np.exp(-self._gamma * d2)

    def _fit_regression(self, X, errors):
        self._mu, sd = X.mean(axis=0), X.std(axis=0)
        self._sd = np.where(sd > 0, sd, 1.0)
        Xs = (X - self._mu) / self._sd
        Y = np.log(np.maximum(errors, 1e-300))  # (n, P)
        if self.regressor == "knn":
            k = check_int("n_neighbors", self.n_neighbors, minimum=1, maximum=X.shape[0])
            self.model_ = KNeighborsRegressor(n_neighbors=k, weights="distance").fit(Xs, Y)
        elif self.regressor == "rbf":
            alpha = check_positive("alpha", self.alpha)
            self._gamma = 1.0 / X.shape[1] if self.gamma is None else check_positive("gamma", self.gamma)
            self._centres = Xs
            Phi = self._rbf_features(Xs)  # (n, n)
            self._ymean = Y.mean(axis=0)
            L = _cholesky("RBF kernel matrix + alpha I", Phi + alpha * np.eye(Phi.shape[0]))
            self._coef = solve_triangular(L.T, solve_triangular(L, Y - self._ymean, lower=True), lower=False)
            self.model_ = None
        else:
            raise ValueError(f"regressor must be 'knn' or 'rbf', got {self.regressor!r}")

    def predicted_log_errors(self, X: ArrayLike) -> np.ndarray:
        """Predicted log error of every pair (method="regression"), (n, P)."""
        X = self._check_X(X)
        if self.method != "regression":
            raise ValueError("predicted_log_errors needs method='regression'")
        Xs = (X - self._mu) / self._sd
        _check_distances(Xs, type(self).__name__)
        if self.regressor == "knn":
            return self.model_.predict(Xs)
        return self._rbf_features(Xs) @ self._coef + self._ymean

    def log_pair_proba(self, X: ArrayLike):
        X = self._check_X(X)
        if self.method == "regression":
            s = -self.predicted_log_errors(X)
            return s - logsumexp(s, axis=1, keepdims=True)
        if self._constant is not None:
            out = np.full((X.shape[0], self.n_experts_), -np.inf)
            out[:, self._constant] = 0.0
            return out
        clf = self.model_[-1]
        return _full_log_proba(self.model_.predict_proba(X), clf.classes_, self.n_experts_)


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


def _make_knn(ctx):
    return KNNGate(n_neighbors=min(int(ctx.get("knn_neighbors", 5)), int(ctx["n_train"])),
                   weights="distance")


def _make_gaussian(ctx):
    # the study's covariance prior, in the meaning the TaskMPs of the study give it
    return GaussianGate(reg_covar=float(ctx.get("reg_covar", 1e-6)),
                        standardize=bool(ctx.get("standardize", False)),
                        random_state=ctx.get("random_state"))


def _make_verified(ctx):
    inner = _make_gaussian(ctx)
    return VerifiedGate(inner, n_candidates=int(ctx.get("n_candidates", 3)), task=ctx["task"],
                        basis=ctx["basis"], criterion=ctx.get("criterion", "constraint"))


def _make_product_of_gatings(ctx):
    return ProductOfGatingsGate()


def _make_discriminative(ctx):
    return DiscriminativeGate(random_state=ctx.get("random_state"))


def _make_best_pair(ctx):
    return OracleGate(ctx["task"], ctx["basis"], criterion=ctx.get("criterion", "constraint"))

