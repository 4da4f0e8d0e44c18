"""Probabilistic Movement Primitives (ProMPs, thesis Sec. 2.3, Eq. 5-21).

Three layers, kept apart (as in MP_PyTorch):

* :class:`Phase` maps time to phase, ``z(t) = speed * t`` on ``t in [0, 1/speed]``;
* :class:`Basis` gives the normalised Gaussian (Eq. 8-9) or Von Mises (Eq. 10) features
  ``phi(z(t))`` of shape (T, B), their time derivatives, the ridge regression of Eq. 6 and the
  block-diagonal multi-DoF basis ``Psi_t = I_D (x) phi_t``;
* :class:`ProMP` is the Gaussian ``N(w | mu_w, Sigma_w)`` over stacked weights with its marginal
  (Eq. 17), sampling and conditioning on via-points; :func:`coactivate` (Eq. 18, 20-21) and
  :func:`blend` (Eq. 19-21) combine several primitives per time step.

Weights are stacked per joint: ``w = [w_dof0 (B); w_dof1 (B); ...]`` of length ``D * B``, so the
position of DoF ``d`` at time ``t`` is ``phi_t @ w[d*B:(d+1)*B]``. Every function takes a 1-D time
array and never writes to it.
"""

import math
import numbers
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from taskmp_drake._checks import (
    as_float_array,
    check_int,
    check_positive,
    check_random_state,
)

__all__ = ["Phase", "Basis", "ProMP", "Marginal", "coactivate", "blend"]

# Relative slack on the phase range, so that e.g. ``np.linspace(0, 1 / speed, T)`` is accepted.
_TIME_SLACK = 1e-9


def _floats(name, value, ndim):
    """Fast path of :func:`as_float_array` for the per-call arguments of the operators.

    Accepts real numeric input of the allowed dimensionality with finite entries; anything else
    (complex, non-numeric, wrong ndim, NaN/inf) is handed to :func:`as_float_array`, which raises
    its usual error.
    """
    kind = getattr(getattr(value, "dtype", None), "kind", None)
    if kind in ("f", "i", "u") or (kind is None and isinstance(value, (float, int, list, tuple))):
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            arr = None
        if arr is not None and arr.ndim in ndim and np.isfinite(arr).all():
            return arr
    return as_float_array(name, value, ndim=ndim)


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
        """Normalised basis ``phi(z(t))``.

        Parameters
        ----------
        t : array_like, shape (T,)

        Returns
        -------
        phi : ndarray, shape (T, B)
            Each row sums to one.
        """
        return self._phi_and_dphidz(t)[0]

    def features_dot(self, t: ArrayLike) -> np.ndarray:
        """Time derivative ``d phi(z(t)) / dt = phi'(z) * dz/dt``.

        Parameters
        ----------
        t : array_like, shape (T,)

        Returns
        -------
        phi_dot : ndarray, shape (T, B)
            Each row sums to zero.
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


# ====================================================================== primitive
def _check_derivatives(derivative):
    """Normalise ``derivative`` (0, 1, or a sequence of them) to a tuple such as (0,) or (0, 1)."""
    if type(derivative) is int and derivative in (0, 1):  # the common case, decided cheaply
        return (derivative,)
    if isinstance(derivative, numbers.Integral) and not isinstance(derivative, bool):
        derivs = (int(derivative),)
    elif isinstance(derivative, (tuple, list)) and len(derivative) > 0:
        derivs = tuple(derivative)
    else:
        raise ValueError(
            f"derivative must be 0, 1 or a non-empty sequence of them such as (0, 1), got {derivative!r}"
        )
    if any(isinstance(d, bool) or d not in (0, 1) for d in derivs) or len(set(derivs)) != len(derivs):
        raise ValueError(
            f"derivative entries must be distinct values from {{0 (positions), 1 (velocities)}}, "
            f"got {derivative!r}"
        )
    return tuple(int(d) for d in derivs)


def _check_psd(name, matrix, shape, copy=True, checked=False):
    """Validate a symmetric positive semi-definite matrix; return it symmetrised.

    Tolerances are relative to ``max(1, max |M_ij|)``: asymmetry up to 1e-10 and eigenvalues down
    to -1e-9 of it are accepted as rounding. The common case (exactly symmetric, positive
    definite) is decided by one Cholesky factorisation; eigenvalues are computed only for
    singular or indefinite input. With ``copy=False`` an exactly symmetric input may be returned
    as is (callers that only read it).
    """
    M = matrix if checked else _floats(name, matrix, (2,))
    if M.shape != shape:
        M = as_float_array(name, M, ndim=2, shape=shape)  # raises the shape error
    if not M.size:
        return M.copy()
    if (M == M.T).all():
        from scipy.linalg.lapack import dpotrf

        if dpotrf(M, lower=1)[1] == 0:  # positive definite (dpotrf works on its own copy)
            return M.copy() if copy else M
        M = M.copy()
        scale = max(1.0, float(np.abs(M).max()))
    else:
        scale = max(1.0, float(np.abs(M).max()))
        asym = float(np.abs(M - M.T).max())
        if asym > 1e-10 * scale:
            raise ValueError(f"{name} must be symmetric; max |M - M^T| = {asym:.3e}")
        M = 0.5 * (M + M.T)
    lo = float(np.linalg.eigvalsh(M)[0])
    if lo < -1e-9 * scale:
        raise ValueError(f"{name} must be positive semi-definite; its smallest eigenvalue is {lo:.3e}")
    return M


def _per_demo_grids(t, Y):
    """``None`` for one shared time grid, else (times, Y, starts) concatenated over demos.

    Per-demonstration grids are a 2-D ``t`` of shape (N, T) with ``Y`` of shape (N, T, D), or
    sequences of N 1-D time arrays and N (T_n, D) arrays. ``times`` is (sum T_n,), ``Y`` is
    (sum T_n, D) and ``starts`` (N,) the first row of each demonstration.
    """
    if isinstance(t, (list, tuple)) and not isinstance(Y, (list, tuple)):
        t = as_float_array("t", t, ndim=(1, 2))
        if t.ndim == 1:
            return None
    if isinstance(t, np.ndarray) and t.ndim == 2 and not isinstance(Y, (list, tuple)):
        t = as_float_array("t", t, ndim=2)
        Y = as_float_array("Y", Y, ndim=3)
        if Y.shape[:2] != t.shape:
            raise ValueError(
                f"with one time grid per demonstration t has shape (N, T) = {t.shape}, so Y must "
                f"have shape (N, T, D) = ({t.shape[0]}, {t.shape[1]}, D); got {Y.shape}"
            )
        N, T, D = Y.shape
        return t.reshape(N * T), Y.reshape(N * T, D), np.arange(N) * T
    if isinstance(Y, (list, tuple)):
        if not isinstance(t, (list, tuple)) or len(t) != len(Y):
            raise ValueError(
                "when Y is a sequence of demonstrations, t must be a sequence of the same length "
                f"(one time grid per demonstration); got {type(t).__name__} for {len(Y)} demos"
            )
        if len(Y) == 0:
            raise ValueError("Y must contain at least one demonstration")
        ts = [as_float_array(f"t[{n}]", tn, ndim=1) for n, tn in enumerate(t)]
        ys = [as_float_array(f"Y[{n}]", yn, ndim=2) for n, yn in enumerate(Y)]
        D = ys[0].shape[1]
        for n, (tn, yn) in enumerate(zip(ts, ys)):
            if yn.shape != (tn.shape[0], D):
                raise ValueError(
                    f"Y[{n}] must have shape (len(t[{n}]), D) = ({tn.shape[0]}, {D}), got {yn.shape}"
                )
        lengths = np.array([tn.shape[0] for tn in ts])
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        return np.concatenate(ts), np.concatenate(ys), starts
    return None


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
        # scale S would have if Sigma_w were not degenerate along H: judges "numerically zero".
        # A Cholesky pivot below it (or a failed factorisation) means S is singular to working
        # precision; only then are the eigenvalues computed, for the message.
        # (|H|_F^2 bounds the largest squared row norm of H from above, at most K*m times over)
        scale = max(float(S.diagonal().max()), h2 * self._cov_absmax())
        from scipy.linalg.lapack import dpotrf, dtrtrs

        L, info = dpotrf(S, lower=1, clean=1)
        if scale <= 0 or info != 0 or float(L.diagonal().min()) ** 2 <= 1e-11 * scale:
            S = 0.5 * (S + S.T)
            eig = np.linalg.eigvalsh(S)
            raise ValueError(
                "singular conditioning update: S = cov + H Sigma_w H^T is singular "
                f"(eigenvalues in [{eig[0]:.3e}, {eig[-1]:.3e}]); the via-points are redundant or "
                "not determined by the primitive at those times. Use a positive via-point cov, "
                "drop duplicate via-points, or fit with reg_covar > 0"
            )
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
        K, B, nd = len(times), basis.n_basis, select.shape[0]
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


# ====================================================================== combination
def _marginals_of(promps, t, derivs):
    """Stack the marginals of ProMPs (or ready Marginals): means (I, T, m), covs (I, T, m, m)."""
    if isinstance(promps, (ProMP, Marginal)) or not isinstance(promps, (list, tuple)):
        raise TypeError("promps must be a list or tuple of ProMP or Marginal objects")
    if len(promps) == 0:
        raise ValueError("promps must contain at least one primitive")
    means, covs = [], []
    for i, p in enumerate(promps):
        if isinstance(p, ProMP):
            mean, cov = p.marginal(t, derivative=derivs)
        elif isinstance(p, Marginal):
            mean = as_float_array(f"promps[{i}].mean", p.mean, ndim=2)
            cov = as_float_array(f"promps[{i}].cov", p.cov, ndim=3)
            if cov.shape != mean.shape + mean.shape[-1:]:
                raise ValueError(
                    f"promps[{i}] has mean {mean.shape} and cov {cov.shape}; expected (T, m) and (T, m, m)"
                )
        else:
            raise TypeError(f"promps[{i}] must be a ProMP or a Marginal, got {type(p).__name__}")
        if means and mean.shape != means[0].shape:
            raise ValueError(
                f"all primitives must give marginals of the same shape (same T and DoFs); "
                f"promps[0] gives {means[0].shape}, promps[{i}] gives {mean.shape}"
            )
        means.append(mean)
        covs.append(cov)
    return np.stack(means), np.stack(covs)


def blend(promps, t: ArrayLike, activations: ArrayLike, derivative: int | Sequence[int] = 0) -> "Marginal":
    """Blend primitives with time-varying activations (Eq. 19-21), per time step.

    ``p_new(y_t) ∝ prod_i p_i(y_t)^{alpha_t^i}`` is the Gaussian with precision
    ``Lambda_t = sum_i alpha_t^i Sigma_t^i^{-1}`` and mean
    ``mu_t = Lambda_t^{-1} sum_i alpha_t^i Sigma_t^i^{-1} mu_t^i`` (Eq. 21 with its slip fixed,
    ``(Sigma/alpha)^{-1}`` written as ``alpha Sigma^{-1}``). A primitive with ``alpha_t^i = 0`` is
    absent at t (its covariance there is not even factorised).

    Parameters
    ----------
    promps : list of ProMP or Marginal
        Primitives with the same number of DoFs; a :class:`Marginal` must have T = len(t).
    t : array_like, shape (T,)
    activations : array_like, shape (I,) or (T, I)
        ``alpha_t^i >= 0``; a 1-D array is used at every time. Every time needs at least one
        positive activation.
    derivative : 0, 1 or sequence, default 0
        Which derivatives form ``y_t`` (``(0, 1)`` for positions and velocities).

    Returns
    -------
    Marginal
        ``mean`` (T, m) and ``cov`` (T, m, m).
    """
    derivs = _check_derivatives(derivative)
    means, covs = _marginals_of(promps, t, derivs)  # (I, T, m), (I, T, m, m)
    I, T, m = means.shape
    times = np.array(as_float_array("t", t, ndim=(0, 1)), dtype=float, ndmin=1)
    if times.shape != (T,):
        raise ValueError(f"t must have shape ({T},) to match the primitives' marginals, got {times.shape}")
    alpha = as_float_array("activations", activations, ndim=(1, 2))
    if alpha.ndim == 1:
        if alpha.shape != (I,):
            raise ValueError(f"activations must have shape ({I},) or ({T}, {I}), got {alpha.shape}")
        alpha = np.broadcast_to(alpha, (T, I))
    elif alpha.shape != (T, I):
        raise ValueError(f"activations must have shape ({I},) or ({T}, {I}), got {alpha.shape}")
    if np.any(alpha < 0):
        raise ValueError("activations must be >= 0")
    dead = ~np.any(alpha > 0, axis=1)
    if np.any(dead):
        raise ValueError(
            f"at {int(dead.sum())} time(s) (first t={times[np.argmax(dead)]:g}) every activation is "
            "zero; at least one primitive must be active at each time"
        )
    a = alpha.T  # (I, T)
    active = a > 0
    # absent primitives get a harmless identity covariance so their factorisation cannot fail
    covs = np.where(active[:, :, None, None], covs, np.eye(m))
    try:
        np.linalg.cholesky(covs)
    except np.linalg.LinAlgError:
        lowest = np.linalg.eigvalsh(covs)[..., 0]  # (I, T)
        i, k = np.unravel_index(np.argmin(lowest), lowest.shape)
        raise ValueError(
            f"the marginal covariance of primitive {i} at t={times[k]:g} is not positive definite; "
            "its precision is undefined (give the ProMP obs_cov > 0 or fit with reg_covar > 0)"
        ) from None
    # per primitive and time: (I, T, m, m) \ [I_m | mu] -> precisions and information vectors
    rhs = np.concatenate([np.broadcast_to(np.eye(m), (I, T, m, m)), means[..., None]], axis=-1)
    sol = np.linalg.solve(covs, rhs)  # (I, T, m, m+1)
    # (I, T) x (I, T, m, m+1) -> (T, m, m+1): sum_i alpha_i [Sigma_i^{-1} | Sigma_i^{-1} mu_i]
    info = np.einsum("it,itmn->tmn", a * active, sol)
    precision = 0.5 * (info[..., :m] + info[..., :m].transpose(0, 2, 1))
    out = np.linalg.solve(precision, np.concatenate([np.broadcast_to(np.eye(m), (T, m, m)),
                                                     info[..., m:]], axis=-1))  # (T, m, m+1)
    cov = 0.5 * (out[..., :m] + out[..., :m].transpose(0, 2, 1))
    return Marginal(out[..., m], cov)


def coactivate(promps, t: ArrayLike, derivative: int | Sequence[int] = 0):
    """Co-activate primitives: the normalised product ``prod_i p_i(y_t)`` per time (Eq. 18, 20-21).

    Same as :func:`blend` with every ``alpha = 1``. Returns a :class:`Marginal` with ``mean``
    (T, m) and ``cov`` (T, m, m).
    """
    if isinstance(promps, (list, tuple)):
        return blend(promps, t, np.ones(len(promps)), derivative)
    return blend(promps, t, [], derivative)  # raises the TypeError of _marginals_of
