"""The ProMP: a Gaussian over stacked weights, its marginals, samples and conditioning (Eq. 5-17)."""

import numbers
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from taskmp_drake._checks import as_float_array, check_int, check_positive, check_random_state

from ._inputs import _check_derivatives, _check_psd, _floats, _per_demo_grids
from .basis import Basis

#: a conditioning update whose smallest Cholesky pivot squared is below this fraction of its scale is singular
_SINGULAR_RTOL = 1e-11


class Marginal(NamedTuple):
    """Per-time Gaussians ``N(y_t | mean[t], cov[t])``; unpacks as ``mean, cov = result``.

    Attributes
    ----------
    mean : ndarray, shape (T, m)
    cov : ndarray, shape (T, m, m)
        ``m = D * len(derivative)``; ``y_t`` stacks the requested derivatives in the order asked,
        each over the DoFs, e.g. ``[q_t (D); qdot_t (D)]`` for ``derivative=(0, 1)``.
    """

    mean: np.ndarray
    cov: np.ndarray

    @property
    def std(self) -> np.ndarray:
        """Marginal standard deviations, shape (T, m)."""
        return np.sqrt(np.clip(np.diagonal(self.cov, axis1=1, axis2=2), 0.0, None))


class ProMP:
    """Probabilistic Movement Primitive ``p(w) = N(w | mean, cov)`` over weights stacked per joint.

    Objects are treated as immutable: ``mean``, ``cov`` and ``obs_cov`` are read-only copies and
    every operator returns a new ProMP or a :class:`Marginal`.

    Parameters
    ----------
    basis : Basis
    n_dofs : int
        Number of DoFs D; the weight dimension is ``D * basis.n_basis``.
    mean : array_like, shape (D*B,)
        ``mu_w``.
    cov : array_like, shape (D*B, D*B)
        ``Sigma_w``, symmetric positive semi-definite.
    obs_cov : float or array_like, default 0.0
        Observation noise ``Sigma_y`` of Eq. 5/17, stored as the (2D, 2D) covariance of
        ``[q_t; qdot_t]``. A float ``s`` means ``s * I_D`` on the positions and no velocity noise;
        a (D, D) array is the position noise (no velocity noise); a (2D, 2D) array is used as is.
    """

    def __init__(self, basis, n_dofs: int, mean: ArrayLike, cov: float | ArrayLike,
                 obs_cov: float | ArrayLike = 0.0) -> None:
        if not isinstance(basis, Basis):
            raise TypeError(f"basis must be a Basis, got {type(basis).__name__}")
        self.basis = basis
        self.n_dofs = check_int("n_dofs", n_dofs, minimum=1)
        n = self.n_dofs * basis.n_basis
        mean = np.array(as_float_array("mean", mean, ndim=1, shape=(n,)))
        cov = _check_psd("cov", cov, (n, n))
        obs = self._expand_obs_cov(obs_cov)
        for arr in (mean, cov, obs):
            arr.setflags(write=False)
        self.mean, self.cov, self.obs_cov = mean, cov, obs

    def _expand_obs_cov(self, obs_cov):
        D = self.n_dofs
        if isinstance(obs_cov, numbers.Real) and not isinstance(obs_cov, bool):
            s = check_positive("obs_cov", obs_cov, allow_zero=True)
            full = np.zeros((2 * D, 2 * D))
            full[:D, :D] = s * np.eye(D)
            return full
        arr = as_float_array("obs_cov", obs_cov, ndim=2)
        if arr.shape == (D, D):
            full = np.zeros((2 * D, 2 * D))
            full[:D, :D] = _check_psd("obs_cov", arr, (D, D))
            return full
        if arr.shape == (2 * D, 2 * D):
            return _check_psd("obs_cov", arr, (2 * D, 2 * D))
        raise ValueError(
            f"obs_cov must be a float, a ({D}, {D}) position covariance or a ({2 * D}, {2 * D}) "
            f"covariance of [q; qdot]; got shape {arr.shape}"
        )

    @classmethod
    def from_gaussian(cls, basis, mean: ArrayLike, cov: float | ArrayLike, n_dofs: int | None = None,
                      obs_cov: float | ArrayLike = 0.0) -> "ProMP":
        """Build a ProMP from a weight distribution ``N(mean, cov)`` over a given basis.

        The bridge for models that predict weights (e.g. a TaskMP expert for a task x): the DoF
        count is inferred from ``len(mean) / basis.n_basis`` unless given. Arguments are validated
        like the constructor's (finite, matching shapes, symmetric positive semi-definite ``cov``).

        Parameters
        ----------
        basis : Basis
        mean : array_like, shape (D*B,)
            Weights stacked per joint.
        cov : array_like, shape (D*B, D*B)
        n_dofs : int, optional
            D; must divide ``len(mean)`` into blocks of ``basis.n_basis``.
        obs_cov : float or array_like, default 0.0
            As in :class:`ProMP`.

        Returns
        -------
        ProMP
        """
        if not isinstance(basis, Basis):
            raise TypeError(f"basis must be a Basis, got {type(basis).__name__}")
        mean = as_float_array("mean", mean, ndim=1)
        if n_dofs is None:
            B = basis.n_basis
            if mean.shape[0] == 0 or mean.shape[0] % B:
                raise ValueError(
                    f"mean has {mean.shape[0]} entries, not a positive multiple of the basis size "
                    f"{B}; weights must be stacked per joint (D*B entries)"
                )
            n_dofs = mean.shape[0] // B
        return cls(basis, n_dofs, mean, cov, obs_cov=obs_cov)

    @classmethod
    def _trusted(cls, basis, n_dofs, mean, cov, obs_cov):
        """Wrap arrays this class computed itself (no re-validation of its own results).

        ``obs_cov`` must already be the (2D, 2D) array; ``cov`` symmetric. Used by the operators
        so that e.g. conditioning does not pay an eigen-decomposition to re-check the covariance
        it just produced; every user-supplied argument is still validated on the way in.
        """
        self = cls.__new__(cls)
        self.basis, self.n_dofs = basis, n_dofs
        for arr in (mean, cov, obs_cov):
            arr.setflags(write=False)
        self.mean, self.cov, self.obs_cov = mean, cov, obs_cov
        return self

    @property
    def n_weights(self):
        """Weight dimension ``D * B``."""
        return self.n_dofs * self.basis.n_basis

    def __repr__(self):
        return f"ProMP(n_dofs={self.n_dofs}, basis={self.basis!r})"

    # ------------------------------------------------------------------ learning
    @classmethod
    def fit(cls, basis, t: ArrayLike, Y: ArrayLike, ridge: float = 1e-10, reg_covar: float = 1e-6,
            obs_cov: float | ArrayLike | None = None) -> "ProMP":
        """Fit ``mu_w, Sigma_w`` by maximum likelihood to the ridge weights of demonstrations.

        ``W_n`` = ridge weights of demo n (Eq. 6); ``mu_w = mean_n W_n``;
        ``Sigma_w = (1/N) sum_n (W_n - mu_w)(W_n - mu_w)^T + reg_covar * I`` (the ML covariance,
        divided by N, plus a ridge that keeps it positive definite when N <= D*B).

        Parameters
        ----------
        basis : Basis
        t : array_like, shape (T,) or (N, T), or a sequence of N arrays of shape (T_n,)
            Sample times: one grid shared by all demonstrations, or one grid per demonstration
            (as movement_primitives' ``imitate(Ts, Ys)``); per-demonstration grids may differ in
            length when ``Y`` is a sequence too.
        Y : array_like, shape (N, T, D) or (T, D), or a sequence of N arrays of shape (T_n, D)
            Demonstrated positions (a single demonstration gives ``Sigma_w = reg_covar * I``).
        ridge : float, default 1e-10
            Ridge of the per-demonstration regression.
        reg_covar : float, default 1e-6
            Added to the diagonal of ``Sigma_w`` (>= 0).
        obs_cov : float or array_like, optional
            Observation noise (see :class:`ProMP`). Default: the ML estimate from the fit residuals,
            ``diag_d(mean_{n,t} (Y - Phi W)_{ntd}^2)`` over all samples of all demonstrations, on
            the positions, zero on the velocities.

        Returns
        -------
        ProMP
        """
        if not isinstance(basis, Basis):
            raise TypeError(f"basis must be a Basis, got {type(basis).__name__}")
        reg_covar = check_positive("reg_covar", reg_covar, allow_zero=True)
        per_demo = _per_demo_grids(t, Y)
        if per_demo is None:
            Y = as_float_array("Y", Y, ndim=(2, 3))
            Y3 = Y[None] if Y.ndim == 2 else Y
            W = basis.weights(t, Y3, ridge=ridge)  # (N, D*B)
            D = Y3.shape[2]
            resid_sq = None
            if obs_cov is None:
                resid_sq = np.mean((Y3 - basis.trajectories(t, W, D)) ** 2, axis=(0, 1))
        else:
            W, resid_sq = basis._weights_per_grid(*per_demo, ridge=ridge, residuals=obs_cov is None)
            D = per_demo[1].shape[1]
        N = W.shape[0]
        mu = W.mean(axis=0)
        centred = W - mu
        cov = centred.T @ centred / N + reg_covar * np.eye(W.shape[1])
        if obs_cov is None:
            obs_cov = np.diag(resid_sq)
        return cls(basis, D, mu, cov, obs_cov=obs_cov)

    # ------------------------------------------------------------------ distributions
    def _check_dofs(self, dofs):
        if dofs is None:
            return np.arange(self.n_dofs)  # a fresh array each time: callers may index with it
        if isinstance(dofs, numbers.Integral) and not isinstance(dofs, bool):
            dofs = [dofs]
        try:
            seq = list(dofs)
        except TypeError:
            raise TypeError(f"dofs must be None, an int or a sequence of ints, got {dofs!r}") from None
        if not seq:
            raise ValueError("dofs must name at least one DoF")
        for d in seq:
            if isinstance(d, bool) or not isinstance(d, numbers.Integral):
                raise TypeError(f"dofs must contain integers, got {d!r}")
            if not 0 <= d < self.n_dofs:
                raise ValueError(f"unknown DoF index {d}: this ProMP has DoFs 0..{self.n_dofs - 1}")
        if len(set(seq)) != len(seq):
            raise ValueError(f"dofs must be distinct, got {seq}")
        return np.asarray(seq, dtype=int)

    def _rows(self, derivs, dofs):
        """Indices into the (2D,) vector [q; qdot] for the requested derivatives and DoFs."""
        return np.concatenate([k * self.n_dofs + dofs for k in derivs])

    def _observation_matrix(self, t, derivs, dofs):
        """Rows of ``Psi_t`` for the requested derivatives/DoFs: shape (T, m, D*B)."""
        blocks = [self.basis.block_features(t, self.n_dofs, k)[:, dofs, :] for k in derivs]
        return np.concatenate(blocks, axis=1)

    def marginal(self, t: ArrayLike, derivative: int | Sequence[int] = 0,
                 dofs: int | Sequence[int] | None = None) -> "Marginal":
        """Marginal distribution of ``y_t`` at each time (Eq. 17), including ``obs_cov``.

        ``y_t = Psi_t^T w + e_y``: mean ``Psi_t mu_w``, covariance ``Psi_t Sigma_w Psi_t^T + Sigma_y``
        with the full cross-DoF (and position-velocity) covariance.

        Parameters
        ----------
        t : array_like, shape (T,)
        derivative : 0, 1 or sequence, default 0
            ``(0, 1)`` gives ``y_t = [q_t; qdot_t]``.
        dofs : sequence of int, optional
            Subset of DoFs (default all).

        Returns
        -------
        Marginal
            ``mean`` (T, m), ``cov`` (T, m, m) with ``m = len(dofs) * len(derivative)``.
        """
        derivs = _check_derivatives(derivative)
        dofs = self._check_dofs(dofs)
        psi = self._observation_matrix(t, derivs, dofs)  # (T, m, K)
        # (T, m, K) x (K,) -> (T, m)
        mean = np.einsum("tmk,k->tm", psi, self.mean)
        # (T, m, K) x (K, L) x (T, n, L) -> (T, m, n)
        cov = np.einsum("tmk,kl,tnl->tmn", psi, self.cov, psi, optimize=True)
        rows = self._rows(derivs, dofs)
        cov = cov + self.obs_cov[np.ix_(rows, rows)][None]
        return Marginal(mean, 0.5 * (cov + cov.transpose(0, 2, 1)))

    def sample_weights(self, n_samples: int,
                       random_state: int | np.random.RandomState | None = None) -> np.ndarray:
        """Draw weight vectors ``w ~ N(mean, cov)``: shape (n_samples, D*B).

        Uses an eigen-decomposition square root, so a singular (e.g. conditioned) ``cov`` is fine.
        """
        n_samples = check_int("n_samples", n_samples, minimum=1)
        rng = check_random_state(random_state)
        vals, vecs = np.linalg.eigh(self.cov)
        root = vecs * np.sqrt(np.clip(vals, 0.0, None))  # (K, K), root @ root.T = cov
        z = rng.standard_normal((n_samples, self.n_weights))
        return self.mean + z @ root.T

    def sample(self, t: ArrayLike, n_samples: int, random_state: int | np.random.RandomState | None = None,
               derivative: int | Sequence[int] = 0) -> np.ndarray:
        """Sample trajectories ``Psi_t w`` with ``w ~ N(mean, cov)`` (no observation noise).

        Parameters
        ----------
        t : array_like, shape (T,)
        n_samples : int
        random_state : None, int or numpy.random.RandomState
        derivative : {0, 1}

        Returns
        -------
        Y : ndarray, shape (n_samples, T, D)
        """
        W = self.sample_weights(n_samples, random_state)
        return self.basis.trajectories(t, W, self.n_dofs, derivative)

    # ------------------------------------------------------------------ operators
    def condition(self, t: ArrayLike, y: ArrayLike, dofs: int | Sequence[int] | None = None,
                  derivative: int | Sequence[int] = 0, cov: float | ArrayLike = 0.0) -> tuple:
        """Condition on one or several via-points (modulation); returns a new ProMP.

        Via-point k says ``Psi_{t_k} w = y_k + e_k`` with ``e_k ~ N(0, cov_k)`` for the given
        derivatives and DoFs; all K via-points are stacked into one observation ``H w = y`` and
        ``K = Sigma H^T (S)^{-1}``, ``S = cov + H Sigma H^T``, ``mu' = mu + K (y - H mu)``,
        ``Sigma' = Sigma - K H Sigma`` (solves, no inverse). ``obs_cov`` of the primitive is not
        added: ``cov`` is the whole via-point noise.

        Parameters
        ----------
        t : float or array_like, shape (K,)
            Via-point times.
        y : array_like, shape (K, m), or (m,) when K = 1, or (K,) when m = 1
            Targets; ``m = len(dofs) * len(derivative)``, ordered like :meth:`marginal`
            (derivative-major: ``[q_dofs; qdot_dofs]``).
        dofs : int or sequence of int, optional
            Observed DoFs (default all), the same for every via-point.
        derivative : 0, 1 or sequence, default 0
            Observed derivatives (0 position, 1 velocity, ``(0, 1)`` both).
        cov : float or array_like, default 0.0
            Via-point covariance: a float ``s >= 0`` (``s * I``), an (m, m) matrix shared by all
            via-points, a (K, m, m) stack, or the full (K*m, K*m) matrix. Zero is allowed as long
            as ``S`` is non-singular.

        Returns
        -------
        ProMP

        Raises
        ------
        ValueError
            Bad shapes or values, unknown DoFs, times outside the phase range, or a singular
            update (e.g. the same exact via-point twice, or a degenerate ``Sigma_w`` with
            ``cov = 0``).
        """
        derivs = _check_derivatives(derivative)
        all_dofs = dofs is None
        dofs = None if all_dofs else self._check_dofs(dofs)
        times = self.basis.phase.check_times(t)
        K, m = len(times), (self.n_dofs if all_dofs else len(dofs)) * len(derivs)
        y = self._check_targets(y, K, m)
        noise = self._check_via_cov(cov, K, m)
        if derivs == (0,):
            # positions only: H = (rows phi_k in the blocks of the observed DoFs) is never built;
            # H Sigma, H Sigma H^T and H mu come from the (K, B) features and the (D, B, DB) view
            # of Sigma, a factor D fewer flops than with the dense H
            HS, S, Hmu, h2 = self._position_products(times, dofs)
        else:
            H = self._via_rows(times, derivs, dofs)  # (Km, DB)
            HS = H @ self.cov  # (Km, DB)
            S = HS @ H.T
            Hmu = H @ self.mean
            h = H.ravel()
            h2 = float(h @ h)
        S += noise  # only its lower triangle is read below
        L = self._innovation_factor(S, h2)
        from scipy.linalg.lapack import dtrtrs

        # S = L L^T: with [r | G] = L^{-1} [y - H mu | H Sigma] (one triangular solve),
        # mu' = mu + G^T r and Sigma' = Sigma - G^T G (a symmetric rank-Km downdate, exactly
        # symmetric as computed)
        rhs = np.empty((K * m, 1 + self.n_weights), order="F")  # LAPACK's layout: no copy
        rhs[:, 0] = y.reshape(K * m) - Hmu
        rhs[:, 1:] = HS
        sol = dtrtrs(L, rhs, lower=1, overwrite_b=1)[0]
        G = sol[:, 1:]
        mean = self.mean + G.T @ sol[:, 0]
        cov_new = G.T @ G  # numpy's syrk path: exactly symmetric
        np.subtract(self.cov, cov_new, out=cov_new)
        # the result is this primitive's own algebra: wrap it without re-checking cov_new (the
        # user's y, cov, t and dofs were validated above)
        return ProMP._trusted(self.basis, self.n_dofs, mean, cov_new, self.obs_cov)

    def _innovation_factor(self, S, h2):
        """Lower Cholesky factor L of the innovation covariance S (its lower triangle is read).

        ValueError if S is singular to working precision, judged against the scale S would have
        if Sigma_w were not degenerate along H (``h2`` = |H|_F^2, which bounds the largest squared
        row norm of H from above, at most K*m times over): a Cholesky pivot below it or a failed
        factorisation; only then are the eigenvalues computed, for the message.
        """
        scale = max(float(S.diagonal().max()), h2 * self._cov_absmax())
        from scipy.linalg.lapack import dpotrf

        L, info = dpotrf(S, lower=1, clean=1)
        if scale <= 0 or info != 0 or float(L.diagonal().min()) ** 2 <= _SINGULAR_RTOL * scale:
            S = 0.5 * (S + S.T)
            eig = np.linalg.eigvalsh(S)
            raise ValueError(
                "singular conditioning update: S = cov + H Sigma_w H^T is singular "
                f"(eigenvalues in [{eig[0]:.3e}, {eig[-1]:.3e}]); the via-points are redundant or "
                "not determined by the primitive at those times. Use a positive via-point cov, "
                "drop duplicate via-points, or fit with reg_covar > 0"
            )
        return L

    def _position_products(self, times, dofs):
        """``H Sigma`` (Km, DB), ``H Sigma H^T`` (Km, Km), ``H mu`` (Km,) and ``|H|_F^2`` for
        position observations of the DoFs ``dofs`` (None: all) at validated times; rows ordered
        (time, DoF) as in :meth:`_via_rows`."""
        basis = self.basis
        phi = basis._phi_of_z(basis.phase.speed * times)  # (K, B)
        K, B = phi.shape
        D, n = self.n_dofs, self.n_weights
        cov3 = self.cov.reshape(D, B, n)
        mean2 = self.mean.reshape(D, B)
        if dofs is not None:
            cov3, mean2 = cov3[dofs], mean2[dofs]
        nd = cov3.shape[0]
        # (K, B) x (nd, B, n) -> (nd, K, n) -> rows (k, j)
        HS = np.matmul(phi, cov3)
        HS = HS.reshape(K * nd, n) if K == 1 else HS.transpose(1, 0, 2).reshape(K * nd, n)
        HS4 = HS.reshape(K * nd, D, B)
        if dofs is not None:
            HS4 = HS4[:, dofs, :]
        # (Km, nd, B) x (B, K) -> (Km, nd, K) -> columns (l, i)
        S = np.matmul(HS4, phi.T)
        S = S.reshape(K * nd, nd) if K == 1 else S.transpose(0, 2, 1).reshape(K * nd, K * nd)
        Hmu = (phi @ mean2.T).reshape(K * nd)  # (K, nd): rows (k, j)
        return HS, S, Hmu, nd * float(np.vdot(phi, phi))

    def _cov_absmax(self):
        """``max |Sigma_w|``, computed once per (immutable) primitive."""
        value = self.__dict__.get("_absmax")
        if value is None:
            value = float(np.max(np.abs(self.cov))) if self.cov.size else 0.0
            self.__dict__["_absmax"] = value
        return value

    def _via_rows(self, times, derivs, dofs):
        """Observation matrix ``H`` (K*m, D*B) of validated times, derivative-major rows per time.

        ``dofs`` is a validated index array, or None for all DoFs in order.

        Built directly from the (K, B) features instead of the full block-diagonal ``Psi_t``:
        row ``(k, j)`` holds ``phi_k`` (or its time derivative) in the columns of DoF ``dofs[j]``.
        """
        basis = self.basis
        z = basis.phase.speed * times
        if derivs == (0,):
            feats = basis._phi_of_z(z)[:, None, :]  # (K, 1, B)
        else:
            phi, dphi_dz = basis._phi_and_dphidz_of_z(z)
            by_order = {0: phi, 1: dphi_dz * basis.phase.speed}
            feats = np.stack([by_order[k] for k in derivs], axis=1)  # (K, len(derivs), B)
        eye = self.__dict__.get("_eye")
        if eye is None:
            eye = self.__dict__["_eye"] = np.eye(self.n_dofs)
        select = eye if dofs is None else eye[dofs]  # (nd, D): row j picks DoF dofs[j]
        K, nd = len(times), select.shape[0]
        # H[k, i, j, d, b] = feats[k, i, b] * [d == dofs[j]]
        H = feats[:, :, None, None, :] * select[None, None, :, :, None]
        return H.reshape(K * len(derivs) * nd, self.n_weights)

    @staticmethod
    def _check_targets(y, K, m):
        y = _floats("y", y, (0, 1, 2))
        if y.ndim == 2 and y.shape == (K, m):
            return y
        if y.ndim == 1 and K == 1 and y.shape[0] == m:
            return y.reshape(1, m)
        if y.ndim == 1 and m == 1 and y.shape[0] == K:
            return y.reshape(K, 1)
        if y.ndim == 0 and K == 1 and m == 1:
            return y.reshape(1, 1)
        raise ValueError(
            f"y must have shape (K, m) = ({K}, {m}) for K via-point times and m = len(dofs) * "
            f"len(derivative) observed values, got {y.shape}"
        )

    @staticmethod
    def _check_via_cov(cov, K, m):
        if type(cov) is not np.ndarray and isinstance(cov, numbers.Real) and not isinstance(cov, bool):
            return check_positive("cov", cov, allow_zero=True) * np.eye(K * m)
        arr = _floats("cov", cov, (2, 3))
        if arr.shape == (m, m):
            block = _check_psd("cov", arr, (m, m), copy=False, checked=True)  # only read below
            if K == 1:
                return block
            full = np.zeros((K, m, K, m))
            idx = np.arange(K)
            full[idx, :, idx, :] = block  # block diagonal
            return full.reshape(K * m, K * m)
        if arr.shape == (K * m, K * m):
            return _check_psd("cov", arr, (K * m, K * m), checked=True)
        if arr.shape == (K, m, m):
            full = np.zeros((K * m, K * m))
            for k in range(K):  # K via-points: a handful, not a hot loop
                full[k * m:(k + 1) * m, k * m:(k + 1) * m] = _check_psd(f"cov[{k}]", arr[k], (m, m))
            return full
        raise ValueError(
            f"cov must be a float >= 0, an ({m}, {m}) matrix, a ({K}, {m}, {m}) stack or a "
            f"({K * m}, {K * m}) matrix; got shape {arr.shape}"
        )

