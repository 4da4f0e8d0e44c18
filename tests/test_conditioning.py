"""Tests of taskmp_drake.conditioning: one step against the weight-space Kalman update with a
finite-difference Jacobian, the converged solve against scipy's SLSQP on the Sigma-metric
distance (full and rank-deficient Sigma), joint limits, batching, local IK's KKT conditions,
the conditioned predictor and bad input."""

import numpy as np
import pytest
from scipy.optimize import minimize

from taskmp_drake import conditioning as K
from taskmp_drake.demos import solve_postures, via_limits
from taskmp_drake.evaluation import via_postures
from taskmp_drake.promp import Basis
from taskmp_drake.tasks import make_task

NB = 3  # a small basis keeps the weight-space reference solves small (dw = 60 on Task1)


@pytest.fixture(scope="module")
def setup():
    task, basis = make_task("task1"), Basis(NB)
    rng = np.random.default_rng(0)
    X = task.sample(4, 3)
    q_star = solve_postures(task, X, seed=0, polish="none")["q_v"]  # postures meeting X
    Psi = K.via_map(task, basis)
    w0 = np.linalg.lstsq(Psi, q_star.T, rcond=None)[0].T
    mean = w0 + rng.normal(scale=0.05, size=w0.shape)  # a prediction near them
    L = rng.normal(size=(Psi.shape[1], Psi.shape[1]))
    cov = L @ L.T / Psi.shape[1] + 0.1 * np.eye(Psi.shape[1])
    return task, basis, Psi, mean, cov, X


def _fd_A(task, Psi, w, x, eps=1e-6):
    """Jacobian of w -> r(Psi w, x) by central differences, in weight space."""
    cols = []
    for k in range(len(w)):
        e = np.zeros(len(w))
        e[k] = eps
        cols.append((task.residual(Psi @ (w + e), x) - task.residual(Psi @ (w - e), x)) / (2 * eps))
    return np.stack(cols, axis=1)


def test_one_step_is_the_weight_space_kalman_update(setup):
    task, basis, Psi, mean, cov, X = setup
    W1, info = K.condition(task, basis, mean, cov, X, steps=1, max_step=np.inf)
    assert np.all(info["fk_evaluations"] == 1) and np.all(info["steps"] == 1)
    for w, mu, x in zip(W1, mean, X):
        A = _fd_A(task, Psi, mu, x)
        r = task.residual(Psi @ mu, x)
        expected = mu - cov @ A.T @ np.linalg.solve(A @ cov @ A.T, r)
        np.testing.assert_allclose(w, expected, atol=1e-6)


def _slsqp(task, Psi, mu, P, x, start, to_w=lambda z: z):
    """min (w - mu)^T P (w - mu) s.t. r(Psi w, x) = 0, by SLSQP over z (w = to_w(z))."""
    res = minimize(lambda z: (to_w(z) - mu) @ P @ (to_w(z) - mu), start, method="SLSQP",
                   constraints={"type": "eq", "fun": lambda z: task.residual(Psi @ to_w(z), x)},
                   options={"ftol": 1e-14, "maxiter": 500})
    assert res.success, res.message
    return to_w(res.x)


def test_converged_solve_is_the_nearest_point_in_the_metric_of_sigma(setup):
    task, basis, Psi, mean, cov, X = setup
    W, info = K.condition(task, basis, mean, cov, X, tol=1e-10)
    assert info["converged"].all()
    np.testing.assert_allclose(task.residual(via_postures(task, basis, W), X), 0, atol=1e-10)
    P = np.linalg.inv(cov)
    for w, mu, x in zip(W[:2], mean, X):
        ref = _slsqp(task, Psi, mu, P, x, mu)
        np.testing.assert_allclose(w, ref, atol=1e-5)


def test_rank_deficient_sigma_is_handled_in_its_span(setup):
    task, basis, Psi, mean, _, X = setup
    rng = np.random.default_rng(5)
    L = rng.normal(size=(Psi.shape[1], 8))  # Sigma spans 8 of 60 weight directions
    W, info = K.condition(task, basis, mean, L @ L.T, X, tol=1e-10)
    assert info["converged"].all()
    step = W - mean
    proj = step @ np.linalg.pinv(L).T @ L.T
    np.testing.assert_allclose(step, proj, atol=1e-9)  # the step lies in the span
    for w, mu, x in zip(W[:2], mean, X):  # min |z|^2 over w = mu + L z (Sigma = L L^T)
        z0 = np.linalg.lstsq(L, w - mu, rcond=None)[0]
        ref = _slsqp(task, Psi, mu, np.eye(len(mu)), x, np.zeros(8), to_w=lambda z, mu=mu: mu + L @ z)
        zr = np.linalg.lstsq(L, ref - mu, rcond=None)[0]
        assert z0 @ z0 <= zr @ zr * (1 + 1e-5)  # not worse than SLSQP from the mean ...
        # ... and a KKT point: w - mu = Sigma A^T lam, A from finite differences in weight space
        A = _fd_A(task, Psi, w, x)
        lam = np.linalg.lstsq(L @ L.T @ A.T, w - mu, rcond=None)[0]
        np.testing.assert_allclose(L @ L.T @ A.T @ lam, w - mu, atol=1e-7)


def test_batched_equals_one_query_at_a_time_and_cov_index(setup):
    task, basis, Psi, mean, cov, X = setup
    covs = np.stack([cov, 2 * cov, np.eye(len(cov))])
    idx = np.array([2, 0, 1, 0])
    W, info = K.condition(task, basis, mean, covs, X, cov_index=idx, steps=7)
    for i in range(4):
        Wi, ii = K.condition(task, basis, mean[i:i + 1], covs[idx[i]], X[i:i + 1], steps=7)
        np.testing.assert_allclose(W[i], Wi[0], atol=1e-8)


def test_joint_limits_are_kept():
    """A mean posture with a joint near its bound (a demo posture of another pose, joint 6 at
    95 % of its via bound), conditioned on new poses in the identity metric: without limits some
    solutions leave the bounds; with them none does and the task is still met."""
    task, basis = make_task("spatial-pose"), Basis(NB)
    lo, hi = via_limits(task)
    Psi = K.via_map(task, basis)
    X = task.sample(20, 1)
    q_mu = solve_postures(task, task.sample(20, 2), seed=0, polish="none")["q_v"]
    q_mu[:, 5] = 0.95 * hi[5]
    mean = np.linalg.lstsq(Psi, q_mu.T, rcond=None)[0].T
    cov = np.eye(Psi.shape[1])
    free, _ = K.condition(task, basis, mean, cov, X, tol=1e-10)
    held, info = K.condition(task, basis, mean, cov, X, tol=1e-10, limits=(lo, hi))
    qf, qh = via_postures(task, basis, free), via_postures(task, basis, held)
    assert np.any((qf < lo - 1e-6) | (qf > hi + 1e-6))  # without limits the solve leaves them
    assert np.all((qh >= lo - 1e-6) & (qh <= hi + 1e-6))
    ok = info["converged"]
    assert ok.mean() >= 0.5
    np.testing.assert_allclose(task.residual(qh[ok], X[ok]), 0, atol=1e-9)


def test_local_ik_meets_the_task_at_a_kkt_point_of_the_distance_to_its_start(setup):
    task, X = setup[0], setup[5]
    q_star = solve_postures(task, X, seed=0, polish="none")["q_v"]
    q0 = q_star + np.random.default_rng(1).normal(scale=0.05, size=q_star.shape)
    q, info = K.local_ik(task, X, q0, tol=1e-11, anchored=True)
    assert info["converged"].all()
    r, J = task.residual_and_jacobian(q, X)
    np.testing.assert_allclose(r, 0, atol=1e-11)
    for k in range(len(X)):  # q - q0 = J^T mu for some mu
        mu = np.linalg.lstsq(J[k].T, q[k] - q0[k], rcond=None)[0]
        np.testing.assert_allclose(J[k].T @ mu, q[k] - q0[k], atol=1e-8)
    assert np.all(info["steps"] >= 2)
    # SLSQP's nearest point from the same start is not nearer
    for k in range(2):
        ref = minimize(lambda p: (p - q0[k]) @ (p - q0[k]), q0[k], method="SLSQP",
                       constraints={"type": "eq", "fun": lambda p: task.residual(p, X[k])},
                       options={"ftol": 1e-14, "maxiter": 500}).x
        assert np.sum((q[k] - q0[k]) ** 2) <= np.sum((ref - q0[k]) ** 2) * (1 + 1e-6)


def test_classic_local_ik_from_the_singular_rest_posture():
    task = make_task("task1")
    X = task.sample(40, 2)
    q, info = K.local_ik(task, X, np.zeros((40, 20)), steps=100, tol=1e-11)
    assert info["converged"].mean() >= 0.95
    np.testing.assert_allclose(task.residual(q[info["converged"]], X[info["converged"]]), 0,
                               atol=1e-11)
    # steps=1 costs one FK evaluation and is one Newton-Raphson step q = -J^+ r from 0
    q1, i1 = K.local_ik(task, X[:3], 0.1 * np.ones((3, 20)), steps=1, max_step=np.inf)
    r, J = task.residual_and_jacobian(0.1 * np.ones((3, 20)), X[:3])
    expected = 0.1 - np.einsum("nij,nj->ni", np.linalg.pinv(J), r)
    np.testing.assert_allclose(q1, expected, atol=1e-9)
    assert np.all(i1["fk_evaluations"] == 1)


def test_conditioned_predictor_of_a_product():
    from taskmp_drake.gates import ProductOfGatingsGate
    from taskmp_drake.product import ProductTaskMP
    from taskmp_drake.taskmp import TaskMP

    task, basis = make_task("task1"), Basis(NB)
    rng = np.random.default_rng(3)
    Xs = task.sample(30, 4)
    W = np.concatenate([np.tile(rng.normal(size=(1, 20 * NB)), (30, 1)) +
                        0.05 * rng.normal(size=(30, 20 * NB))])
    f = [TaskMP(n_components=2, random_state=0, reg_covar=1e-2).fit(Xs[:, [m]], W) for m in range(2)]
    prod = ProductTaskMP(f).fit()
    gate = ProductOfGatingsGate().fit(prod)
    pred = K.ConditionedPredictor(prod, gate, task, basis, tol=1e-10)
    X = task.sample(5, 9)
    Wc, info = pred.predict(X, return_info=True)
    choice = gate.choose(X)
    ref, _ = K.condition(task, basis, prod.pair_means(X, choice), prod.covariances_[choice], X,
                         tol=1e-10)
    np.testing.assert_allclose(Wc, ref, atol=1e-10)


def test_bad_input(setup):
    task, basis, Psi, mean, cov, X = setup
    with pytest.raises(ValueError, match="columns"):
        K.condition(task, basis, mean[:, :-1], cov, X)
    with pytest.raises(ValueError, match="cov_index"):
        K.condition(task, basis, mean, np.stack([cov, cov]), X)
    with pytest.raises(ValueError, match="steps"):
        K.condition(task, basis, mean, cov, X, steps=0)
    with pytest.raises(ValueError, match="lo <= hi"):
        K.local_ik(task, X, np.zeros((4, 20)), limits=(np.ones(20), -np.ones(20)))


def test_candidate_conditioning_against_a_loop_over_candidates(setup):
    """condition_candidates against an independent loop: each candidate conditioned alone, its
    residual and trajectory cost computed by hand, the cheapest feasible one kept."""
    from taskmp_drake.optimality import trajectory_cost

    task, basis, Psi, mean, cov, X = setup
    rng = np.random.default_rng(7)
    m = 3
    means = mean[:, None, :] + rng.normal(scale=0.3, size=(len(X), m, mean.shape[1]))
    covs = np.stack([cov, 0.5 * cov, 2 * cov])
    idx = np.array([[0, 1, 2], [2, 1, 0], [1, 1, 0], [0, 2, 2]])
    W, info = K.condition_candidates(task, basis, means, covs, X, idx, steps=30, tol=1e-10)
    # FK count: the candidates' own solves in one batch (a lone solve may take another
    # backtracking path at round-off near convergence) plus one check each
    _, flat = K.condition(task, basis, means.reshape(-1, means.shape[2]), covs,
                          np.repeat(X, m, axis=0), cov_index=idx.reshape(-1), steps=30, tol=1e-10)
    np.testing.assert_array_equal(info["fk_evaluations"],
                                  flat["fk_evaluations"].reshape(len(X), m).sum(axis=1) + m)
    for i in range(len(X)):
        best = None
        for j in range(m):
            Wj, ij = K.condition(task, basis, means[i, j][None], covs[idx[i, j]], X[i:i + 1],
                                 steps=30, tol=1e-10)
            resid = np.abs(task.residual(Psi @ Wj[0], X[i])).max()
            cost = float(trajectory_cost(basis, Wj, task.n_links)[0])
            if resid <= K.FEASIBLE_TOL and (best is None or cost < best[0]):
                best = (cost, j, Wj[0])
        assert best is not None
        assert info["candidate"][i] == best[1] and info["choice"][i] == idx[i, best[1]]
        np.testing.assert_allclose(W[i], best[2], atol=1e-8)
        assert info["feasible"][i]
    assert np.any(info["candidate"] != 0)  # the choice is not simply the first candidate
    # one candidate is the plain conditioning of it
    W1, i1 = K.condition_candidates(task, basis, means[:, :1], covs, X, idx[:, :1], steps=30)
    ref, _ = K.condition(task, basis, means[:, 0], covs, X, cov_index=idx[:, 0], steps=30)
    np.testing.assert_allclose(W1, ref, atol=1e-12)
    with pytest.raises(ValueError, match="cov_index"):
        K.condition_candidates(task, basis, means, covs, X, idx[:, :2])


def test_ranked_candidates_of_each_kind_of_gate():
    class Proba:
        def log_pair_proba(self, X):
            return np.log(np.array([[0.1, 0.6, 0.3], [0.5, 0.2, 0.3]]))

    class Oracle(Proba):
        def errors(self, X):
            return np.array([[3.0, 1.0, 2.0], [0.5, 0.1, 0.9]])

    class Verified(Proba):
        def candidates(self, X):
            return np.array([[1, 2, 0], [0, 2, 1]])

        def choose(self, X):
            return np.array([2, 0])

    X = np.zeros((2, 2))
    np.testing.assert_array_equal(K.ranked_candidates(Proba(), X, 2), [[1, 2], [0, 2]])
    np.testing.assert_array_equal(K.ranked_candidates(Oracle(), X, 3), [[1, 2, 0], [1, 0, 2]])
    np.testing.assert_array_equal(K.ranked_candidates(Verified(), X, 3), [[2, 1, 0], [0, 2, 1]])


def test_conditioned_predictor_with_candidates_keeps_the_cheapest():
    from taskmp_drake.gates import ProductOfGatingsGate
    from taskmp_drake.optimality import trajectory_cost
    from taskmp_drake.product import ProductTaskMP
    from taskmp_drake.taskmp import TaskMP

    task, basis = make_task("task1"), Basis(NB)
    rng = np.random.default_rng(3)
    Xs = task.sample(30, 4)
    W = np.tile(rng.normal(size=(1, 20 * NB)), (30, 1)) + 0.05 * rng.normal(size=(30, 20 * NB))
    f = [TaskMP(n_components=2, random_state=0, reg_covar=1e-2).fit(Xs[:, [m]], W) for m in range(2)]
    prod = ProductTaskMP(f).fit()
    gate = ProductOfGatingsGate().fit(prod)
    X = task.sample(5, 9)
    W1 = K.ConditionedPredictor(prod, gate, task, basis, tol=1e-10).predict(X)
    W4, info = K.ConditionedPredictor(prod, gate, task, basis, tol=1e-10,
                                      n_candidates=4).predict(X, return_info=True)
    c1, c4 = (trajectory_cost(basis, w, task.n_links) for w in (W1, W4))
    feasible = info["feasible"]
    assert feasible.all()
    assert np.all(c4 <= c1 * (1 + 1e-9))  # the gate's choice is one of the 4 candidates
