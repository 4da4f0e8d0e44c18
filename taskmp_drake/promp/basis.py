"""Time, phase and basis functions of ProMPs (thesis Sec. 2.3, Eq. 6-10).

:class:`Phase` maps time to phase, :class:`Basis` gives the normalised Gaussian or Von Mises
features, their time derivatives, the block-diagonal multi-DoF basis and the ridge regression of
trajectories onto weights.
"""

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from taskmp_drake._checks import as_float_array, check_int, check_positive

from ._inputs import _floats

# Relative slack on the phase range, so that e.g. ``np.linspace(0, 1 / speed, T)`` is accepted.
_TIME_SLACK = 1e-9


class Phase:
    """Linear phase ``z(t) = speed * t``, valid for ``t in [0, 1 / speed]`` (so ``z in [0, 1]``).

    Parameters
    ----------
    speed : float, default 1.0
        Phase velocity ``dz/dt`` (> 0). ``speed = 2`` executes the movement in half the time.
    """

    def __init__(self, speed: float = 1.0) -> None:
        self.speed = check_positive("speed", speed)

    @property
    def duration(self):
        """Length ``1 / speed`` of the valid time range."""
        return 1.0 / self.speed

    def check_times(self, t: ArrayLike, name: str = "t") -> np.ndarray:
        """Validate times and return them as a new float array of shape (T,).

        Parameters
        ----------
        t : float or array_like, shape (T,)
            Times; a scalar is treated as one time.

        Raises
        ------
        ValueError
            If ``t`` is not 0-D/1-D, is empty, is not finite, or lies outside ``[0, 1/speed]``.
        """
        if type(t) is float and math.isfinite(t) and -_TIME_SLACK * self.duration <= t \
                <= (1.0 + _TIME_SLACK) * self.duration:
            return np.array([t])  # one plain time in range: the common case, decided cheaply
        arr = _floats(name, t, (0, 1))
        arr = np.array(arr, dtype=float, ndmin=1)  # a copy: the caller's array is never touched
        if arr.size == 0:
            raise ValueError(f"{name} must contain at least one time, got an empty array")
        slack = _TIME_SLACK * self.duration
        lo, hi = (arr[0], arr[0]) if arr.size == 1 else (arr.min(), arr.max())
        if lo < -slack or hi > self.duration + slack:
            raise ValueError(
                f"{name} must lie in the phase range [0, {self.duration:g}] (1/speed, speed="
                f"{self.speed:g}); got values in [{lo:g}, {hi:g}]"
            )
        return arr

    def z(self, t: ArrayLike) -> np.ndarray:
        """Phase ``z(t)``, shape (T,)."""
        return self.speed * self.check_times(t)

    def z_dot(self, t: ArrayLike) -> np.ndarray:
        """Phase velocity ``dz/dt``, shape (T,) (constant ``speed``)."""
        return np.full(self.check_times(t).shape, self.speed)

    def __eq__(self, other):
        if not isinstance(other, Phase):
            return NotImplemented
        return self.speed == other.speed

    def __hash__(self):
        return hash(("Phase", self.speed))

    def __repr__(self):
        return f"Phase(speed={self.speed!r})"


class Basis:
    """Normalised basis functions ``phi_i(z) = b_i(z) / sum_j b_j(z)`` over a :class:`Phase`.

    Parameters
    ----------
    n_basis : int
        Number of basis functions B (>= 1).
    kind : {"gaussian", "vonmises"}
        ``"gaussian"`` (strokes, Eq. 9): ``b_i = exp(-(z - c_i)^2 / (2 h))`` with centres
        ``c_i = linspace(0, 1, B)`` (no margin beyond [0, 1]; the normalisation keeps the edge
        functions at full height). ``"vonmises"`` (rhythmic, Eq. 10):
        ``b_i = exp(cos(2 pi (z - c_i)) / h)`` with centres ``c_i = i / B`` (period 1, so 0 and 1
        are the same point).
    width : float, optional
        ``h`` (> 0). Default: Gaussian ``h = 0.5 * dc^2`` with centre spacing ``dc = 1/(B-1)``
        (``h = 1`` for B = 1), i.e. a standard deviation of 0.71 spacings; Von Mises
        ``h = 2 pi^2 / B^2``, the same local curvature as that Gaussian with spacing ``1/B``.
    phase : Phase, optional
        Default ``Phase(1.0)`` (times in [0, 1]).

    Notes
    -----
    The normalised basis is evaluated in log space (``log b_i`` minus its row maximum), so wide
    phase ranges and narrow widths do not underflow. Its derivative is analytic:
    ``dphi_i/dz = phi_i (a_i' - sum_j phi_j a_j')`` with ``a_i = log b_i``, and
    ``dphi/dt = dphi/dz * dz/dt``.
    """

    KINDS = ("gaussian", "vonmises")

    def __init__(self, n_basis: int, kind: str = "gaussian", width: float | None = None, phase=None) -> None:
        self.n_basis = check_int("n_basis", n_basis, minimum=1)
        if not isinstance(kind, str) or kind not in self.KINDS:
            raise ValueError(f"kind must be one of {self.KINDS}, got {kind!r}")
        self.kind = kind
        if phase is None:
            phase = Phase()
        if not isinstance(phase, Phase):
            raise TypeError(f"phase must be a Phase, got {type(phase).__name__}")
        self.phase = phase
        B = self.n_basis
        if kind == "gaussian":
            centres = np.linspace(0.0, 1.0, B) if B > 1 else np.array([0.5])
            default = 0.5 / (B - 1) ** 2 if B > 1 else 1.0
        else:
            centres = np.arange(B) / B
            default = 2.0 * np.pi**2 / B**2
        self.width = default if width is None else check_positive("width", width)
        self.centres = centres
        self.centres.setflags(write=False)

    # ------------------------------------------------------------------ features
    def _log_b_and_slope(self, z):
        """``a = log b`` and ``da/dz``, both shape (T, B), for phases z of shape (T,)."""
        diff = z[:, None] - self.centres[None, :]  # (T, B)
        if self.kind == "gaussian":
            return -(diff**2) / (2.0 * self.width), -diff / self.width
        angle = 2.0 * np.pi * diff
        return np.cos(angle) / self.width, -2.0 * np.pi * np.sin(angle) / self.width

    def _phi_and_dphidz(self, t):
        return self._phi_and_dphidz_of_z(self.phase.z(t))

    def _phi_of_z(self, z):
        """Normalised features of phases z (T,) without their derivative: shape (T, B)."""
        diff = z[:, None] - self.centres
        if self.kind == "gaussian":
            a = diff * diff * (-0.5 / self.width)
        else:
            a = np.cos(2.0 * np.pi * diff) / self.width
        e = np.exp(a - a.max(axis=1, keepdims=True))
        return e / e.sum(axis=1, keepdims=True)

    def _phi_and_dphidz_of_z(self, z):
        a, slope = self._log_b_and_slope(z)
        e = np.exp(a - a.max(axis=1, keepdims=True))
        phi = e / e.sum(axis=1, keepdims=True)  # (T, B), rows sum to one
        dphi_dz = phi * (slope - np.sum(phi * slope, axis=1, keepdims=True))  # (T, B)
        return phi, dphi_dz

    def features(self, t: ArrayLike) -> np.ndarray:
        """Normalised basis ``phi(z(t))`` at times ``t`` (T,): shape (T, B), each row sums to one."""
        return self._phi_and_dphidz(t)[0]

    def features_dot(self, t: ArrayLike) -> np.ndarray:
        """Time derivative ``d phi(z(t)) / dt = phi'(z) * dz/dt`` at times ``t`` (T,): shape (T, B).

        Each row sums to zero (the rows of :meth:`features` sum to one at every time).
        """
        dphi_dz = self._phi_and_dphidz(t)[1]
        return dphi_dz * self.phase.z_dot(t)[:, None]

    def _features_of(self, t, derivative):
        if isinstance(derivative, bool) or derivative not in (0, 1):
            raise ValueError(f"derivative must be 0 (positions) or 1 (velocities), got {derivative!r}")
        return self.features(t) if derivative == 0 else self.features_dot(t)

    def block_features(self, t: ArrayLike, n_dofs: int, derivative: int | Sequence[int] = 0) -> np.ndarray:
        """Block-diagonal multi-DoF basis ``Psi_t = I_D (x) phi_t`` so that ``Y[t] = Psi[t] @ w``.

        Parameters
        ----------
        t : array_like, shape (T,)
        n_dofs : int
            Number of DoFs D.
        derivative : {0, 1}
            0 for positions, 1 for velocities.

        Returns
        -------
        psi : ndarray, shape (T, D, D*B)
            ``psi[t, d, d*B + b] = phi[t, b]``, zero elsewhere.
        """
        D = check_int("n_dofs", n_dofs, minimum=1)
        phi = self._features_of(t, derivative)
        T, B = phi.shape
        # (D, D) x (T, B) -> (T, D, D, B): psi[t, d, e, b] = delta_de phi[t, b]
        psi = np.einsum("de,tb->tdeb", np.eye(D), phi)
        return psi.reshape(T, D, D * B)

    # ------------------------------------------------------------------ regression
    def weights(self, t, Y, ridge=1e-10, via_times=None, via_values=None):
        """Ridge-regression weights of one or many demonstrations (Eq. 6), stacked per joint.

        Plain fit (the thesis's Eq. 6, ``via_times`` None):
        ``W_d = (Phi^T Phi + ridge I)^{-1} Phi^T Y_d`` for every demonstration and DoF with one
        Cholesky factorisation and one triangular solve for all of them.

        Via-exact fit (``via_times`` given): the same ridge cost subject to the equalities
        ``phi(t_v)^T W_d = y_d(t_v)`` at every via time, so the weights reproduce the via postures
        exactly (a plain fit of a profile the basis does not span misses them, e.g. by a factor
        0.998957 for the 10-function basis and the via-point profile). Solved as one KKT system
        ``[[Phi^T Phi + ridge I, A^T], [A, 0]] [W; nu] = [Phi^T Y; b]`` (``A`` the (V, B) features at
        the via times), factorised once for every demonstration and DoF.

        Parameters
        ----------
        t : array_like, shape (T,)
            Sample times, shared by all demonstrations.
        Y : array_like, shape (T, D) or (N, T, D)
            Positions of one or N demonstrations.
        ridge : float, default 1e-10
            Ridge ``lambda`` (>= 0). With 0, ``Phi^T Phi`` must be positive definite (T >= B
            distinct times).
        via_times : array_like, shape (V,), optional
            Times at which the fit must pass exactly through ``via_values`` (V <= B, distinct).
        via_values : array_like, shape (V, D) or (N, V, D), optional
            Positions at the via times (required with ``via_times``; (V, D) only for one
            demonstration).

        Returns
        -------
        W : ndarray, shape (D*B,) or (N, D*B)
            ``W[..., d*B:(d+1)*B]`` are the weights of DoF d.
        """
        phi = self.features(t)
        T, B = phi.shape
        Y = as_float_array("Y", Y, ndim=(2, 3))
        single = Y.ndim == 2
        Y3 = Y[None] if single else Y
        if Y3.shape[1] != T:
            raise ValueError(
                f"Y must have shape (T, D) or (N, T, D) with T = len(t) = {T}, got {Y.shape}"
            )
        if Y3.shape[0] == 0 or Y3.shape[2] == 0:
            raise ValueError(f"Y must have at least one demonstration and one DoF, got {Y.shape}")
        ridge = check_positive("ridge", ridge, allow_zero=True)
        N, _, D = Y3.shape
        gram = phi.T @ phi + ridge * np.eye(B)  # (B, B)
        # (T, B) x (N, T, D) -> (B, N, D): right-hand sides Phi^T Y for every demo and DoF
        rhs = np.einsum("tb,ntd->bnd", phi, Y3)
        if via_times is None:
            if via_values is not None:
                raise ValueError("via_values given without via_times")
            from scipy.linalg import cho_factor, cho_solve  # scipy.linalg on first use (cheap --help)

            try:
                factor = cho_factor(gram, lower=True)
            except np.linalg.LinAlgError:
                raise ValueError(
                    f"Phi^T Phi + ridge*I is singular (T={T} times, B={B} basis functions, "
                    f"ridge={ridge:g}); use more distinct times or a positive ridge"
                ) from None
            sol = cho_solve(factor, rhs.reshape(B, N * D)).reshape(B, N, D)
        else:
            sol = self._via_exact_solve(gram, rhs, via_times, via_values, N, D, single)
        W = sol.transpose(1, 2, 0).reshape(N, D * B)  # stacked per joint
        return W[0] if single else W

    def _via_exact_solve(self, gram, rhs, via_times, via_values, N, D, single):
        """The KKT solve of the via-exact fit: (B, N, D) weights for rhs Phi^T Y of (B, N, D)."""
        B = self.n_basis
        tv = as_float_array("via_times", via_times, ndim=1)
        V = tv.shape[0]
        if V == 0 or V > B or len(np.unique(tv)) != V:
            raise ValueError(f"via_times must hold 1 to B = {B} distinct times, got {tv}")
        if via_values is None:
            raise ValueError("via_times given without via_values")
        b = as_float_array("via_values", via_values, ndim=(2, 3))
        if b.ndim == 2:
            if not single and N != 1:
                raise ValueError(f"via_values must have shape (N, V, D) = ({N}, {V}, {D}) for "
                                 f"{N} demonstrations, got {b.shape}")
            b = b[None]
        if b.shape != (N, V, D):
            raise ValueError(f"via_values must have shape (N, V, D) = ({N}, {V}, {D}), "
                             f"got {b.shape}")
        from scipy.linalg import lu_factor, lu_solve  # scipy.linalg on first use (cheap --help)

        A = self.features(tv)  # (V, B)
        kkt = np.zeros((B + V, B + V))
        kkt[:B, :B] = gram
        kkt[:B, B:] = A.T
        kkt[B:, :B] = A
        right = np.concatenate([rhs.reshape(B, N * D), b.transpose(1, 0, 2).reshape(V, N * D)])
        try:
            with np.errstate(all="raise"):
                lu = lu_factor(kkt, check_finite=False)
            if np.any(np.abs(np.diag(lu[0])) <= np.finfo(float).eps * np.abs(kkt).max()):
                raise np.linalg.LinAlgError
            sol = lu_solve(lu, right, check_finite=False)
        except (np.linalg.LinAlgError, FloatingPointError):
            raise ValueError(f"the via-exact KKT system is singular (B={B}, via times {tv}); "
                             "use a positive ridge or fewer via times") from None
        return sol[:B].reshape(B, N, D)

    def _weights_per_grid(self, times, Y, starts, ridge=1e-10, residuals=False):
        """Ridge weights of N demonstrations, each on its own time grid (concatenated rows).

        ``times`` (S,), ``Y`` (S, D) and ``starts`` (N,) as from the per-demonstration split of
        :meth:`ProMP.fit`. Every demo gets its own Gram matrix ``Phi_n^T Phi_n + ridge I``,
        accumulated for all demos at once with ``np.add.reduceat`` and solved as one batch.
        Returns ``W`` (N, D*B) and, if ``residuals``, the per-DoF mean squared fit residual (D,).
        """
        phi = self.features(times)  # (S, B)
        S, B = phi.shape
        if Y.shape[0] == 0 or Y.shape[1] == 0:
            raise ValueError(f"Y must have at least one sample and one DoF, got {Y.shape}")
        lengths = np.diff(np.append(starts, S))
        if np.any(lengths == 0):
            raise ValueError(f"demonstration {int(np.argmax(lengths == 0))} has no samples")
        ridge = check_positive("ridge", ridge, allow_zero=True)
        N, D = len(starts), Y.shape[1]
        # (S, B, B) outer products summed per demo -> (N, B, B); (S, B, D) likewise -> (N, B, D)
        gram = np.add.reduceat(phi[:, :, None] * phi[:, None, :], starts, axis=0)
        gram += ridge * np.eye(B)
        rhs = np.add.reduceat(phi[:, :, None] * Y[:, None, :], starts, axis=0)
        try:
            np.linalg.cholesky(gram)
        except np.linalg.LinAlgError:
            bad = int(np.argmin(np.linalg.eigvalsh(gram)[:, 0]))
            raise ValueError(
                f"Phi^T Phi + ridge*I of demonstration {bad} is singular ({lengths[bad]} times, "
                f"B={B} basis functions, ridge={ridge:g}); use more distinct times or a positive "
                "ridge"
            ) from None
        sol = np.linalg.solve(gram, rhs)  # (N, B, D)
        W = sol.transpose(0, 2, 1).reshape(N, D * B)  # stacked per joint
        if not residuals:
            return W, None
        demo = np.repeat(np.arange(N), lengths)  # (S,) demo of every row
        fitted = np.einsum("sb,sbd->sd", phi, sol[demo])
        return W, np.mean((Y - fitted) ** 2, axis=0)

    def trajectories(self, t: ArrayLike, W: ArrayLike, n_dofs: int,
                     derivative: int | Sequence[int] = 0) -> np.ndarray:
        """Positions (or velocities) ``Psi_t W`` of one or many weight vectors.

        Parameters
        ----------
        t : array_like, shape (T,)
        W : array_like, shape (D*B,) or (N, D*B)
            Weights stacked per joint.
        n_dofs : int
            D.
        derivative : {0, 1}

        Returns
        -------
        Y : ndarray, shape (T, D) or (N, T, D)
        """
        D = check_int("n_dofs", n_dofs, minimum=1)
        phi = self._features_of(t, derivative)
        B = self.n_basis
        W = as_float_array("W", W, ndim=(1, 2))
        if W.shape[-1] != D * B:
            raise ValueError(
                f"W must have D*B = {D}*{B} = {D * B} columns (weights stacked per joint), "
                f"got shape {W.shape}"
            )
        W3 = W.reshape(-1, D, B)
        # (T, B) x (N, D, B) -> (N, T, D)
        Y = np.einsum("tb,ndb->ntd", phi, W3)
        return Y[0] if W.ndim == 1 else Y

    def __eq__(self, other):
        """Equal when they give the same features: same count, kind, exact width and phase."""
        if not isinstance(other, Basis):
            return NotImplemented
        return (self.n_basis, self.kind, self.width, self.phase) == (
            other.n_basis, other.kind, other.width, other.phase
        )

    def __hash__(self):
        return hash(("Basis", self.n_basis, self.kind, self.width, self.phase))

    def __repr__(self):
        return (
            f"Basis(n_basis={self.n_basis}, kind={self.kind!r}, width={self.width:.4g}, "
            f"phase={self.phase!r})"
        )
