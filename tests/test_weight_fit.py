"""The via-exact demonstration weight fit (issue 21): exact at t_v, the constrained least-squares
optimum (checked against an independent null-space solve), the thesis's plain ridge fit kept as an
option, and the fit in the demonstration cache key."""

import numpy as np
import pytest
from scipy.linalg import null_space

from taskmp_drake.demos import generate_demos, time_profile
from taskmp_drake.evaluation import task_errors
from taskmp_drake.promp import Basis

T = np.linspace(0.0, 1.0, 100)


def _profiles(n=5, d=4, seed=0):
    q = np.random.RandomState(seed).randn(n, d)
    return q, np.einsum("t,nd->ntd", time_profile(T, 0.5), q)


def test_plain_ridge_fit_misses_the_via_posture_by_the_basis_factor():
    q, Q = _profiles()
    W = Basis(10).weights(T, Q)
    kappa = Basis(10).trajectories(np.array([0.5]), W, 4)[:, 0] / q
    np.testing.assert_allclose(kappa, 0.998957, atol=5e-7)  # the floor of the thesis's fit


@pytest.mark.parametrize("ridge", [0.0, 1e-10, 1e-3])
def test_via_exact_fit_is_exact_and_the_constrained_optimum(ridge):
    q, Q = _profiles()
    b = Basis(10)
    W = b.weights(T, Q, ridge=ridge, via_times=[0.5], via_values=q[:, None])
    np.testing.assert_allclose(b.trajectories(np.array([0.5]), W, 4)[:, 0], q, rtol=0, atol=1e-14)
    # independent: w = w_p + N z with A N = 0, z by least squares of the ridge cost
    phi, A = b.features(T), b.features(np.array([0.5]))
    N = null_space(A)
    G = phi.T @ phi + ridge * np.eye(10)
    for n in range(len(q)):
        for d in range(4):
            wp = A.T[:, 0] * q[n, d] / (A @ A.T)[0, 0]
            z = np.linalg.solve(N.T @ G @ N, N.T @ (phi.T @ Q[n, :, d] - G @ wp))
            np.testing.assert_allclose(W[n, d * 10:(d + 1) * 10], wp + N @ z, atol=1e-8)


def test_via_exact_fit_bad_inputs():
    q, Q = _profiles()
    b = Basis(10)
    with pytest.raises(ValueError, match="without via_values"):
        b.weights(T, Q, via_times=[0.5])
    with pytest.raises(ValueError, match="without via_times"):
        b.weights(T, Q, via_values=q[:, None])
    with pytest.raises(ValueError, match=r"shape \(N, V, D\)"):
        b.weights(T, Q, via_times=[0.5], via_values=q[:2, None])
    with pytest.raises(ValueError, match="distinct"):
        b.weights(T, Q, via_times=[0.5, 0.5], via_values=np.stack([q, q], 1))


@pytest.mark.parametrize("task", ["task2", "task1"])
def test_demo_weights_have_no_representation_floor(tmp_path, task):
    kw = dict(progress=False, polish="verify", cache_dir=tmp_path)
    exact = generate_demos(task, 8, 3, **kw)
    plain = generate_demos(task, 8, 3, weight_fit="ridge", **kw)
    floor = lambda d: np.mean(np.sum(task_errors(d.task, d.basis, d.W, d.X), axis=1))  # noqa
    assert floor(exact) <= 1e-20 < floor(plain)
    np.testing.assert_array_equal(exact.q_v, plain.q_v)
    # the fit is part of the cache key: two files, neither reused for the other
    assert exact.metadata["cache_key"] != plain.metadata["cache_key"]
    assert len(list(tmp_path.glob("demos_*.npz"))) == 2
    assert generate_demos(task, 8, 3, weight_fit="ridge", **kw).metadata["basis"]["fit"] == "ridge"
    with pytest.raises(ValueError, match="weight_fit"):
        generate_demos(task, 8, 3, weight_fit="exact", **kw)
