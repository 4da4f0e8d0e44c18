"""TaskMP: a mixture of linear Gaussian experts with a Gaussian gating network, trained by EM.

Thesis Sec. 3.1-3.2 (Eq. 23-29) and the prediction rule of Sec. 3.5 (Eq. 30-32)::

    p(w | x) = sum_k p(k | x) N(w | beta_k x_b, Sigma_k)            (Eq. 23)
    p(k | x) = pi_k N(x | mu_k, G_k) / sum_j pi_j N(x | mu_j, G_j)    (Eq. 24)

with ``x_b = [x, 1]`` (bias LAST), so ``beta_k`` has shape (dim_w, dim_x + 1).

The model behind the EM of Eq. 25-29 is the *joint* generative model
``p(x, w) = sum_k pi_k N(x | mu_k, G_k) N(w | beta_k x_b, Sigma_k)``; p(w|x) of Eq. 23 is its
conditional. EM never decreases the regularised joint log-likelihood; ``docs/design.md``
("TaskMP: the estimator") gives that objective and why the thesis's Eq. 26 is not it.

This module holds the estimator. Its pieces live below it: the Gaussian helpers in
:mod:`taskmp_drake.gaussian` (``add_bias``, ``factorize``, ``gaussian_log_density``,
``logsumexp``, ``weighted_scatter``, ``gate_log_terms``, ``kmeans_responsibilities``, ... --
re-exported here, where the products and the gates have always imported them), the EM steps and
changes of variables in :mod:`taskmp_drake.taskmp_steps` and the model files in
:mod:`taskmp_drake.model_io`.
"""

import os

import numpy as np
from numpy.typing import ArrayLike
from sklearn.base import BaseEstimator
from sklearn.utils.validation import check_array, check_is_fitted, validate_data

from taskmp_drake import gaussian, model_io
from taskmp_drake._checks import (
    check_int,
    check_positive,
    check_random_state,
    check_same_length,
    check_scale,
    reject_complex,
)
from taskmp_drake.em import EMMixture
from taskmp_drake.expert_source import GaussianGatedMixture, weights_as_target
from taskmp_drake.gaussian import (LOG_2PI, add_bias, expert_log_density, factored_parameters, factorize,
                                   gate_log_relative, gate_log_terms, gaussian_log_density,
                                   gaussian_log_density_relative, kmeans_responsibilities,
                                   logsumexp, standardize_columns, weighted_scatter)
from taskmp_drake.model_io import FORMAT_NAME, FORMAT_VERSION, ModelFileError
from taskmp_drake.promp import ProMP
from taskmp_drake.taskmp_steps import (_check_fitted_parameters, _e_step_arrays, _joint_init_data,
                                       _m_step_arrays, _Projection, _Scaling, low_rank_tolerance)

# the Gaussian helpers are re-exported: the products and the gates import them from here
__all__ = ["TaskMP", "GaussianGatedMixture", "FORMAT_NAME", "FORMAT_VERSION", "INIT_PARAMS",
           "low_rank_tolerance", *gaussian.__all__]

#: initialisations of :class:`TaskMP` (besides ``warm_start``)
INIT_PARAMS = ("kmeans", "kmeans_x", "random")


class TaskMP(GaussianGatedMixture, EMMixture, BaseEstimator):
    r"""Task-dependent ProMP p(w|x): mixture of linear Gaussian experts with Gaussian gating.

    ``p(w|x) = sum_k p(k|x) N(w | beta_k x_b, Sigma_k)`` (Eq. 23) with ``x_b = [x, 1]`` and
    ``p(k|x) ∝ pi_k N(x | mu_k, G_k)`` (Eq. 24), trained by EM (Eq. 25-29).

    Parameters
    ----------
    n_components : int, default 5
        Number of experts K (1 <= K <= n_samples).
    ridge : float >= 0, default 1e-6
        Ridge A of Eq. 28 on the expert slopes; the bias (last column of ``betas_``) is not
        penalised, so the fit is equivariant under translations of x and w.
    reg_covar : float >= 0, default 1e-6
        Added to the diagonal of every gate and expert covariance, as scikit-learn's
        ``reg_covar`` (in the units EM sees; 0 lets singular data raise a ValueError).
    standardize : bool, default False
        Run EM on standardised data (x per column, w by one scalar), so that ``reg_covar`` and
        ``ridge`` are relative to the data's scale; the fit is mapped back exactly.
    tol : float >= 0, default 1e-5
        EM stops when the per-sample objective changes by less than ``tol``.
    max_iter : int >= 0, default 200
        EM iterations per initialisation (0: keep the initial M-step).
    n_init : int >= 1, default 1
        Restarts; the one with the highest final objective is kept.
    init_params : {"kmeans", "kmeans_x", "random"}, default "kmeans"
        Initial responsibilities: k-means on the standardised joint data [x, w], on x alone,
        or uniform draws normalised per row.
    warm_start : bool, default False
        Start ``fit`` from the fitted model's posteriors on the new data (one run).
    low_rank : bool or float, default True
        Fit exactly in the span of the weight vectors (numerical rank by numpy's
        ``matrix_rank`` rule for True, relative tolerance for a float in (0, 1)).
    random_state : None, int or RandomState
        Seeds the initialisation of every restart (E- and M-steps are deterministic).
    verbose : int, default 0
        1 prints one line per initialisation, 2 one per iteration.

    Attributes
    ----------
    weights_ : ndarray, shape (K,)
    gate_means_ : ndarray, shape (K, dx)
    gate_covariances_ : ndarray, shape (K, dx, dx)
    betas_ : ndarray, shape (K, dw, dx + 1)
        Expert means are ``betas_[k] @ x_b``, bias last.
    expert_covariances_ : ndarray, shape (K, dw, dw)
    n_components_, n_features_in_, n_outputs_, rank_ : int
        K after dropping dead components, dx, dw, and the dimension EM ran in.
    weight_basis_, null_variance_, weight_offset_ : ndarray, float, ndarray or None
        The span structure of a projected fit (None without the projection).
    converged_, n_iter_, lower_bound_ :
        As scikit-learn's mixtures (``lower_bound_``: final per-sample objective).
    log_likelihood_history_, q_history_ : ndarray, shape (n_iter_ + 1,)
        The tracked objective and the thesis's Eq. 26. The objective never decreases, in float64
        up to round-off when reg_covar >= 1e-10 times the largest variance EM sees.

    Notes
    -----
    The tracked objective, the priors behind ``reg_covar`` and ``ridge``, the initialisation,
    the exact projection and the degenerate cases are explained in ``docs/design.md``
    ("TaskMP: the estimator"). Dead components are dropped, never re-seeded.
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
        return weights_as_target(super().__sklearn_tags__())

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
        """Index k_best (n,) of the expert with the highest gate for every row of X (n, dx) (Eq. 30)."""
        return np.argmax(self.log_gating_proba(X), axis=1)

    # ---------------------------------------------------------------------------------------
    # prediction
    # ---------------------------------------------------------------------------------------
    def expert_means(self, X: ArrayLike) -> np.ndarray:
        """Every expert's mean beta_k x_b: X (n, dx) -> (n, K, dw)."""
        X = self._check_X(X)
        K, dw, dxb = self.betas_.shape
        # (n, K*dw) = x_b (n, dx+1) @ betas reshaped (dx+1, K*dw)
        return (add_bias(X) @ self.betas_.reshape(K * dw, dxb).T).reshape(X.shape[0], K, dw)

    def predict(self, X: ArrayLike) -> np.ndarray:
        """Best-expert mean w_new = beta_kbest x_b (Eq. 30-32): X (n, dx) -> (n, dw)."""
        X = self._check_X(X)
        k = np.argmax(self._log_gate_relative(X), axis=1)
        # (n, dw) = betas[k_n] (n, dw, dx+1) . x_bn (n, dx+1)
        return self._out(np.einsum("ndi,ni->nd", self.betas_[k], add_bias(X)))

    def predict_proba(self, X: ArrayLike) -> np.ndarray:
        """Gate probabilities p(k|x) (n, K) (Eq. 24), as ``GaussianMixture.predict_proba``; rows sum to one."""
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
        """Mean of the full mixture, E[w|x] = sum_k p(k|x) beta_k x_b: X (n, dx) -> (n, dw)."""
        X = self._check_X(X)
        gate = self.gating_proba(X)
        K, dw, dxb = self.betas_.shape
        # (n, K*(dx+1)): gate_nk * x_bn,i -- then one matmul with betas as (K*(dx+1), dw)
        gx = (gate[:, :, None] * add_bias(X)[:, None, :]).reshape(X.shape[0], K * dxb)
        return self._out(gx @ self.betas_.transpose(0, 2, 1).reshape(K * dxb, dw))

    def sample(self, X: ArrayLike, random_state: int | np.random.RandomState | None = None) -> np.ndarray:
        """Draw one w ~ p(w|x) (n, dw) per row of X (n, dx): a component from the gate, then its expert.

        ``random_state`` (None, int or RandomState) seeds the draws.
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
        """Per-sample conditional log-density log p(w_n | x_n) (n,) (Eq. 23), X (n, dx), W (n, dw)."""
        X, W = self._check_XW(X, W, "W")
        lj = self._log_gate_relative(X)
        log_gate = lj - logsumexp(lj, axis=1, keepdims=True)
        log_exp = expert_log_density(add_bias(X), W, self.betas_, self._expert_prec)
        return logsumexp(log_gate + log_exp, axis=1)

    def joint_log_likelihood(self, X: ArrayLike, W: ArrayLike) -> np.ndarray:
        """Per-sample log p(x_n, w_n) (n,) of the joint generative model EM maximises."""
        X, W = self._check_XW(X, W, "W")
        lj = self._log_gate_joint(X)
        log_exp = expert_log_density(add_bias(X), W, self.betas_, self._expert_prec)
        return logsumexp(lj + log_exp, axis=1)

    def objective(self, X: ArrayLike, W: ArrayLike) -> float:
        """The per-sample objective ``fit`` tracks (``docs/design.md``), at the fitted parameters.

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
            model_io.install_parameters(model, arrays, K, gm.shape[1], be.shape[1])
        except ModelFileError as exc:
            raise ValueError(str(exc)) from None
        model.converged_, model.n_iter_ = False, 0
        model.log_likelihood_history_ = np.empty(0)
        model.q_history_ = np.empty(0)
        model.lower_bound_ = np.nan
        model.rank_ = be.shape[1]
        model._y_1d = False
        return model

    # ---------------------------------------------------------------------------------------
    # persistence (taskmp_drake.model_io)
    # ---------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike):
        """Save the fitted model as a versioned ``.npz`` file (no pickle), atomically.

        The format (a JSON header with a SHA-256 content hash, float64 arrays) is documented in
        :func:`taskmp_drake.model_io.save_model`.

        Parameters
        ----------
        path : str or path-like
            Written exactly as given (no ``.npz`` suffix is added).
        """
        model_io.save_model(self, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "TaskMP":
        """Load a model written by :meth:`save`, checking everything it reads.

        Raises a ValueError naming the file and the problem (:func:`taskmp_drake.model_io.load_model`).
        """
        return model_io.load_model(cls, path)
