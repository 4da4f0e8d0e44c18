"""Learned gates: they choose from x alone (own gatings, re-learned Gaussian, KNN, discriminative)."""

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import solve_triangular
from scipy.optimize import linear_sum_assignment
from sklearn.linear_model import LogisticRegression
from sklearn.neighbors import KNeighborsClassifier, KNeighborsRegressor
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import PolynomialFeatures, StandardScaler
from taskmp_drake._checks import check_int, check_positive
from taskmp_drake._checks import cholesky as _cholesky
from taskmp_drake.em import EMMixture
from taskmp_drake.taskmp import (factorize, gate_log_relative, gate_log_terms, kmeans_responsibilities,
                                 logsumexp, standardize_columns, weighted_scatter)
from taskmp_drake.gates.base import _Gate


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
