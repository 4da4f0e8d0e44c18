"""Tests of taskmp_drake.optimality: the trajectory cost against an independent integral of the
basis trajectories' second differences, the demonstrations' weights, cost ratio and branch."""

import numpy as np
import pytest

from taskmp_drake import optimality as O
from taskmp_drake.demos import profile_cost, time_profile
from taskmp_drake.promp import Basis


def test_trajectory_cost_matches_second_differences_of_the_trajectories():
    basis = Basis(10)
    rng = np.random.default_rng(0)
    W = rng.normal(size=(3, 4 * 10))
    t = np.linspace(0, 1, 20001)
    Y = basis.trajectories(t, W, 4)  # (3, T, 4)
    acc = np.diff(Y, 2, axis=1) / (t[1] - t[0]) ** 2
    ref = (acc**2).sum(axis=(1, 2)) * (t[1] - t[0])
    np.testing.assert_allclose(O.trajectory_cost(basis, W, 4), ref, rtol=2e-3)


def test_posture_weights_are_the_demonstrations_fit_and_the_optimum_has_ratio_one():
    basis = Basis(10)
    q = np.random.default_rng(1).normal(size=(5, 3))
    times = np.linspace(0, 1, 100)
    Q = time_profile(times, 0.5)[None, :, None] * q[:, None, :]
    W = basis.weights(times, Q, ridge=1e-10)
    np.testing.assert_allclose(O.posture_weights(basis, 0.5, q), W, atol=1e-12)
    np.testing.assert_allclose(O.cost_ratio(basis, W, W, 3), 1.0)
    # the cost is quadratic in q: twice the posture, four times the cost; the basis smooths the
    # optimal profile's kinks, so its cost is below the exact profile_cost |q|^2
    np.testing.assert_allclose(O.cost_ratio(basis, 2 * W, W, 3), 4.0)
    c = O.trajectory_cost(basis, W, 3) / (profile_cost(0.5) * (q**2).sum(1))
    assert np.all((c > 0.5) & (c < 1.0)) and np.ptp(c) < 1e-9


def test_branch_and_summary():
    qo = np.zeros((4, 3))
    qp = np.array([[0.1, 0, 0], [0.6, 0, 0], [0, -0.49, 0], [0, 0, -0.51]])
    np.testing.assert_array_equal(O.branch_ok(qp, qo), [True, False, True, False])
    basis = Basis(5)
    W = np.random.default_rng(2).normal(size=(4, 15))
    s = O.optimality_summary(basis, W, qp, W, qo, 3, task_se=np.array([0, 1e-11, 1e-9, 0]))
    assert s["cost_ratio_median"] == pytest.approx(1.0) and s["branch_ok"] == 0.5
    assert s["solved"] == 0.75
    with pytest.raises(ValueError, match="columns"):
        O.trajectory_cost(basis, W[:, :-1], 3)
