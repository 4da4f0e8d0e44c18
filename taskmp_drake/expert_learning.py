"""Expert learning of the product of mixtures (thesis Sec. 5, Eq. 43-56): :class:`ProductOfMixtures`.

Model (Eq. 47-50). One Gaussian gating network over the P = I*J expert pairs and two expert sets
whose means both read the *main* task x (x_b = [x, 1], bias last)::

    p(w | x)       = sum_k p(k | x) N(w | mu_k(x), Sigma_k),     k = i * J + j  (C order)
    p(k | x)       ∝ pi_k N(x | m_k, G_k)                                      (Eq. 50)
    mu_1i(x) = beta_1i x_b,  mu_2j(x) = beta_2j x_b                             (Eq. 49)
    N(w|mu_1i,S_1i) N(w|mu_2j,S_2j) / N(mu_1i|mu_2j,S_1i+S_2j) = N(w|mu_k(x), Sigma_k)   (Eq. 48)

with Sigma_k = (S_1i^-1 + S_2j^-1)^-1 and mu_k(x) = Sigma_k (S_1i^-1 beta_1i + S_2j^-1 beta_2j) x_b,
evaluated in precision form.

Training: EM on the shared driver (:mod:`taskmp_drake.em`). E-step = pair responsibilities
(Eq. 43) in log space; gating M-step in closed form (Eq. 45-46); expert M-step =
:func:`taskmp_drake.expert_mstep.solve_expert_mstep`, which only accepts a step that raises the
regularised l2. The start (the naive split-mode product with a re-learned Gaussian gate, embedded
exactly in the main-task parametrisation) and the weight projection are in
:mod:`taskmp_drake.expert_init`. The tracked, monotone objective, the projections (``pca``,
``low_rank``) and why the own gating can miss the best pair are explained in ``docs/design.md``
("Expert learning (Sec. 5)"). Every public method takes and returns full-space W.
"""

import numbers
import warnings

import numpy as np
from sklearn.base import BaseEstimator
from sklearn.utils.validation import check_is_fitted, validate_data

from taskmp_drake._checks import (LOG_2PI, as_float_array, check_int, check_positive,
                                  check_random_state, check_same_length)
from taskmp_drake.em import EMMixture
from taskmp_drake.expert_init import (WeightProjection, check_n_components, embed_initial_product,
                                      embed_product, gate_parameters, initial_product)
from taskmp_drake.expert_mstep import (SOLVERS, ExpertParams, check_mstep_memory, expert_objective,
                                       solve_expert_mstep, sufficient_statistics)
from taskmp_drake.expert_source import GaussianGatedMixture, PairExperts, pair_tuples
from taskmp_drake.gaussian import add_bias, expert_log_density, factorize, logsumexp
from taskmp_drake.taskmp import TaskMP
from taskmp_drake.taskmp_steps import low_rank_tolerance

__all__ = ["ProductOfMixtures", "embed_product"]

#: floor of the denominator of ``beta_dependence``'s shares (all-zero slopes give shares 0, not NaN)
SHARE_FLOOR = 1e-300


class ProductOfMixtures(PairExperts, GaussianGatedMixture, EMMixture, BaseEstimator):
    r"""Jointly learned product of two mixtures of linear Gaussian experts (thesis Sec. 5).

    ``p(w|x) = sum_ij p(k_ij|x) N(w | mu_ij(x), Sigma_ij)``: one Gaussian gating over the I*J
    pairs and the normalised products of two expert sets that both read the main task x (the
    model in the module docstring; the monotone objective in ``docs/design.md``).

    Parameters
    ----------
    n_components : int or (int, int), default (3, 3)
        (I, J) experts per set; an int means I = J.
    solver : {"convex", "cholesky", "lbfgs", "lbfgs-fd"}, default "convex"
        Expert M-step solver of :func:`~taskmp_drake.expert_mstep.solve_expert_mstep`.
    max_iter : int >= 0, default 20
        EM iterations (0: the initialisation itself).
    tol : float >= 0, default 1e-4
        EM stops when the per-sample objective changes by less than ``tol``.
    reg : float >= 0, default 1e-6
        Expert regulariser (a variance in w units, in the coordinates the model works in).
    reg_covar : float >= 0, default 1e-6
        Covariance regulariser of the initial TaskMPs and their re-learned Gaussian gate.
    wishart_scale : float >= 0, default 1e-6
        Gate covariance prior G_k = (S_k + c I) / N_k with c = wishart_scale * n / P.
    pca : None, "rank" or int, default "rank"
        Weight space the model works in: the lossless span of the centred data (``"rank"``),
        the full space (None) or that many principal directions.
    low_rank : bool or float, default True
        With ``pca=None``: fit exactly in the span at the numerical rank (as ``TaskMP``).
    split_columns : sequence of two column selectors, optional
        Columns of X the two initial TaskMPs read; default: the first half and the rest.
    init_kwargs, gate_kwargs, mstep_options : dict, optional
        Extra keyword arguments of the initial TaskMPs, of their re-learned
        :class:`~taskmp_drake.gates.GaussianGate` and of ``solve_expert_mstep``.
    random_state : None, int or RandomState
        Seeds the initial TaskMPs and gate (EM itself is deterministic).
    verbose : int, default 0
        1: one line per fit, 2: one per EM iteration.

    Attributes
    ----------
    experts_ : ExpertParams
        Both expert sets in the model's coordinates (dimension p = ``n_dims_``).
    weights_, gate_means_, gate_covariances_ : ndarray, shapes (P,), (P, dx), (P, dx, dx)
        The Gaussian gating (weight 0 for dead pairs).
    pair_betas_, pair_covariances_ : ndarray, shapes (P, p, dx + 1), (P, p, p)
        mu_k(x) = pair_betas_[k] @ x_b and Sigma_k (model coordinates).
    n_components_, n_features_in_, n_outputs_, n_dims_ :
        (I, J), dx, the full dw and p.
    pca_components_, pca_mean_, null_variance_, pca_reconstruction_error_ :
        The projection (``null_variance_`` = reg for a span fit, else None).
    init_product_, init_gate_, initial_experts_, initial_gate_params_ :
        The starting point (see :meth:`initialization`).
    log_likelihood_history_, conditional_log_likelihood_history_, q_history_ : ndarray
        Per sample after the initialisation and every iteration: the tracked objective, the
        mean log p(w|x), the thesis's Eq. 52 (not guaranteed monotone).
    mstep_history_ : list of dict
        Per iteration: ``l2_before``, ``l2_after``, ``l2_trace``, ``accepted``, ``reason``,
        ``status``, ``time``.
    iteration_times_ : ndarray, shape (n_iter_,)
    converged_, n_iter_, lower_bound_ :
        As scikit-learn's mixtures.

    Notes
    -----
    The objective EM increases, the projections and the failure handling are explained in
    ``docs/design.md`` ("Expert learning (Sec. 5)"). A failing expert M-step keeps the previous
    experts (RuntimeWarning, ``accepted=False``); parameters are checked finite every iteration.
    """

    #: a gate over I*J pairs often loses a few; that is the model's normal behaviour, not a warning
    _em_warn_dead = False

    def __init__(
        self,
        n_components=(3, 3),
        solver="convex",
        max_iter=20,
        tol=1e-4,
        reg=1e-6,
        reg_covar=1e-6,
        wishart_scale=1e-6,
        pca="rank",
        low_rank=True,
        split_columns=None,
        init_kwargs=None,
        gate_kwargs=None,
        mstep_options=None,
        random_state=None,
        verbose=0,
    ):
        self.n_components = n_components
        self.solver = solver
        self.max_iter = max_iter
        self.tol = tol
        self.reg = reg
        self.reg_covar = reg_covar
        self.wishart_scale = wishart_scale
        self.pca = pca
        self.low_rank = low_rank
        self.split_columns = split_columns
        self.init_kwargs = init_kwargs
        self.gate_kwargs = gate_kwargs
        self.mstep_options = mstep_options
        self.random_state = random_state
        self.verbose = verbose

    # ---------------------------------------------------------------------------------------
    # parameters
    # ---------------------------------------------------------------------------------------
    def _check_params(self, n, dx):
        I, J = check_n_components(self.n_components)
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        check_int("max_iter", self.max_iter, minimum=0)
        check_positive("tol", self.tol, allow_zero=True)
        check_positive("reg", self.reg, allow_zero=True)
        check_positive("reg_covar", self.reg_covar, allow_zero=True)
        check_positive("wishart_scale", self.wishart_scale, allow_zero=True)
        check_int("verbose", self.verbose, minimum=0)
        if self.pca is not None and not isinstance(self.pca, (str, numbers.Integral)):
            raise TypeError(f"pca must be None, 'rank' or a positive int, got {self.pca!r}")
        low_rank_tolerance(self.low_rank)  # validates
        for name in ("init_kwargs", "gate_kwargs", "mstep_options"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, dict):
                raise TypeError(f"{name} must be a dict or None, got {type(value).__name__}")
        if max(I, J) > n:
            raise ValueError(f"n_components {(I, J)} must not exceed the number of samples {n}")
        if self.split_columns is None:
            if dx < 2:
                raise ValueError(f"the main task needs dx >= 2 columns to split into two sub-tasks, "
                                 f"got n_features = {dx}")
            half = dx // 2
            split = [list(range(half)), list(range(half, dx))]
        else:
            split = list(self.split_columns)
            if len(split) != 2:
                raise ValueError(f"split_columns must hold two column selectors, got {len(split)}")
        return I, J, split

    # ---------------------------------------------------------------------------------------
    # fitting
    # ---------------------------------------------------------------------------------------
    def fit(self, X, y, init=None):
        """Fit by EM from the naive split-mode product with its re-learned Gaussian gating.

        EM runs on the package's shared driver (:class:`taskmp_drake.em.EMMixture`: one loop,
        stopping rule, dead-pair rule and ``ConvergenceWarning``); this class supplies the E-step
        and the two M-steps.

        Parameters
        ----------
        X : array_like, shape (n, dx)
            Main task.
        y : array_like, shape (n, dw)
            Weights (full space; projected internally when ``pca`` is set).
        init : None, ProductTaskMP or (ProductTaskMP, gate), optional
            A fitted naive product to start from instead of ``fit_split`` (it must work in the
            model's coordinates: dw without PCA, the PCA dimension with it), and optionally its
            gate (with ``weights_``, ``means_``, ``covariances_`` over its pairs); without a gate,
            a GaussianGate is re-learned on it.

        Returns
        -------
        self
        """
        X, W = TaskMP._validate_fit_data(self, X, y)
        n, dx = X.shape
        I, J, split = self._check_params(n, dx)
        P = I * J
        # pca=None with low_rank: the exact span projection (needs reg > 0: the null directions
        # get variance reg; an explicit init works in the space it was fitted in)
        rtol = (low_rank_tolerance(self.low_rank)
                if self.pca is None and init is None and float(self.reg) > 0 else None)
        proj = WeightProjection(W, self.pca, rtol)
        Z = proj.forward(W)
        recon = proj.backward(Z)
        denom = np.linalg.norm(W - W.mean(axis=0))
        self.pca_reconstruction_error_ = float(np.linalg.norm(W - recon) / denom) if denom > 0 else 0.0
        self._proj = proj
        self.pca_components_ = proj.components
        self.pca_mean_ = proj.mean
        self.pca_singular_values_ = proj.singular_values
        self.n_features_in_ = dx
        self.n_outputs_ = W.shape[1]
        self.n_dims_ = proj.dim
        self.null_variance_ = float(self.reg) if proj.span else None
        self.n_components_ = (I, J)
        if self.max_iter > 0:  # refuse before any fitting if one M-step cannot fit in memory
            mopts = self.mstep_options or {}
            check_mstep_memory(self.solver, (I, J, proj.dim, dx + 1), mopts.get("max_memory"),
                               backend=mopts.get("backend", "auto"),
                               full_triangle=bool(mopts.get("full_triangle", False)))
        self.x_scale_ = X.std(axis=0)

        rng = check_random_state(self.random_state)
        product, gate = initial_product(self, X, Z, init, split, (I, J), rng)
        experts = embed_initial_product(product, self.n_dims_, dx, (I, J), self.pca)
        gate_params = gate_parameters(gate, P, dx)
        self.init_product_ = product
        self.init_gate_ = gate
        self.initial_experts_ = experts
        self.initial_gate_params_ = gate_params
        self._c = float(self.wishart_scale) * n / P
        result = self._run_em((X, Z), None, n_init=1)
        # the span fit's full-space objective: each of the dw - p null directions adds
        # log N(0 | 0, reg) - 1/2 (its regulariser term -reg/2 * 1/reg) to every pair alike
        n_null = W.shape[1] - proj.dim if proj.span else 0
        c_null = -0.5 * n_null * (LOG_2PI + np.log(self.reg)) if n_null else 0.0
        self._store_em_result(result, c_null - 0.5 * n_null,
                              {"q": c_null, "conditional_log_likelihood": c_null})
        self._set(*result.params)
        self.mstep_history_ = self._mstep_log
        self.iteration_times_ = np.asarray(result.times, dtype=float)
        return self

    # ---------------------------------------------------------------------------------------
    # EM on the shared driver (taskmp_drake.em): hooks
    # ---------------------------------------------------------------------------------------
    def _em_initial_resp(self, data, seed):
        """Responsibilities of the initialisation (the embedded naive product with its gate)."""
        self._set(self.initial_experts_, self.initial_gate_params_)
        return self._e_step(data, (self.initial_experts_, self.initial_gate_params_), None)[1]

    def _m_step(self, data, resp, alive, previous):
        """Gate M-step (closed form) and expert M-step (``solve_expert_mstep``).

        The first call of a run (``previous`` None) returns the initialisation itself: the
        starting point of expert learning is the naive product, not an M-step from its
        responsibilities, so the first history entry is the initialisation's objective.
        """
        if previous is None:
            self._mstep_log = []
            return self.initial_experts_, self.initial_gate_params_
        X, Z = data
        n = X.shape[0]
        I, J = self.n_components_
        experts, gate_params = previous
        gate_params = self._gate_m_step(X, resp, alive, gate_params)
        gamma = resp.reshape(n, I, J)
        stats = sufficient_statistics(X, Z, gamma)
        opts = dict(self.mstep_options or {})
        try:
            new_experts, info = solve_expert_mstep(
                X, Z, gamma, experts, solver=self.solver, reg=self.reg, stats=stats, **opts
            )
        except (RuntimeError, np.linalg.LinAlgError) as exc:
            warnings.warn(f"expert M-step solver failed ({exc}); keeping the previous experts",
                          RuntimeWarning, stacklevel=4)
            new_experts = experts
            l2 = expert_objective(experts, stats, self.reg)
            info = dict(solver=self.solver, l2_before=l2, l2_after=l2, l2_trace=[], accepted=False,
                        reason="solver raised", status=str(exc), time=np.nan, details={})
        self._mstep_log.append({k: info.get(k) for k in (
            "l2_before", "l2_after", "l2_trace", "accepted", "reason", "status", "time")})
        if self.verbose >= 2:
            print(f"  expert M-step l2 {info['l2_before']:.6g} -> {info['l2_after']:.6g} "
                  f"({info['reason']}, {info.get('time', np.nan):.2f} s)")
        return new_experts, gate_params

    def _e_step(self, data, params, alive):
        """Objective L, responsibilities (n, P) and extras (thesis Q, mean log p(w|x))."""
        X, Z = data
        self._set(*params)
        obj, q, cond, log_resp = self._e_step_values(X, Z)
        return obj, np.exp(log_resp), {"q": q, "conditional_log_likelihood": cond}

    def _set(self, experts, gate_params):
        """Install parameters and the pair Gaussians derived from them (raises if not finite/PD)."""
        weights, means, covs = gate_params
        for name, arr in (("gate weights", weights), ("gate means", means), ("gate covariances", covs)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} became non-finite; check the data and wishart_scale")
        pair_betas, pair_covs = experts.pair_gaussians()  # (I, J, p, dx+1), (I, J, p, p)
        P = self.n_experts
        pair_betas = pair_betas.reshape(P, *pair_betas.shape[2:])
        pair_covs = pair_covs.reshape(P, *pair_covs.shape[2:])
        if not (np.all(np.isfinite(pair_betas)) and np.all(np.isfinite(pair_covs))):
            raise ValueError("pair parameters became non-finite")
        _, gate_prec = factorize("gate covariance", covs)
        _, pair_prec = factorize("pair covariance", pair_covs)
        self.experts_, self.weights_, self.gate_means_, self.gate_covariances_ = experts, weights, means, covs
        self.pair_betas_, self.pair_covariances_ = pair_betas, pair_covs
        self._gate_prec, self._pair_prec = gate_prec, pair_prec

    # ---------------------------------------------------------------------------------------
    # EM steps
    # ---------------------------------------------------------------------------------------
    def _e_step_values(self, X, Z):
        """Objective L, thesis Q, mean conditional log-likelihood and log responsibilities (n, P)."""
        n = X.shape[0]
        log_gate_joint = self._log_gate_joint(X)  # (n, P)
        log_exp = expert_log_density(add_bias(X), Z, self.pair_betas_, self._pair_prec)  # (n, P)
        # tr Sigma_k^-1 = ||L_k^-1||_F^2 : (P,)
        tr_prec = np.sum(self._pair_prec**2, axis=(1, 2))
        log_joint = log_gate_joint + log_exp - 0.5 * self.reg * tr_prec[None, :]
        log_norm = logsumexp(log_joint, axis=1)  # (n,)
        log_resp = log_joint - log_norm[:, None]
        alive = self.weights_ > 0
        gate_prior = -0.5 * self._c * float(np.sum(self._gate_prec[alive] ** 2))
        obj = (float(log_norm.sum()) + gate_prior) / n
        log_cond_gate = log_gate_joint - logsumexp(log_gate_joint, axis=1, keepdims=True)
        resp = np.exp(log_resp)
        q = float(np.sum(resp[:, alive] * (log_cond_gate + log_exp)[:, alive])) / n
        cond = float(np.mean(logsumexp(log_cond_gate + log_exp, axis=1)))
        if not np.isfinite(obj):
            raise ValueError(f"EM produced a non-finite objective ({obj}); check the data")
        return obj, q, cond, log_resp

    def _gate_m_step(self, X, resp, alive, previous):
        """Closed-form gating M-step (Eq. 45-46) with the gate prior; dead pairs keep old m_k, G_k.

        Parameters
        ----------
        X : ndarray, shape (n, dx)
        resp : ndarray, shape (n, P)
        alive : ndarray of bool, shape (P,)
            Pairs alive by the driver's dead-component rule (``taskmp_drake.em.MIN_COUNT``).
        previous : tuple (weights (P,), means (P, dx), covariances (P, dx, dx))

        Returns
        -------
        tuple (weights (P,), means (P, dx), covariances (P, dx, dx))
        """
        _, old_means, old_covs = previous
        dx = X.shape[1]
        Nk = resp.sum(axis=0)  # (P,)
        alive = np.asarray(alive, dtype=bool) & (Nk > 0)
        weights = np.where(alive, Nk, 0.0)
        weights = weights / weights.sum()
        Na = Nk[alive]
        ra = resp[:, alive]
        means = old_means.copy()
        covs = old_covs.copy()
        m = (ra.T @ X) / Na[:, None]  # (A, dx)
        diff = X[None, :, :] - m[:, None, :]  # (A, n, dx)
        # (A, dx, dx) = sum_n gamma_nk d_kn d_kn^T
        S = (diff * ra.T[:, :, None]).transpose(0, 2, 1) @ diff
        means[alive] = m
        covs[alive] = (S + self._c * np.eye(dx)) / Na[:, None, None]
        return weights, means, 0.5 * (covs + np.swapaxes(covs, 1, 2))

    # ---------------------------------------------------------------------------------------
    # input checks
    # ---------------------------------------------------------------------------------------
    def _check_X(self, X):
        # validate_data already returns a finite 2-D float64 array (complex input refused)
        check_is_fitted(self, "experts_")
        return validate_data(self, X, reset=False, dtype=np.float64)

    def _check_XW(self, X, W):
        X = self._check_X(X)
        W = as_float_array("W", W, ndim=(1, 2))
        W = W[:, None] if W.ndim == 1 else W  # one weight (scikit-learn's 1-D y)
        if W.shape[1] != self.n_outputs_:
            raise ValueError(f"W must have shape (n, {self.n_outputs_}), got {W.shape}")
        check_same_length(X=X, W=W)
        return X, W

    # ---------------------------------------------------------------------------------------
    # expert source interface (for taskmp_drake.gates) and prediction
    # ---------------------------------------------------------------------------------------
    @property
    def n_weights(self):
        """Full weight dimension dw (expert-source interface)."""
        return self.n_outputs_

    @property
    def pair_tuples_(self):
        """(P, 2) int: (i, j) of every flattened pair index k = i * J + j."""
        return pair_tuples(self.n_components_)

    def _mean_maps(self, X):
        # PairExperts: mu_k(x) = pair_betas_[k] @ x_b in the model's coordinates, mapped back
        return self.pair_betas_, add_bias(self._check_X(X)), self._proj.backward

    def project(self, W):
        """Full-space weights (n, dw) -> the model's coordinates (n, n_dims_) (identity without PCA)."""
        check_is_fitted(self, "experts_")
        W = as_float_array("W", W, ndim=2, shape=(None, self.n_outputs_))
        return self._proj.forward(W)

    def pair_responsibilities(self, X, W):
        """Posterior of the pairs (the E-step of :meth:`fit`), shape (n, I, J).

        Includes the expert regulariser's factor exp(-reg/2 tr Sigma_k^-1), as the E-step does, so
        these are the gamma of the next expert M-step.
        """
        X, W = self._check_XW(X, W)
        log_resp = self._e_step_values(X, self._proj.forward(W))[3]
        return np.exp(log_resp).reshape(len(X), *self.n_components_)

    def expert_log_prob(self, X, W):
        """log N(w_n | mu_k(x_n), Sigma_k) for every point and pair (model coordinates of W).

        Parameters
        ----------
        X : array_like, shape (n, dx)
        W : array_like, shape (n, dw)
            Full-space weights (projected when ``pca`` is set: the density of the projection).

        Returns
        -------
        log_prob : ndarray, shape (n, P)
        """
        X, W = self._check_XW(X, W)
        Z = self._proj.forward(W)
        out = expert_log_density(add_bias(X), Z, self.pair_betas_, self._pair_prec)
        nu = getattr(self, "null_variance_", None)
        if nu is not None:  # span fit: the full-space density, N(0, nu) on the null directions
            resid = W - self._proj.backward(Z)  # (n, dw), orthogonal to the span
            n_null = self.n_outputs_ - self.n_dims_
            out = out - 0.5 * (n_null * (LOG_2PI + np.log(nu)) + np.sum(resid**2, axis=1) / nu)[:, None]
        return out

    def full_experts(self):
        """The expert parameters in the full weight space (dw), mapped back exactly.

        Span fit (``null_variance_`` set): factor betas V beta + mean (bias column) and factor
        covariances V S V^T + 2 nu (I - V V^T), so that every pair has mean V mu + mean and
        covariance V Sigma V^T + nu (I - V V^T) -- the unprojected model's optimum (the data are
        constant on the null directions, which the M-step fits with variance nu = reg in every
        pair; the split nu/2 + nu/2 of that precision between the factors is one of the
        equivalent gauges). Without a projection: ``experts_`` itself. With ``pca`` (lossy or
        ``"rank"``): refused, the model has no full-space covariance.

        Returns
        -------
        ExpertParams
            betas (I|J, dw, dx + 1), covariances (I|J, dw, dw).
        """
        check_is_fitted(self, "experts_")
        if self._proj.components is None:
            return self.experts_
        if self.null_variance_ is None:
            raise ValueError("with pca set the model has no full-space covariances; use pca=None "
                             "(the exact span fit) for them")
        V = self._proj.components
        null = 2.0 * self.null_variance_ * (np.eye(V.shape[0]) - V @ V.T)
        out = []
        for beta, cov in ((self.experts_.betas1, self.experts_.covs1),
                          (self.experts_.betas2, self.experts_.covs2)):
            b = V[None] @ beta  # (K, dw, dx+1)
            b[:, :, -1] += self._proj.mean
            out += [b, V[None] @ cov @ V.T[None] + null[None]]
        return ExpertParams(*out)

    def full_pair_gaussians(self):
        """Pair regression matrices (P, dw, dx + 1) and covariances (P, dw, dw) in the full space.

        The pairs of :meth:`full_experts` (computed from the model-coordinate pairs, O(dw^2) per
        pair): mean V mu_k(x) + mean, covariance V Sigma_k V^T + nu (I - V V^T).
        """
        check_is_fitted(self, "experts_")
        if self._proj.components is None:
            return self.pair_betas_, self.pair_covariances_
        self.full_experts()  # refuses the lossy projections
        V = self._proj.components
        betas = V[None] @ self.pair_betas_
        betas[:, :, -1] += self._proj.mean
        covs = V[None] @ self.pair_covariances_ @ V.T[None]
        covs = covs + self.null_variance_ * (np.eye(V.shape[0]) - V @ V.T)[None]
        return betas, 0.5 * (covs + np.swapaxes(covs, 1, 2))

    # ---------------------------------------------------------------------------------------
    # analysis
    # ---------------------------------------------------------------------------------------
    def initialization(self):
        """The starting model (the embedded naive product with its gate) as a new object.

        Returns
        -------
        ProductOfMixtures
            Same settings, parameters ``initial_experts_`` / ``initial_gate_params_``,
            ``max_iter`` reported as 0, no history beyond its first entry.
        """
        check_is_fitted(self, "experts_")
        new = self.__class__(**self.get_params())
        for key in ("_proj", "pca_components_", "pca_mean_", "pca_singular_values_",
                    "pca_reconstruction_error_", "n_features_in_", "n_outputs_", "n_dims_",
                    "n_components_", "x_scale_", "null_variance_", "init_product_", "init_gate_",
                    "initial_experts_", "initial_gate_params_", "_c"):
            setattr(new, key, getattr(self, key))
        new._set(self.initial_experts_, self.initial_gate_params_)
        new.log_likelihood_history_ = self.log_likelihood_history_[:1].copy()
        new.q_history_ = self.q_history_[:1].copy()
        new.conditional_log_likelihood_history_ = self.conditional_log_likelihood_history_[:1].copy()
        new.mstep_history_ = []
        new.iteration_times_ = np.zeros(0)
        new.converged_ = False
        new.n_iter_ = 0
        new.lower_bound_ = float(self.log_likelihood_history_[0])
        return new

    def beta_dependence(self):
        """How strongly each expert set depends on each task dimension.

        Two measures per set s and task dimension d, both scaled by the training std of x_d (so
        they are sensitivities of the mean, in w units per std of x_d):

        - ``"beta"``: ||beta_sk[:, d]|| * std(x_d) for every expert k of the set, the direct
          reading the issue asks for. Note that the split of a pair between its two factors is
          not identified (``expert_mstep`` docstring): (P_1i + C, P_2j - C, H_1i + D, H_2j - D)
          give the same pairs, so this raw reading also reflects the gauge the solver picked.
        - ``"info_spread"``: column norms of the within-set centred information matrices
          H_sk - mean_k H_sk (H = Sigma^-1 beta), times std(x_d) -- invariant under that gauge.
        - ``"share"``: per set, the fraction of sum_k ``beta`` on each dimension, (dx,) each;
          ``"info_share"`` the same for ``info_spread``.

        For the split initialisation set 1 has share (1, 0) and set 2 (0, 1) exactly (Task1:
        y_11 vs y_ee); a learned task decomposition would keep a clear split.

        Returns
        -------
        dict
            ``"beta"``: (beta1 (I, dx), beta2 (J, dx)); ``"info_spread"``: ((I, dx), (J, dx));
            ``"share"``: ((dx,), (dx,)); ``"info_share"``: ((dx,), (dx,)).
        """
        check_is_fitted(self, "experts_")
        dx = self.n_features_in_
        scale = self.x_scale_
        p1, h1, p2, h2 = self.experts_.to_natural()
        out = {"beta": [], "info_spread": [], "share": [], "info_share": []}
        for betas, info in ((self.experts_.betas1, h1), (self.experts_.betas2, h2)):
            # (K, dx): column norms of the slopes (orthonormal PCA keeps them)
            b = np.linalg.norm(betas[:, :, :dx], axis=1) * scale[None, :]
            centred = info - info.mean(axis=0, keepdims=True)
            h = np.linalg.norm(centred[:, :, :dx], axis=1) * scale[None, :]
            out["beta"].append(b)
            out["info_spread"].append(h)
            out["share"].append(b.sum(0) / max(b.sum(), SHARE_FLOOR))
            out["info_share"].append(h.sum(0) / max(h.sum(), SHARE_FLOOR))
        return {k: tuple(v) for k, v in out.items()}
