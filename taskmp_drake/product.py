"""Products of TaskMPs (Sec. 4.1): every tuple of experts becomes one Gaussian in precision form.

For M fitted TaskMPs (factors), factor m sees its own columns x_m of the main task x and has K_m
linear Gaussian experts N(w | beta_mk [x_m, 1], Sigma_mk). A *pair* (for M > 2 a tuple)
t = (i_1, ..., i_M) combines one expert of every factor. Its normalised product (Eq. 38-41, 44)

    prod_m N(w | mu_m(x), Sigma_m) / Z_t(x) = N(w | mu_t(x), Sigma_t)

is a plain Gaussian with precision P_t = sum_m Sigma_m^-1 (independent of x), information mean
h_t(x) = sum_m Sigma_m^-1 mu_m(x) and mean mu_t(x) = P_t^-1 h_t(x). For M = 2 this is exactly the
thesis's Sigma_ij = (Sigma_1i^-1 + Sigma_2j^-1)^-1, mu_ij = Sigma_ij (Sigma_1i^-1 beta_1i x1_b +
Sigma_2j^-1 beta_2j x2_b) and Z_ij = N(mu_1i | mu_2j, Sigma_1i + Sigma_2j). The general M costs the
same as M = 2 (precisions just add), so tuples are supported; the number of tuples prod_m K_m is
what grows.

The normaliser of M Gaussians is

    log Z_t(x) = -(M-1) dw/2 log 2 pi - 1/2 sum_m log det Sigma_m + 1/2 log det Sigma_t
                 - 1/2 sum_m (mu_m - mu_t)^T Sigma_m^-1 (mu_m - mu_t),

a sum of non-negative quadratic terms (no cancellation); for M = 2 it equals
log N(mu_1 | mu_2, Sigma_1 + Sigma_2). Since mu_m and mu_t are linear in the stacked design vector
z = [x_1, 1, x_2, 1, ...] (dz = sum_m (dx_m + 1)), every x-independent part is precomputed once:
mu_t(x) = B_t z and L_m^-1 (mu_m - mu_t) = R_tm z.

Pair (tuple) index: tuples are flattened in C order, k = np.ravel_multi_index((i_1, ..., i_M),
(K_1, ..., K_M)); for two factors k = i * K2 + j. ``pair_tuples_[k]`` gives the tuple back.

Training the factors:

- ``ProductTaskMP(factors, split=...).fit()`` -- the product of given fitted factors (nothing is
  trained; ``fit`` only combines them).
- ``ProductTaskMP(n_components=..., split=..., taskmp_params=...).fit(X, y)`` (or the class method
  ``ProductTaskMP.fit_split(X, W, n_components, split)``) -- every factor is fitted on the *same*
  main-task demonstrations (X, W), each on its own column(s) of X (Task1: y_11 and y_ee).
- ``ProductTaskMP.fit_independent((X1, W1), (X2, W2), n_components=...)`` -- each factor is fitted
  on demonstrations of its own sub-task (Task1 sub-task datasets "task1-y11", "task1-yee").

Gates (which pair to use for an x) live in ``taskmp_drake.gates``; ``ProductTaskMP`` is an
"expert source" for them (``n_experts``, ``n_features_in_``, ``expert_means``,
``expert_log_prob``, ``log_gating_proba``).

``ProductTaskMP`` follows scikit-learn's conventions: ``__init__`` only stores its parameters
(``get_params`` / ``set_params`` / ``clone`` work), everything fitted ends in ``_`` and is set by
``fit``, and scikit-learn's estimator checks pass (``tests/test_sklearn_checks.py``).
"""

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import solve_triangular
from sklearn.base import BaseEstimator
from sklearn.utils.validation import check_is_fitted, validate_data

from taskmp_drake._checks import as_float_array, check_int, check_random_state, check_same_length
from taskmp_drake._checks import cholesky as _cholesky
from taskmp_drake.expert_source import PairExperts, check_pairs, pair_tuples, weights_as_target
from taskmp_drake.product_factors import (as_columns, components_per_factor, factor_arrays, factor_basis,
                                         same_basis)
from taskmp_drake.taskmp import LOG_2PI, TaskMP, logsumexp

__all__ = ["ProductTaskMP", "ExpertProducts", "factor_arrays", "check_pairs", "weights_as_target"]

#: elements of an (n, P, rows) temporary above which the product and the gates work in chunks of points
CHUNK_ELEMENTS = 4_000_000
#: factors share one span when their bases and offsets agree to this (offsets: times max(1, |offset|))
SPAN_MATCH_TOL = 1e-10


class ExpertProducts(NamedTuple):
    """Product Gaussians of every pair (tuple) at every point.

    Attributes
    ----------
    means : ndarray, shape (n, P, dw)
        mu_t(x_n) for every point n and flattened pair index t.
    covariances : ndarray, shape (P, dw, dw)
        Sigma_t, independent of x.
    log_normalizers : ndarray, shape (n, P)
        log Z_t(x_n); for two factors log N(mu_1i | mu_2j, Sigma_1i + Sigma_2j).
    """

    means: np.ndarray
    covariances: np.ndarray
    log_normalizers: np.ndarray


class ProductTaskMP(PairExperts, BaseEstimator):
    """Product of M >= 2 fitted TaskMPs as a mixture over prod_m K_m expert tuples.

    Two ways to build one: from fitted factors, ``ProductTaskMP(factors, split=...).fit()`` (``fit``
    only combines them), or as an estimator, ``ProductTaskMP(n_components=(3, 3), split=..., taskmp_params={...},
    random_state=0).fit(X, y)``, which trains every factor on the same main-task demonstrations,
    each on its own columns of X (*split* training; :meth:`fit_split` is a thin wrapper of it).

    Parameters
    ----------
    factors : sequence of fitted TaskMP, optional
        M >= 2 for a product; M = 1 is accepted and reproduces the factor's own experts (a check).
        None: :meth:`fit` trains the factors on (X, y).
        Each needs ``betas_`` (K_m, dw, dx_m + 1) with the bias last, ``expert_covariances_``
        (K_m, dw, dw) and, for the product-of-gatings gate, ``log_gating_proba(X_m)``. All must
        share dw (and the basis, when they carry one as ``basis_``/``basis``).
    split : sequence of column selectors, optional
        Which columns of the main task x factor m reads (int, slice or sequence of ints, one per
        factor). Default: consecutive blocks whose widths are the factors' dx_m.
        For :meth:`fit`: default one factor per column of X.
    n_features : int, optional
        Width dx of the main task x. Default: the largest selected column + 1 (for :meth:`fit`:
        X's width).
    n_components : int or sequence of int, default 3
        K_m per factor, for :meth:`fit` (an int: the same K for every factor).
    taskmp_params : dict, optional
        Keyword arguments of every factor's ``TaskMP`` (reg_covar, ridge, standardize, tol, ...),
        for :meth:`fit`.
    random_state : None, int or RandomState
        Seeds the factors in :meth:`fit` (one derived seed each).
    verbose : int, default 0
        Passed to every trained factor's ``TaskMP`` (unless ``taskmp_params`` sets it).

    Attributes
    ----------
    factors_ : tuple of TaskMP
        The fitted factors (the given ones, or those :meth:`fit` trained).
    columns_ : tuple of ndarray of int
        The main-task columns of every factor.
    n_features_in_ : int
        dx, the width of the main task x.
    n_components_ : tuple of int
        (K_1, ..., K_M).
    n_experts : int
        Number of tuples P = prod_m K_m (read-only, from ``n_components_``).
    n_weights : int
        dw (read-only).
    n_factors : int
        M (read-only).
    pair_tuples_ : ndarray of int, shape (P, M)
        The tuple of every flattened index (C order: for M = 2, k = i * K2 + j).
    precisions_ : ndarray, shape (P, dw, dw)
        P_t = sum_m Sigma_m,i_m^-1.
    covariances_ : ndarray, shape (P, dw, dw)
        Sigma_t = P_t^-1 (computed on first access by Cholesky solves).
    mean_maps_ : ndarray, shape (P, dw, dz)
        B_t with mu_t(x) = B_t z, z = [x_1, 1, ..., x_M, 1].
    """

    def __init__(self, factors: Sequence[TaskMP] | None = None, split: Sequence | None = None,
                 n_features: int | None = None, n_components: int | Sequence[int] = 3,
                 taskmp_params: dict | None = None, random_state: int | np.random.RandomState | None = None,
                 verbose: int = 0) -> None:
        self.factors, self.split, self.n_features = factors, split, n_features
        self.n_components, self.taskmp_params = n_components, taskmp_params
        self.random_state, self.verbose = random_state, verbose

    def __sklearn_tags__(self):
        return weights_as_target(super().__sklearn_tags__())

    def fit(self, X: ArrayLike | None = None, y: ArrayLike | None = None) -> "ProductTaskMP":
        """Build the product: of the given ``factors``, or by *split* training on (X, y).

        With ``factors`` given nothing is trained and X, y are not needed (if X is given, its
        width must be the product's dx). Otherwise one TaskMP per factor is fitted on
        (X[:, split[m]], y).

        Parameters
        ----------
        X : array_like, shape (n, dx)
            Main-task variables (Task1: (y_11, y_ee)).
        y : array_like, shape (n, dw) or (n,)
            Weight vectors.

        Returns
        -------
        self : ProductTaskMP
        """
        if self.factors is not None:
            self._build(self.factors, self.split, self.n_features)
            if X is not None:
                self._check_X(X)
            return self
        if X is None:
            raise ValueError("ProductTaskMP.fit needs X and y (or fitted factors as the factors parameter)")
        X, W = TaskMP._validate_fit_data(self, X, y)
        check_int("verbose", self.verbose, minimum=0)
        split = [[c] for c in range(X.shape[1])] if self.split is None else list(self.split)
        ks = components_per_factor(self.n_components, len(split))
        cols = [as_columns(f"split[{m}]", s, X.shape[1]) for m, s in enumerate(split)]
        if max(int(c.max()) for c in cols) >= X.shape[1]:
            raise ValueError(f"split selects a column beyond X's width {X.shape[1]}")
        params = {"verbose": self.verbose, **(self.taskmp_params or {})}
        bad = {"n_components", "random_state"} & set(params)
        if bad:
            raise ValueError(f"taskmp_params must not set {sorted(bad)} (they are ProductTaskMP's own)")
        seeds = check_random_state(self.random_state).randint(np.iinfo(np.int32).max, size=len(cols))
        factors = [
            TaskMP(n_components=k, random_state=int(s), **params).fit(X[:, c], W)
            for k, c, s in zip(ks, cols, seeds)
        ]
        n_features = X.shape[1] if self.n_features is None else self.n_features
        self._build(factors, cols, n_features)
        return self

    def _build(self, factors, split, n_features):
        try:
            factors = tuple(factors)
        except TypeError:
            raise TypeError(f"factors must be a sequence of fitted TaskMPs, got {type(factors).__name__}") from None
        if len(factors) < 1:
            raise ValueError("factors must hold at least one fitted TaskMP (a product needs M >= 2)")
        arrays = [factor_arrays(f, f"factors[{m}]") for m, f in enumerate(factors)]
        dws = [b.shape[1] for b, _ in arrays]
        if len(set(dws)) != 1:
            raise ValueError(f"all factors must have the same weight dimension dw, got {dws}")
        bases = [factor_basis(f) for f in factors]
        known = [(m, b) for m, b in enumerate(bases) if b is not None]
        for m, b in known[1:]:
            if not same_basis(known[0][1], b):
                raise ValueError(
                    f"factors[{known[0][0]}] and factors[{m}] use different bases "
                    f"({known[0][1]!r} vs {b!r}); a product needs the same weight space"
                )
        widths = [b.shape[2] - 1 for b, _ in arrays]
        if split is None:
            starts = np.concatenate([[0], np.cumsum(widths)])
            columns = [np.arange(starts[m], starts[m + 1]) for m in range(len(factors))]
        else:
            if isinstance(split, (slice, int, np.integer)):
                raise TypeError("split must be a sequence with one column selector per factor")
            split = list(split)
            if len(split) != len(factors):
                raise ValueError(f"split must have one column selector per factor ({len(factors)}), got {len(split)}")
            columns = [as_columns(f"split[{m}]", s, n_features) for m, s in enumerate(split)]
        for m, (cols, w) in enumerate(zip(columns, widths)):
            if cols.size != w:
                raise ValueError(
                    f"split[{m}] selects {cols.size} column(s) {cols.tolist()} but factors[{m}] was "
                    f"fitted on dx = {w}"
                )
        max_col = max(int(c.max()) for c in columns) + 1
        if n_features is None:
            n_features = max_col
        n_features = check_int("n_features", n_features, minimum=1)
        if max_col > n_features:
            raise ValueError(f"split selects column {max_col - 1} but n_features = {n_features}")
        self.factors_ = factors
        self.columns_ = tuple(columns)
        self.n_features_in_ = n_features
        self.n_components_ = tuple(b.shape[0] for b, _ in arrays)
        self._n_weights = dws[0]
        self.pair_tuples_ = pair_tuples(self.n_components_)
        self._precompute(arrays)

    @property
    def n_weights(self):
        """dw (expert-source interface)."""
        check_is_fitted(self, "n_components_")
        return self._n_weights

    @property
    def n_factors(self):
        """M, the number of factors."""
        check_is_fitted(self, "n_components_")
        return len(self.factors_)

    # ------------------------------------------------------------------ precomputation
    def _common_span(self):
        """(V (dw, p), nu (M,), offset (dw,)) when every factor was fitted in one span, else None.

        A TaskMP fitted with its ``low_rank`` projection has every expert mean in
        ``weight_offset_ + span(weight_basis_)`` and every expert covariance
        V S V^T + ``null_variance_`` (I - V V^T). When all factors share the span and the offset
        (split training: the same demonstrations), every pair Gaussian has that structure too, with
        null variance 1 / sum_m (1 / nu_m), and all pair computations run in p dimensions, exactly.
        """
        Vs = [getattr(f, "weight_basis_", None) for f in self.factors_]
        if any(V is None for V in Vs):
            return None
        V = np.asarray(Vs[0], dtype=float)
        if V.ndim != 2 or V.shape[0] != self.n_weights or V.shape[1] >= self.n_weights:
            return None
        for Vm in Vs[1:]:
            Vm = np.asarray(Vm, dtype=float)
            if Vm.shape != V.shape or not np.allclose(Vm @ (Vm.T @ V), V, rtol=0, atol=SPAN_MATCH_TOL):
                return None
        offsets = [np.asarray(getattr(f, "weight_offset_", None), dtype=float) for f in self.factors_]
        scale = max(1.0, float(np.max(np.abs(offsets[0]))))
        if any(o.shape != (self.n_weights,) or not np.allclose(o, offsets[0], rtol=0, atol=SPAN_MATCH_TOL * scale)
               for o in offsets):
            return None
        nus = np.array([float(getattr(f, "null_variance_", 0.0) or 0.0) for f in self.factors_])
        if np.any(~np.isfinite(nus)) or np.any(nus <= 0):
            return None
        return V, nus, offsets[0]

    def _precompute(self, arrays):
        span = self._common_span()
        self._span = None
        if span is None:
            self._precompute_in(arrays, self.n_weights)
            return
        V, nus, offset = span
        dw, p = V.shape
        M = self.n_factors
        # the factors in span coordinates: V^T beta (K, p, dx+1), V^T Sigma V (K, p, p)
        reduced = []
        for b, c in arrays:
            cz = V.T[None] @ c @ V[None]
            reduced.append((V.T[None] @ b, 0.5 * (cz + np.swapaxes(cz, 1, 2))))
        self._precompute_in(reduced, p)
        n_null = dw - p
        nu_t = 1.0 / np.sum(1.0 / nus)
        # null block: M isotropic Gaussians with equal means (the offset) -> only log-dets remain
        self._logz_const = self._logz_const + (
            -0.5 * (M - 1) * n_null * LOG_2PI - 0.5 * n_null * np.sum(np.log(nus)) + 0.5 * n_null * np.log(nu_t)
        )
        self._mean_maps_z = self.mean_maps_  # (P, p, dz)
        lifted = V[None] @ self._mean_maps_z  # (P, dw, dz)
        bias_cols = self._z_offsets[1:] - 1  # z = [x_1, 1, ..., x_M, 1]: each bias is 1
        lifted[:, :, bias_cols] += offset[None, :, None] / M
        self.mean_maps_ = lifted
        null_proj = np.eye(dw) - V @ V.T
        self.precisions_ = V[None] @ self.precisions_ @ V.T[None] + null_proj[None] / nu_t
        self._span = (V, nu_t, offset, null_proj)

    def _precompute_in(self, arrays, dw):
        M, T = self.n_factors, self.pair_tuples_
        P = self.n_experts
        dz_parts = [b.shape[2] for b, _ in arrays]
        self._z_offsets = np.concatenate([[0], np.cumsum(dz_parts)]).astype(int)
        dz = int(self._z_offsets[-1])
        eye = np.eye(dw)
        prec = np.zeros((P, dw, dw))
        info_map = np.zeros((P, dw, dz))  # H_t: h_t(x) = H_t z
        beta_full = []  # per factor, (P, dw, dz): beta of the chosen expert placed in its z block
        chol_inv = []  # per factor, (P, dw, dw): L_m,i_m^-1 of the chosen expert
        logdet_sum = np.zeros(P)
        for m, (betas, covs) in enumerate(arrays):
            L = _cholesky(f"factors[{m}].expert_covariances_", covs)  # (K, dw, dw) lower
            L_inv = solve_triangular(L, np.broadcast_to(eye, L.shape), lower=True)  # (K, dw, dw)
            # precision P_mk = L^-T L^-1: (K, dw, dw)
            # einsum: (K, e, d) x (K, e, f) -> (K, d, f)
            P_m = np.einsum("ked,kef->kdf", L_inv, L_inv)
            P_m = 0.5 * (P_m + np.swapaxes(P_m, 1, 2))
            # G_mk = P_mk beta_mk: (K, dw, dx_m + 1)
            G_m = P_m @ betas
            idx = T[:, m]
            sl = slice(self._z_offsets[m], self._z_offsets[m + 1])
            prec += P_m[idx]
            info_map[:, :, sl] += G_m[idx]
            bf = np.zeros((P, dw, dz))
            bf[:, :, sl] = betas[idx]
            beta_full.append(bf)
            chol_inv.append(L_inv[idx])
            logdet_sum += 2.0 * np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)), axis=1)[idx]
        self.precisions_ = prec
        Lp = _cholesky("pair precision (sum of factor precisions)", prec)  # (P, dw, dw)
        self._prec_chol = Lp
        # mean map B_t = P_t^-1 H_t by two triangular solves: (P, dw, dz)
        y = solve_triangular(Lp, info_map, lower=True)
        self.mean_maps_ = solve_triangular(Lp, y, lower=True, trans="T")
        self._logdet_prec = 2.0 * np.sum(np.log(np.diagonal(Lp, axis1=1, axis2=2)), axis=1)  # (P,)
        # residual maps R_tm = L_m^-1 (beta_m - B_t), stacked over m: (P, M*dw, dz)
        # einsum per factor: (P, d, e) x (P, e, z) -> (P, d, z)
        self._resid_maps = np.concatenate(
            [np.einsum("pde,pez->pdz", chol_inv[m], beta_full[m] - self.mean_maps_) for m in range(M)],
            axis=1,
        )
        # x-independent part of log Z_t: (P,)
        self._logz_const = (
            -0.5 * (M - 1) * dw * LOG_2PI - 0.5 * logdet_sum - 0.5 * self._logdet_prec
        )
        self._covariances = None

    @property
    def covariances_(self):
        if self._covariances is None:
            eye = np.broadcast_to(np.eye(self._prec_chol.shape[1]), self._prec_chol.shape)
            y = solve_triangular(self._prec_chol, eye, lower=True)
            cov = solve_triangular(self._prec_chol, y, lower=True, trans="T")
            if self._span is not None:  # V C V^T + nu_t (I - V V^T)
                V, nu_t, _, null_proj = self._span
                cov = V[None] @ cov @ V.T[None] + nu_t * null_proj[None]
            self._covariances = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        return self._covariances

    # ------------------------------------------------------------------ helpers
    def _check_X(self, X):
        # validate_data already returns a finite 2-D float64 array (complex input refused)
        check_is_fitted(self, "n_components_")
        return validate_data(self, X, reset=False, dtype=np.float64)

    def _check_W(self, W, n, name="W"):
        W = as_float_array(name, W, ndim=(1, 2))
        W = W[:, None] if W.ndim == 1 else W  # one weight (scikit-learn's 1-D y)
        if W.shape[1] != self.n_weights:
            raise ValueError(f"{name} must have shape (n, {self.n_weights}), got {W.shape}")
        if W.shape[0] != n:
            raise ValueError(f"X has {n} rows but {name} has {W.shape[0]}")
        return W

    def design(self, X: ArrayLike) -> np.ndarray:
        """Stacked design vectors z = [x_1, 1, ..., x_M, 1]: X (n, dx) -> (n, dz)."""
        X = self._check_X(X)
        ones = np.ones((X.shape[0], 1))
        return np.concatenate([np.hstack([X[:, c], ones]) for c in self.columns_], axis=1)

    def sub_tasks(self, X: ArrayLike) -> list:
        """Columns of X that each factor reads: list of M arrays (n, dx_m)."""
        X = self._check_X(X)
        return [X[:, c] for c in self.columns_]

    def _chunks(self, n, rows):
        step = max(1, CHUNK_ELEMENTS // max(1, self.n_experts * rows))
        return [slice(s, min(n, s + step)) for s in range(0, n, step)]

    def _mean_maps(self, X):
        # PairExperts: mu_t(x) = B_t z, with the pair means already in the full weight space
        return self.mean_maps_, self.design(X), _identity

    # ------------------------------------------------------------------ expert products
    def log_normalizers(self, X: ArrayLike) -> np.ndarray:
        """log Z_t(x) (n, P) of every pair at every point (Eq. 41; for M > 2 the M-Gaussian integral)."""
        Z = self.design(X)
        n = Z.shape[0]
        q = np.empty((n, self.n_experts))
        for sl in self._chunks(n, self._resid_maps.shape[1]):
            # einsum: (P, M*dw, dz) x (c, dz) -> (c, P, M*dw)
            r = np.einsum("prz,nz->npr", self._resid_maps, Z[sl])
            q[sl] = np.einsum("npr,npr->np", r, r)
        return self._logz_const[None, :] - 0.5 * q

    def expert_products(self, X: ArrayLike) -> "ExpertProducts":
        """Product Gaussian of every pair at every point (Eq. 38-41, 44).

        Returns ``ExpertProducts``: ``means`` (n, P, dw), ``covariances`` (P, dw, dw) and
        ``log_normalizers`` (n, P) for X (n, dx).
        """
        return ExpertProducts(self.expert_means(X), self.covariances_, self.log_normalizers(X))

    def expert_log_prob(self, X: ArrayLike, W: ArrayLike) -> np.ndarray:
        """log N(w_n | mu_t(x_n), Sigma_t) (n, P) for every point and pair (the normalised Eq. 44)."""
        Z = self.design(X)
        W = self._check_W(W, Z.shape[0])
        n = W.shape[0]
        maps, extra = self.mean_maps_, 0.0
        if self._span is not None:
            # span part in p dimensions; null part: |(I - V V^T) w - offset|^2 / nu_t, same for all t
            V, nu_t, offset, _ = self._span
            Wz = W @ V
            null_res = W - Wz @ V.T - offset
            n_null = V.shape[0] - V.shape[1]
            extra = (-0.5 * np.einsum("nd,nd->n", null_res, null_res) / nu_t
                     - 0.5 * n_null * (LOG_2PI + np.log(nu_t)))[:, None]
            W, maps = Wz, self._mean_maps_z
        dw = W.shape[1]
        out = np.empty((n, self.n_experts))
        for sl in self._chunks(n, dw):
            # mu_t(x_n) as (P, c, dw) = (c, dz) @ (P, dz, dw)
            diff = W[None, sl, :] - Z[sl] @ np.swapaxes(maps, 1, 2)
            # u = L_P^T (w - mu), rows as (P, c, dw) = (P, c, dw) @ (P, dw, dw): batched GEMM
            u = diff @ self._prec_chol
            out[sl] = -0.5 * np.einsum("pne,pne->np", u, u)
        return out + 0.5 * (self._logdet_prec - dw * LOG_2PI)[None, :] + extra

    def log_gating_proba(self, X: ArrayLike) -> np.ndarray:
        """Product of the factors' gatings (Eq. 42), normalised over tuples: X (n, dx) -> (n, P)."""
        parts = self.sub_tasks(X)
        n = parts[0].shape[0]
        log_g = np.zeros((n, self.n_experts))
        for m, (f, Xm) in enumerate(zip(self.factors_, parts)):
            if not hasattr(f, "log_gating_proba"):
                raise TypeError(f"factors[{m}] ({type(f).__name__}) has no log_gating_proba(X)")
            lg = as_float_array(f"factors[{m}].log_gating_proba(X)", f.log_gating_proba(Xm),
                                shape=(n, self.n_components_[m]), allow_nonfinite=True)
            if np.any(np.isnan(lg)) or np.any(lg == np.inf):
                raise ValueError(f"factors[{m}].log_gating_proba(X) returned NaN or +inf")
            log_g += lg[:, self.pair_tuples_[:, m]]
        return log_g - logsumexp(log_g, axis=1, keepdims=True)

    # ------------------------------------------------------------------ training
    @classmethod
    def fit_split(cls, X: ArrayLike, W: ArrayLike, n_components: int | Sequence[int],
                  split: Sequence | None = None, random_state: int | np.random.RandomState | None = None,
                  **taskmp_kwargs) -> "ProductTaskMP":
        """*Split* training: every factor fitted on the same main-task demos, on its own columns.

        Parameters
        ----------
        X : array_like, shape (n, dx)
            Main-task variables (Task1: (y_11, y_ee)).
        W : array_like, shape (n, dw)
        n_components : sequence of int, or int
            K_m per factor; an int means the same K for every factor (then ``split`` or
            one factor per column).
        split : sequence of column selectors, optional
            Default: one factor per column of X.
        random_state : int, RandomState or None
            Seeds the factors (one derived seed each; deterministic under an int).
        **taskmp_kwargs
            Passed to ``TaskMP`` (ridge, reg_covar, tol, max_iter, n_init).

        Returns
        -------
        ProductTaskMP
            ``ProductTaskMP(n_components=..., split=..., taskmp_params=..., random_state=...)
            .fit(X, W)``.
        """
        return cls(n_components=n_components, split=split, random_state=random_state,
                   taskmp_params=taskmp_kwargs).fit(X, W)

    @classmethod
    def fit_independent(cls, *datasets, n_components: int | Sequence[int], split: Sequence | None = None,
                        random_state: int | np.random.RandomState | None = None,
                        **taskmp_kwargs) -> "ProductTaskMP":
        """*Independent* training: factor m fitted on demos (X_m, W_m) of its own sub-task.

        Parameters
        ----------
        *datasets : (X_m, W_m) pairs
            X_m (n_m, dx_m) holds only the sub-task's variables, W_m (n_m, dw); all dw equal.
        n_components : sequence of int, or int
        split : sequence of column selectors, optional
            Where each sub-task sits in the main task x. Default: consecutive blocks.
        random_state : int, RandomState or None
        **taskmp_kwargs
            Passed to ``TaskMP``.

        Returns
        -------
        ProductTaskMP
        """
        if len(datasets) < 1:
            raise ValueError("fit_independent needs one (X_m, W_m) dataset per factor")
        data = []
        for m, d in enumerate(datasets):
            if not isinstance(d, (tuple, list)) or len(d) != 2:
                raise TypeError(f"datasets[{m}] must be a pair (X_m, W_m), got {type(d).__name__}")
            Xm = as_float_array(f"X_{m}", d[0], ndim=(1, 2))
            Xm = Xm[:, None] if Xm.ndim == 1 else Xm
            Wm = as_float_array(f"W_{m}", d[1], ndim=2)
            check_same_length(**{f"X_{m}": Xm, f"W_{m}": Wm})
            data.append((Xm, Wm))
        dws = [w.shape[1] for _, w in data]
        if len(set(dws)) != 1:
            raise ValueError(f"all sub-task datasets must have the same weight dimension, got {dws}")
        ks = components_per_factor(n_components, len(data))
        seeds = check_random_state(random_state).randint(np.iinfo(np.int32).max, size=len(data))
        factors = [
            TaskMP(n_components=k, random_state=int(s), **taskmp_kwargs).fit(Xm, Wm)
            for k, (Xm, Wm), s in zip(ks, data, seeds)
        ]
        return cls(factors, split=split).fit()


def _identity(means):
    return means
