"""Clamped cubic B-splines on [0, 1]: knots, basis matrices and the exact acceleration Gram.

The spline space of the reference trajectory optimiser (:mod:`taskmp_drake.trajopt`).
"""

import numpy as np
from scipy.interpolate import BSpline

from taskmp_drake._checks import as_float_array, check_int, check_via_time

ORDER = 4  # cubic B-spline
DEGREE = ORDER - 1
TIME_TOL = 1e-12  # sample times may leave [0, 1] by this (round-off)


def make_knots(n_control_points, via_time=0.5, knot_at_via=True):
    """Clamped cubic knot vector on [0, 1].

    Parameters
    ----------
    n_control_points : int
        K >= 5 (the first two and last two control points are fixed by rest-to-rest, so K - 4 >= 1
        are free).
    via_time : float
        t_v in (0, 1).
    knot_at_via : bool
        If True, the K - 3 intervals are split between [0, t_v] and [t_v, 1] in proportion to their
        lengths (at least one each) and spaced uniformly on each side, so t_v is a knot. If False,
        the interior knots are uniform on [0, 1].

    Returns
    -------
    knots : ndarray, shape (K + 4,)
    """
    K = check_int("n_control_points", n_control_points, minimum=5)
    t_v = check_via_time(via_time)
    n_intervals = K - DEGREE
    if knot_at_via:
        n_a = int(np.clip(round(n_intervals * t_v), 1, n_intervals - 1))
        n_b = n_intervals - n_a
        interior = np.concatenate(
            [np.linspace(0.0, t_v, n_a + 1)[1:], np.linspace(t_v, 1.0, n_b + 1)[1:-1]]
        )
    else:
        interior = np.linspace(0.0, 1.0, n_intervals + 1)[1:-1]
    return np.concatenate([np.zeros(ORDER), interior, np.ones(ORDER)])


def basis_matrix(knots, t, derivative=0):
    """B-spline basis functions (or a derivative of them) at times ``t``.

    Parameters
    ----------
    knots : ndarray, shape (K + 4,)
    t : array_like, shape (T,)
        Times in [0, 1].
    derivative : int
        0, 1 or 2 (order of the time derivative).

    Returns
    -------
    B : ndarray, shape (T, K)
        ``B[i, k]`` = d^derivative B_k / dt^derivative at t[i]; q(t) = B @ P for P (K, n).
    """
    knots = as_float_array("knots", knots, ndim=1)
    t = as_float_array("t", t, ndim=1)
    derivative = check_int("derivative", derivative, minimum=0, maximum=DEGREE)
    if t.size and (t.min() < -TIME_TOL or t.max() > 1.0 + TIME_TOL):
        raise ValueError(f"t must lie in [0, 1], got values in [{t.min():g}, {t.max():g}]")
    K = knots.size - ORDER
    spline = BSpline(knots, np.eye(K), DEGREE, extrapolate=False)
    if derivative:
        spline = spline.derivative(derivative)
    B = spline(np.clip(t, 0.0, 1.0))  # clip only removes the 1e-12 round-off slack
    if not np.all(np.isfinite(B)):
        raise ValueError("B-spline basis is undefined at some times (knots not clamped on [0, 1]?)")
    return B


def acceleration_gram(knots):
    """Gram matrix of the basis second derivatives, exact.

    Parameters
    ----------
    knots : ndarray, shape (K + 4,)

    Returns
    -------
    G : ndarray, shape (K, K)
        ``G[k, l]`` = integral_0^1 B_k''(t) B_l''(t) dt, so that integral |q''|^2 dt =
        sum_j P[:, j]^T G P[:, j]. B'' is linear on each knot interval; 3-point Gauss-Legendre per
        interval integrates the quadratic products exactly.
    """
    knots = as_float_array("knots", knots, ndim=1)
    breaks = np.unique(knots)
    nodes, weights = np.polynomial.legendre.leggauss(3)
    half = 0.5 * np.diff(breaks)  # (I,)
    mid = 0.5 * (breaks[1:] + breaks[:-1])  # (I,)
    t = (mid[:, None] + half[:, None] * nodes[None, :]).ravel()  # (I*3,)
    w = (half[:, None] * weights[None, :]).ravel()  # (I*3,)
    B2 = basis_matrix(knots, t, derivative=2)  # (I*3, K)
    # G[k, l] = sum_i w_i B2[i, k] B2[i, l]   (K, K)
    G = np.einsum("i,ik,il->kl", w, B2, B2)
    return 0.5 * (G + G.T)


def bump_profile(t, via_time=0.5):
    """A rest-to-rest seed profile (NOT the optimal one): sin^2 rising to 1 at t_v and back.

    Parameters
    ----------
    t : array_like, shape (T,)
    via_time : float

    Returns
    -------
    s : ndarray, shape (T,)
        s(0) = s(1) = 0, s'(0) = s'(1) = 0, s(t_v) = 1.
    """
    t = as_float_array("t", t, ndim=1)
    t_v = check_via_time(via_time)
    left = np.sin(0.5 * np.pi * np.clip(t / t_v, 0.0, 1.0)) ** 2
    right = np.sin(0.5 * np.pi * np.clip((1.0 - t) / (1.0 - t_v), 0.0, 1.0)) ** 2
    return np.where(t <= t_v, left, right)
