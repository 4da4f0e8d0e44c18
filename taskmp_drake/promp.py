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

import numbers
from typing import NamedTuple

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from taskmp_drake._checks import (
    as_float_array,
    check_int,
    check_positive,
    check_random_state,
    cholesky,
)

__all__ = ["Phase", "Basis", "ProMP", "Marginal", "coactivate", "blend"]

# Relative slack on the phase range, so that e.g. ``np.linspace(0, 1 / speed, T)`` is accepted.
_TIME_SLACK = 1e-9


class Phase:
    """Linear phase ``z(t) = speed * t``, valid for ``t in [0, 1 / speed]`` (so ``z in [0, 1]``).

    Parameters
    ----------
    speed : float, default 1.0
        Phase velocity ``dz/dt`` (> 0). ``speed = 2`` executes the movement in half the time.
    """

    def __init__(self, speed=1.0):
        self.speed = check_positive("speed", speed)

    @property
    def duration(self):
        """Length ``1 / speed`` of the valid time range."""
        return 1.0 / self.speed

    def check_times(self, t, name="t"):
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
        arr = as_float_array(name, t, ndim=(0, 1))
        arr = np.array(arr, dtype=float, ndmin=1)  # a copy: the caller's array is never touched
        if arr.size == 0:
            raise ValueError(f"{name} must contain at least one time, got an empty array")
        slack = _TIME_SLACK * self.duration
        lo, hi = arr.min(), arr.max()
        if lo < -slack or hi > self.duration + slack:
            raise ValueError(
                f"{name} must lie in the phase range [0, {self.duration:g}] (1/speed, speed="
                f"{self.speed:g}); got values in [{lo:g}, {hi:g}]"
            )
        return arr

    def z(self, t):
        """Phase ``z(t)``, shape (T,)."""
        return self.speed * self.check_times(t)

    def z_dot(self, t):
        """Phase velocity ``dz/dt``, shape (T,) (constant ``speed``)."""
        return np.full(self.check_times(t).shape, self.speed)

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

    def __init__(self, n_basis, kind="gaussian", width=None, phase=None):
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
        z = self.phase.z(t)
        a, slope = self._log_b_and_slope(z)
        e = np.exp(a - a.max(axis=1, keepdims=True))
        phi = e / e.sum(axis=1, keepdims=True)  # (T, B), rows sum to one
        dphi_dz = phi * (slope - np.sum(phi * slope, axis=1, keepdims=True))  # (T, B)
        return phi, dphi_dz

    def features(self, t):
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

    def features_dot(self, t):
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

    def block_features(self, t, n_dofs, derivative=0):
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
    def weights(self, t, Y, ridge=1e-10):
        """Ridge-regression weights of one or many demonstrations (Eq. 6), stacked per joint.

        ``W_d = (Phi^T Phi + ridge I)^{-1} Phi^T Y_d`` for every demonstration and DoF with one
        Cholesky factorisation and one triangular solve for all of them.

        Parameters
        ----------
        t : array_like, shape (T,)
            Sample times, shared by all demonstrations.
        Y : array_like, shape (T, D) or (N, T, D)
            Positions of one or N demonstrations.
        ridge : float, default 1e-10
            Ridge ``lambda`` (>= 0). With 0, ``Phi^T Phi`` must be positive definite (T >= B
            distinct times).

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
        try:
            factor = cho_factor(gram, lower=True)
        except np.linalg.LinAlgError:
            raise ValueError(
                f"Phi^T Phi + ridge*I is singular (T={T} times, B={B} basis functions, "
                f"ridge={ridge:g}); use more distinct times or a positive ridge"
            ) from None
        # (T, B) x (N, T, D) -> (B, N, D): right-hand sides Phi^T Y for every demo and DoF
        rhs = np.einsum("tb,ntd->bnd", phi, Y3)
        sol = cho_solve(factor, rhs.reshape(B, N * D)).reshape(B, N, D)
        W = sol.transpose(1, 2, 0).reshape(N, D * B)  # stacked per joint
        return W[0] if single else W

    def trajectories(self, t, W, n_dofs, derivative=0):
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

    def __repr__(self):
        return (
            f"Basis(n_basis={self.n_basis}, kind={self.kind!r}, width={self.width:.4g}, "
            f"phase={self.phase!r})"
        )
