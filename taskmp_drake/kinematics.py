"""Batched forward kinematics in plain numpy: planar arms and general serial chains.

* :func:`planar_fk`, :func:`planar_tip_kinematics`: positions (and position Jacobians) of the link
  tips of the thesis's planar N-link arms (:class:`~taskmp_drake.arms.PlanarArm`) for a whole batch
  of configurations at once.
* :class:`KinematicChain`: the end-effector pose and geometric Jacobians of any serial chain of
  revolute joints, as plain (picklable) arrays read once from a Drake plant
  (:class:`~taskmp_drake.arms.Arm`).

Drake's FK costs about 9 microseconds per call whatever N (binding overhead, docs/design.md); these
functions evaluate a whole batch at once and agree with the plant to round-off (tested to 1e-9).
Nothing here is validated: the arms' methods check their input.
"""

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["planar_fk", "planar_fk_coordinates", "planar_tip_kinematics", "cross3",
           "KinematicChain"]


def planar_fk(Q, link_length=1.0):
    """Joint positions of planar arms for a batch of configurations (pure numpy).

    Not validated (a hot path): NaN in Q propagates to the output, which the batched Newton
    solver in ``demos.py`` relies on to drop diverged trial steps. :class:`PlanarArm` methods
    check their input.

    Parameters
    ----------
    Q : ndarray, shape (..., n_links)
        Joint angles in radians.
    link_length : float

    Returns
    -------
    points : ndarray, shape (..., n_links + 1, 2)
        ``points[..., 0, :]`` is the base (origin) and ``points[..., i, :]`` the tip of link i.
    angles : ndarray, shape (..., n_links)
        Absolute orientation of every link (cumulative joint angles).
    """
    angles, px, py = planar_fk_coordinates(Q, link_length)
    return np.stack([px, py], axis=-1), angles


def planar_fk_coordinates(Q, link_length):
    """Cumulative angles (..., n) and the x and y coordinates (..., n + 1) of the base and tips.

    The one FK pass of :func:`planar_fk` and :func:`planar_tip_kinematics`: each coordinate is a
    running sum over a contiguous axis (the same sequential additions as summing the stacked
    steps, so the same bits), with the trigonometry computed once per call.
    """
    angles = np.cumsum(Q, axis=-1)
    lead, n = Q.shape[:-1], Q.shape[-1]
    px, py = np.empty(lead + (n + 1,)), np.empty(lead + (n + 1,))
    px[..., 0] = 0.0
    py[..., 0] = 0.0
    np.cumsum(np.multiply(link_length, np.cos(angles)), axis=-1, out=px[..., 1:])
    np.cumsum(np.multiply(link_length, np.sin(angles)), axis=-1, out=py[..., 1:])
    return angles, px, py


def planar_tip_kinematics(Q: ArrayLike, link_length: float = 1.0, tips: Sequence[int] | None = None) -> tuple:
    """Positions and position Jacobians of selected link tips (pure numpy, batched).

    The one place the planar tip Jacobian is written: ``d tip_a / d q_j = z x (tip_a - base_j)``
    for every joint j at or before tip a, zero after it.

    Parameters
    ----------
    Q : ndarray, shape (..., n_links)
        Joint angles in radians.
    link_length : float
    tips : sequence of int, optional
        0-based tip indices (tip i is the end of link i + 1); default all n_links tips.

    Returns
    -------
    P : ndarray, shape (..., k, 2)
        Tip positions (k = len(tips)).
    J : ndarray, shape (..., k, 2, n_links)
        ``J[..., a, :, j] = d P[..., a, :] / d q_j``.
    angles : ndarray, shape (..., n_links)
        Cumulative joint angles (``angles[..., -1]`` is the end-effector orientation).
    """
    n = Q.shape[-1]
    tips = np.arange(n) if tips is None else np.asarray(tips, dtype=np.intp).reshape(-1)
    if tips.size and (tips.min() < 0 or tips.max() >= n):
        raise ValueError(f"tips must be 0-based tip indices in [0, {n}), got {tips.tolist()}")
    angles, px, py = planar_fk_coordinates(Q, link_length)  # (..., n), (..., n + 1) twice
    Px, Py = px[..., tips + 1], py[..., tips + 1]  # (..., k)
    mask = (np.arange(n)[None, :] <= tips[:, None]).astype(float)  # (k, n): joint j moves tip a
    # d P_a / d q_j = z x (P_a - base_j) = (base_j,y - P_a,y, P_a,x - base_j,x)    (..., k, 2, n)
    # (b - a is exactly -(a - b) in floating point: the same bits as negating the difference)
    J = np.empty(Q.shape[:-1] + (tips.size, 2, n))
    np.subtract(py[..., None, :n], Py[..., :, None], out=J[..., 0, :])
    np.subtract(Px[..., :, None], px[..., None, :n], out=J[..., 1, :])
    J *= mask[:, None, :]
    return np.stack([Px, Py], axis=-1), J, angles



# ---------------------------------------------------------------------- general serial chains
def cross3(a: ArrayLike, b: ArrayLike):
    """Cross product over the last axis (size 3) with broadcasting; a lean ``np.cross``.

    ``np.cross`` moves axes and normalises arguments on every call, which dominated the solver's
    small batched kinematics; this writes the three components directly.
    """
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def _skew(v):
    """Cross-product matrices of vectors, (..., 3) -> (..., 3, 3)."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


class KinematicChain:
    """Forward kinematics of a serial chain of revolute joints as plain numpy arrays (picklable).

    The end-effector pose is ``X_WE(q) = F_0 Rot(a_1, q_1) F_1 ... Rot(a_n, q_n) F_n``: fixed
    transforms ``F_i`` (rotation ``R_fixed[i]``, translation ``p_fixed[i]``) between the joint
    frames, read once from the plant, and rotations about the unit axes ``axes[i]`` of the joint
    frames (Rodrigues' formula, evaluated for the whole batch at once).

    Parameters
    ----------
    R_fixed : ndarray, shape (n + 1, 3, 3)
    p_fixed : ndarray, shape (n + 1, 3)
    axes : ndarray, shape (n, 3)
        Unit joint axes, each in its joint frame.
    columns : ndarray, shape (n,) int
        Index in q of each joint, in chain order from the base.
    lower, upper : ndarray, shape (n,)
        Joint limits in q order.
    """

    def __init__(self, R_fixed, p_fixed, axes, columns, lower: ArrayLike, upper: ArrayLike) -> None:
        self.R_fixed = np.asarray(R_fixed, dtype=float)
        self.p_fixed = np.asarray(p_fixed, dtype=float)
        self.axes = np.asarray(axes, dtype=float)
        self.columns = np.asarray(columns, dtype=np.intp)
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        self.n = len(self.axes)
        K = _skew(self.axes)  # (n, 3, 3)
        K2 = K @ K
        Rf, pf = self.R_fixed[1:], self.p_fixed[1:, :, None]  # fixed transform after joint i
        # (n, 13, 3): [Rf, K Rf, K^2 Rf, pf, K pf, K^2 pf, a]^T for the one GEMM per joint
        fold = np.concatenate([Rf, K @ Rf, K2 @ Rf, pf, K @ pf, K2 @ pf, self.axes[:, :, None]],
                              axis=-1)
        self._fold_T = np.ascontiguousarray(np.swapaxes(fold, -1, -2))

    def frames(self, Q: ArrayLike) -> tuple:
        """World poses of the joint frames and the end-effector (pure numpy, batched, unchecked).

        Parameters
        ----------
        Q : ndarray, shape (..., n)

        Returns
        -------
        origins : ndarray, shape (..., n + 1, 3)
            Origins of joint frames 1..n (each after its fixed transform, before its rotation),
            then the end-effector.
        axes : ndarray, shape (..., n, 3)
            World directions of the joint axes.
        R : ndarray, shape (..., 3, 3)
            End-effector orientation.
        """
        shape = Q.shape[:-1]
        Qc = Q.reshape(-1, Q.shape[-1])[:, self.columns]  # (N, n) chain order
        N = Qc.shape[0]
        # Layout for one plain GEMM per joint: RT[b, 3 k + a] = R_k[a, b] (column b of the k-th
        # rotation in row b), so R_k M for a fixed M (3, c) is the (c, 3N) product M^T RT.
        s3 = np.repeat(np.sin(Qc), 3, axis=0).T  # (n, 3N): the joint's sine per row (k, a)
        c3 = np.repeat(1.0 - np.cos(Qc), 3, axis=0).T
        RT = np.tile(self.R_fixed[0].T, (1, N))  # (3, 3N)
        p = np.tile(self.p_fixed[0], N)  # (3N,): p[3 k + a]
        origins = np.empty((self.n + 1, 3 * N))
        axes = np.empty((self.n, 3 * N))
        for i in range(self.n):
            origins[i] = p
            # Rot(a, q) = I + sin q K + (1 - cos q) K^2 (Rodrigues) folded with the next fixed
            # transform: G = [Rf, K Rf, K^2 Rf, pf, K pf, K^2 pf, a]^T R^T   (13, 3N)
            G = self._fold_T[i] @ RT
            si, ci = s3[i], c3[i]
            axes[i] = G[12]
            p = p + G[9] + si * G[10] + ci * G[11]
            RT = G[0:3] + si * G[3:6] + ci * G[6:9]
        origins[self.n] = p
        origins = origins.reshape(self.n + 1, N, 3).transpose(1, 0, 2)
        axes = axes.reshape(self.n, N, 3).transpose(1, 0, 2)
        R = RT.reshape(3, N, 3).transpose(1, 2, 0)
        return (origins.reshape(shape + (self.n + 1, 3)), axes.reshape(shape + (self.n, 3)),
                R.reshape(shape + (3, 3)))

    def pose_and_jacobian(self, Q: ArrayLike, jacobian: bool = True) -> tuple:
        """End-effector position, orientation and geometric Jacobians (batched, unchecked).

        Returns
        -------
        p : ndarray, shape (..., 3)
        R : ndarray, shape (..., 3, 3)
        Jv, Jw : ndarray, shape (..., 3, n) or None
            Translational and angular velocity Jacobians in the world frame, columns in q order:
            ``Jv[:, j] = a_j x (p - o_j)``, ``Jw[:, j] = a_j`` for revolute joints.
        """
        origins, axes, R = self.frames(Q)
        p = origins[..., -1, :]
        if not jacobian:
            return p, R, None, None
        Jv_c = cross3(axes, p[..., None, :] - origins[..., :-1, :])  # (..., n, 3) chain order
        Jv = np.zeros(Q.shape[:-1] + (3, Q.shape[-1]))
        Jw = np.zeros_like(Jv)
        Jv[..., self.columns] = np.swapaxes(Jv_c, -1, -2)
        Jw[..., self.columns] = np.swapaxes(axes, -1, -2)
        return p, R, Jv, Jw
