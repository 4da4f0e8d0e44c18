"""The optimal time profiles of a sequential task and their cost (clamped cubic splines).

With the via postures a = q(t1), b = q(t2) fixed, the optimal motion is q(t) = s_1(t) a + s_2(t) b
(:func:`sequential_profiles`), its cost a quadratic form in (a, b) with the 2 x 2 Gram matrix
:func:`profile_gram`; :func:`motion_range` gives each joint's exact extrema along the motion.
"""

import numpy as np

from taskmp_drake._checks import as_float_array, check_int

#: Default via times of the registered sequential tasks
SEQUENTIAL_TIMES = (0.35, 0.7)
_TINY = 1e-300  # a smaller leading coefficient makes a piece's derivative linear
COST_TEXT = ("int_0^1 |q''(t)|^2 dt, q(0)=q(1)=0, q'(0)=q'(1)=0, sub-task 1 at t1, sub-task 2 at "
             "t2; optimum q(t) = s1(t) a + s2(t) b (clamped cubic splines), cost sum_j "
             "[a_j b_j] C [a_j b_j]^T")


# ---------------------------------------------------------------------- profiles and cost
def check_via_times(via_times):
    """``(t1, t2)`` as floats with 0 < t1 < t2 < 1 (``ValueError`` otherwise)."""
    t = as_float_array("via_times", via_times, ndim=1, shape=(2,))
    t1, t2 = float(t[0]), float(t[1])
    if not (0.0 < t1 < t2 < 1.0):
        raise ValueError(f"via_times must satisfy 0 < t1 < t2 < 1, got ({t1:g}, {t2:g})")
    return t1, t2


def _spline(via_times):
    t1, t2 = check_via_times(via_times)
    values = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    from scipy.interpolate import CubicSpline  # lazy: the CLI help loads the task registry

    return CubicSpline([0.0, t1, t2, 1.0], values, bc_type="clamped")


def sequential_profiles(t, via_times=SEQUENTIAL_TIMES, derivative=0):
    """The two optimal time profiles ``s_1, s_2`` (or a derivative), shape (T, 2).

    ``s_k`` is the clamped cubic spline on the knots {0, t1, t2, 1} with value 1 at the k-th via
    time and 0 at the other knots, zero slope at both ends: ``q(t) = s_1(t) a + s_2(t) b``.
    """
    t = as_float_array("t", t, ndim=1)
    if np.any(t < 0) or np.any(t > 1):
        raise ValueError("t must lie in [0, 1]")
    derivative = check_int("derivative", derivative, minimum=0, maximum=3)
    return _spline(via_times)(t, derivative)


def profile_gram(via_times=SEQUENTIAL_TIMES):
    """``C_kl = int_0^1 s_k''(t) s_l''(t) dt`` (2, 2), exact.

    ``s''`` is linear on each knot interval, so two Gauss-Legendre points per interval integrate
    the quadratic products exactly.
    """
    t1, t2 = check_via_times(via_times)
    breaks = np.array([0.0, t1, t2, 1.0])
    nodes, weights = np.polynomial.legendre.leggauss(2)
    half, mid = 0.5 * np.diff(breaks), 0.5 * (breaks[1:] + breaks[:-1])
    t = (mid[:, None] + half[:, None] * nodes).ravel()
    w = (half[:, None] * weights).ravel()
    S2 = _spline((t1, t2))(t, 2)  # (6, 2)
    C = np.einsum("i,ik,il->kl", w, S2, S2)
    return 0.5 * (C + C.T)


def sequential_cost(A, B, via_times=SEQUENTIAL_TIMES):
    """``int |q''|^2`` of ``q(t) = s_1(t) a + s_2(t) b`` per demo: (N,) for A, B (N, n)."""
    C = profile_gram(via_times)
    return (C[0, 0] * np.sum(A * A, -1) + 2 * C[0, 1] * np.sum(A * B, -1)
            + C[1, 1] * np.sum(B * B, -1))


def motion_range(A, B, via_times=SEQUENTIAL_TIMES):
    """Smallest and largest value of every joint along the whole motion ``s_1 a + s_2 b``.

    Each joint is a cubic on each of the three knot intervals; its extrema there are at the
    interval's ends or at a root of its derivative (a quadratic), all evaluated exactly.

    Parameters
    ----------
    A, B : array_like, shape (N, n)
        Via postures at t1 and t2.

    Returns
    -------
    lo, hi : ndarray, shape (N, n)
    """
    A = as_float_array("A", A, ndim=2)
    B = as_float_array("B", B, ndim=2, shape=A.shape)
    sp = _spline(via_times)
    c = sp.c  # (4, 3, 2): c[k, i, p] coefficient of (t - x_i)^(3-k) of profile p
    coef = c[..., 0][None, None] * A[:, :, None, None] + c[..., 1][None, None] * B[:, :, None, None]
    # coef: (N, n, 4, 3) -- over (power, interval)
    h = np.diff(sp.x)  # (3,)
    c3, c2, c1, c0 = (coef[:, :, k, :] for k in range(4))  # (N, n, 3)

    def value(tau):
        return ((c3 * tau + c2) * tau + c1) * tau + c0

    cands = [value(np.zeros(3)), value(h)]
    # derivative 3 c3 tau^2 + 2 c2 tau + c1 = 0
    qa, qb, qc = 3 * c3, 2 * c2, c1
    disc = qb * qb - 4 * qa * qc
    sq = np.sqrt(np.clip(disc, 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        lin = np.where(qb != 0, -qc / qb, 0.0)
        roots = [np.where(np.abs(qa) > _TINY, (-qb + sq) / (2 * qa), lin),
                 np.where(np.abs(qa) > _TINY, (-qb - sq) / (2 * qa), lin)]
    for r in roots:
        ok = (disc >= 0) & np.isfinite(r) & (r >= 0) & (r <= h)
        v = value(np.where(ok, r, 0.0))
        cands.append(np.where(ok, v, cands[0]))
    allc = np.stack(cands, axis=-1)  # (N, n, 3, k)
    return allc.min(axis=(-1, -2)), allc.max(axis=(-1, -2))


def within_limits(task, A, B):
    """Whether each demo's whole motion stays within the task's joint limits, (N,) bool."""
    limits = getattr(task, "joint_limits", None)
    if limits is None:
        return np.ones(len(A), dtype=bool)
    lo, hi = motion_range(A, B, task.via_times)
    lower, upper = (np.asarray(a, dtype=float) for a in limits)
    return np.all((lo >= lower) & (hi <= upper), axis=1)

