"""Quick demo: fit a ProMP to sampled 7-joint arm trajectories and print what it learned.

The demonstrations need no Drake: each is the rest-to-rest via-point optimum of the
``int |q''|^2`` cost, ``q(t) = s(t) * q_v`` with the two-cubic profile ``s`` (``s(0) = s(1) = 0``,
``s(0.5) = 1``, zero velocity at 0, 0.5 and 1; see docs/design.md) and a random via posture ``q_v``
per demonstration. A ProMP is fitted, its mean and spread are compared with the sampling
distribution of ``q_v``, and it is conditioned on a new via posture at ``t = 0.5``; the
conditioned mean is then compared with the true optimum ``s(t) * q_v_new``. ``taskmp demo``
(:mod:`taskmp_drake.cli.demo`) prints the report.
"""

import numpy as np

from taskmp_drake._checks import check_int, check_random_state
from taskmp_drake.demos import time_profile
from taskmp_drake.promp import Basis, ProMP

N_JOINTS = 7
T_VIA = 0.5
# sampling distribution of the via posture q_v (radians), one entry per joint
QV_MEAN = np.array([0.8, -0.5, 0.4, -0.3, 0.2, -0.1, 0.1])
QV_STD = np.array([0.30, 0.25, 0.20, 0.15, 0.10, 0.10, 0.05])


def demonstrations(n_demos, random_state=None, n_times=101):
    """Sample demonstrations ``q(t) = s(t) q_v``.

    Returns
    -------
    t : ndarray, shape (T,)
    Y : ndarray, shape (n_demos, T, 7)
    q_v : ndarray, shape (n_demos, 7)
    """
    n_demos = check_int("n_demos", n_demos, minimum=2)
    rng = check_random_state(random_state)
    t = np.linspace(0.0, 1.0, n_times)
    q_v = QV_MEAN + QV_STD * rng.standard_normal((n_demos, N_JOINTS))
    # (T,) x (N, D) -> (N, T, D)
    Y = np.einsum("t,nd->ntd", time_profile(t, T_VIA), q_v)
    return t, Y, q_v


def summarise(n_demos=50, seed=0, n_basis=12):
    """Fit, condition and measure; returns a dict of the numbers :func:`run` prints."""
    t, Y, q_v = demonstrations(n_demos, seed)
    basis = Basis(n_basis)
    promp = ProMP.fit(basis, t, Y, reg_covar=1e-8)
    W = basis.weights(t, Y)
    resid = Y - basis.trajectories(t, W, N_JOINTS)
    probe = np.array([0.1, 0.25, 0.5, 0.75, 0.9])
    marg = promp.marginal(probe)
    q_new = QV_MEAN + 1.5 * QV_STD  # a via posture at the edge of the demonstrated range
    post = promp.condition(T_VIA, q_new)
    post_marg = post.marginal(probe)
    truth = np.outer(time_profile(probe, T_VIA), q_new)  # the exact optimum through q_new, (P, 7)
    return {
        "basis": basis,
        "t_probe": probe,
        "mean": marg.mean,
        "std": marg.std,
        "qv_sample_mean": q_v.mean(0),
        "qv_sample_std": q_v.std(0),
        "fit_rms": float(np.sqrt(np.mean(resid**2))),
        "fit_max": float(np.max(np.abs(resid))),
        "q_new": q_new,
        "cond_mean": post_marg.mean,
        "cond_std": post_marg.std,
        "cond_err_max": float(np.max(np.abs(post_marg.mean - truth))),
    }
