"""The demonstrations' time profile: every joint follows ``q(t) = q_rest + s(t) (q_v - q_rest)``.

``s`` minimises ``int s''^2`` with rest at both ends and ``s(t_v) = 1`` (derivation in the package
docstring of :mod:`taskmp_drake.demos`); its cost, range and the joint limits it implies for the via
posture live here.
"""

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from taskmp_drake._checks import as_float_array, check_via_time

COST_TEXT = (
    "int_0^1 |q''(t)|^2 dt, q(0)=q(1)=0, q'(0)=q'(1)=0, via constraint at t_v; "
    "optimum q(t) = s(t) q_v, cost = 3/(t_v(1-t_v))^3 |q_v|^2"
)


def profile_range(via_time: float):
    """Smallest and largest value of the profile s(t) on [0, 1]: ``(s_min, s_max)``.

    Each piece is a cubic, so its extrema are at the ends of the piece or where its derivative (a
    quadratic in tau) vanishes; all of them are evaluated here exactly. At t_v = 0.5 the via slope
    v is 0 and both pieces rise monotonically to 1, so s(t) lies in [0, 1] and joint limits that
    hold at q_v and at 0 hold along the whole motion ``s(t) q_v``. For t_v != 0.5, v != 0 and s
    overshoots 1 on one side of t_v (s_max > 1), so the limits must hold at ``s_max q_v``
    (and at ``s_min q_v``): :func:`via_limits` scales them.
    """
    a = check_via_time(via_time)
    b = 1.0 - a
    v = 1.5 * (1.0 / a - 1.0 / b)
    cand = [0.0, a, 1.0]
    # left derivative * a: 6 tau - 6 tau^2 + (3 tau^2 - 2 tau) a v = tau (6 - 2 a v + (3 a v - 6) tau)
    # right derivative * b: 6 tau^2 - 6 tau + (3 tau^2 - 4 tau + 1) b v
    for coeffs, h, t0 in (((3 * a * v - 6, 6 - 2 * a * v, 0.0), a, 0.0),
                          ((6 + 3 * b * v, -6 - 4 * b * v, b * v), b, a)):
        for root in np.roots(coeffs):
            if abs(root.imag) < 1e-12 and 0.0 <= root.real <= 1.0:
                cand.append(t0 + h * root.real)
    s = time_profile(np.clip(np.array(cand), 0.0, 1.0), a)
    return float(s.min()), float(s.max())


def via_limits(task):
    """Bounds on the via posture that keep the whole motion within the task's joint limits.

    Returns ``(lo, hi)`` arrays of shape (n_links,) or None when the task has no finite limits
    (the planar arms). The motion is ``q(t) = q_rest + s(t) (q_v - q_rest)`` (``q_rest``: the
    task's rest posture, 0 unless it has one). With ``s(t)`` in ``[s_min, s_max]``
    (:func:`profile_range`, s_min <= 0 <= 1 <= s_max) and ``d = q_v - q_rest`` between the
    limits relative to the rest, ``lower - q_rest <= 0 <= upper - q_rest``, joint j stays within
    them iff ``s_max d_j <= upper_j - q_rest_j`` and ``s_min d_j >= lower_j - q_rest_j`` for
    d_j >= 0 (mirrored for d_j < 0).
    """
    limits = getattr(task, "joint_limits", None)
    if limits is None:
        return None
    lower, upper = (np.asarray(a, dtype=float) for a in limits)
    if not (np.all(np.isfinite(lower)) or np.all(np.isfinite(upper))):
        return None
    q_rest = rest_posture(task)
    if q_rest is not None:
        lower, upper = lower - q_rest, upper - q_rest
    if np.any(lower > 0) or np.any(upper < 0) or np.any(lower == upper):
        raise ValueError("joint limits must contain the rest posture "
                         f"({'q = 0' if q_rest is None else 'q_rest'}) with room to move")
    if np.any(lower == 0) or np.any(upper == 0):
        raise ValueError("the rest posture lies on a joint limit; choose a rest posture inside "
                         "the limits (Arm q_rest=)")
    s_min, s_max = profile_range(task.via_time)
    hi = upper / s_max
    lo = lower / s_max
    if s_min < 0:
        hi = np.minimum(hi, lower / s_min)
        lo = np.maximum(lo, upper / s_min)
    if q_rest is not None:
        lo, hi = lo + q_rest, hi + q_rest
    return lo, hi


def rest_posture(task):
    """The task's rest posture ``q_rest`` (n_links,), or None when it is q = 0 (every planar task,
    the iiwa14): demonstrations start and end there, ``q(t) = q_rest + s(t) (q_v - q_rest)``."""
    q_rest = getattr(task, "q_rest", None)
    if q_rest is None or not np.any(q_rest):
        return None
    return np.asarray(q_rest, dtype=float)


def profile_cost(via_time):
    """Minimum of ``int_0^1 s''^2`` with rest at both ends and ``s(t_v) = 1``: ``3/(t_v(1-t_v))^3``."""
    a = check_via_time(via_time)
    return 3.0 / (a * (1.0 - a)) ** 3


def time_profile(t: ArrayLike, via_time: float, derivative: int | Sequence[int] = 0) -> np.ndarray:
    """Optimal scalar profile s(t) (or its first/second derivative) of the via-point demos.

    Parameters
    ----------
    t : array_like, shape (T,)
        Times in [0, 1].
    via_time : float
        t_v in (0, 1).
    derivative : {0, 1, 2}

    Returns
    -------
    s : ndarray, shape (T,)
        Piecewise cubic, C^2, with ``s(0) = s(1) = 0``, zero slope at both ends and
        ``s(t_v) = 1``; slope at t_v ``v = 3/2 (1/t_v - 1/(1 - t_v))``.
    """
    a = check_via_time(via_time)
    t = as_float_array("t", t, ndim=1)
    if np.any(t < 0) or np.any(t > 1):
        raise ValueError("t must lie in [0, 1]")
    if isinstance(derivative, bool) or derivative not in (0, 1, 2):
        raise ValueError(f"derivative must be 0, 1 or 2, got {derivative!r}")
    b = 1.0 - a
    v = 1.5 * (1.0 / a - 1.0 / b)
    left = t <= a
    # left piece: Hermite from (0, 0, slope 0) to (a, 1, slope v), tau = t / a
    # right piece: Hermite from (a, 1, slope v) to (1, 0, slope 0), tau = (t - a) / b
    tau = np.where(left, t / a, (t - a) / b)
    h = np.where(left, a, b)
    if derivative == 0:
        sl = (3 * tau**2 - 2 * tau**3) + (tau**3 - tau**2) * a * v
        sr = (2 * tau**3 - 3 * tau**2 + 1) + (tau**3 - 2 * tau**2 + tau) * b * v
        return np.where(left, sl, sr)
    if derivative == 1:
        sl = (6 * tau - 6 * tau**2) + (3 * tau**2 - 2 * tau) * a * v
        sr = (6 * tau**2 - 6 * tau) + (3 * tau**2 - 4 * tau + 1) * b * v
        return np.where(left, sl, sr) / h
    sl = (6 - 12 * tau) + (6 * tau - 2) * a * v
    sr = (12 * tau - 6) + (6 * tau - 4) * b * v
    return np.where(left, sl, sr) / h**2
