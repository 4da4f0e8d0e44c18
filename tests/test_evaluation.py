"""Tests of taskmp_drake.evaluation: the Sec. 3.5 test cycle on stored demos and on candidates."""

import numpy as np
import pytest

from taskmp_drake.demos import generate_demos
from taskmp_drake.evaluation import constraint_errors, mse, task_errors, via_postures
from taskmp_drake.promp import Basis


@pytest.fixture(scope="module", params=["task2", "task1"])
def demos(request, tmp_path_factory):
    return generate_demos(request.param, 8, 1, n_basis=10, n_times=60, progress=False,
                          polish="verify", cache_dir=tmp_path_factory.mktemp("cache"))


def test_own_weights_give_the_basis_representation_error(demos):
    task, basis = demos.task, demos.basis
    e = task_errors(task, basis, demos.W, demos.X)
    assert e.shape == (len(demos), task.dim)
    # independent path: weights -> full trajectory -> sample at t_v by interpolation-free eval
    q_hat = np.einsum("b,ndb->nd", basis.features(np.array([task.via_time]))[0],
                      demos.W.reshape(len(demos), task.n_links, basis.n_basis))
    tips = np.array([task.arm.plant_link_tips(q) for q in q_hat])  # Drake FK
    if task.name == "task2":
        ach = np.concatenate([tips[:, -1], q_hat.sum(1, keepdims=True)], axis=1)
    else:
        ach = np.stack([tips[:, 10, 1], tips[:, -1, 1]], axis=1)
    np.testing.assert_allclose(e, (demos.X - ach) ** 2, atol=1e-12)
    # small (basis representation error only) but not exactly zero
    assert 0 < e.max() < 1e-3
    # the exact via postures achieve the task: zero error
    np.testing.assert_allclose(task.achieved(demos.q_v), demos.X, atol=1e-9)
    assert mse(task, basis, demos.W, demos.X) == pytest.approx(e.sum(1).mean())


def test_weights_that_reproduce_q_v_exactly_have_zero_error(demos):
    """A weight vector whose via-time posture is q_v (one basis with constant features)."""
    task = demos.task
    basis = Basis(1)  # features == 1 everywhere: q(t) = w
    W = demos.q_v  # (n, n_links * 1)
    np.testing.assert_allclose(via_postures(task, basis, W), demos.q_v)
    assert task_errors(task, basis, W, demos.X).max() < 1e-18
    assert constraint_errors(task, basis, W, demos.X).max() < 1e-18


def test_constraint_errors_include_x_deviation(demos):
    task, basis = demos.task, demos.basis
    c = constraint_errors(task, basis, demos.W, demos.X)
    assert c.shape == (len(demos), task.n_constraints)
    q_hat = via_postures(task, basis, demos.W)
    np.testing.assert_allclose(c, task.residual(q_hat, demos.X) ** 2)
    if task.name == "task1":
        tips = task.arm.link_tips(q_hat)
        np.testing.assert_allclose(c[:, 0], (tips[:, 10, 0] - 8.0) ** 2)
        np.testing.assert_allclose(c[:, 2], (tips[:, -1, 0] - 8.0) ** 2)
        # the task error is the y rows of the constraint error
        np.testing.assert_allclose(task_errors(task, basis, demos.W, demos.X), c[:, [1, 3]])


def test_candidate_pairs_shape(demos):
    task, basis = demos.task, demos.basis
    rng = np.random.default_rng(0)
    P = 4
    Wp = demos.W[:, None, :] + rng.normal(scale=0.05, size=(len(demos), P, demos.W.shape[1]))
    Wp[:, 2] = demos.W
    e = task_errors(task, basis, Wp, demos.X)
    assert e.shape == (len(demos), P, task.dim)
    for p in range(P):
        np.testing.assert_allclose(e[:, p], task_errors(task, basis, Wp[:, p], demos.X))
    assert constraint_errors(task, basis, Wp, demos.X).shape == (len(demos), P, task.n_constraints)
    m = mse(task, basis, Wp, demos.X)
    assert m.shape == (P,) and np.argmin(m) == 2  # the exact demo weights are the best candidate


def test_bad_input(demos):
    task, basis = demos.task, demos.basis
    with pytest.raises(ValueError, match="columns"):
        task_errors(task, basis, demos.W[:, :-1], demos.X)
    with pytest.raises(ValueError, match="points but X has"):
        task_errors(task, basis, demos.W[:-1], demos.X)
    with pytest.raises(ValueError, match="dimension"):
        task_errors(task, basis, demos.W[0], demos.X)
    with pytest.raises(TypeError, match="Task"):
        task_errors("task1", basis, demos.W, demos.X)


def test_evaluate_is_one_pass_of_task_and_constraint_errors(demos):
    """evaluate() returns exactly task_errors, constraint_errors and the FK of the via postures."""
    from taskmp_drake.evaluation import evaluate

    task, basis = demos.task, demos.basis
    rng = np.random.default_rng(0)
    for W in (demos.W + 0.01 * rng.normal(size=demos.W.shape), np.stack([demos.W, demos.W[::-1]], axis=1)):
        achieved, te, ce = evaluate(task, basis, W, demos.X)
        np.testing.assert_array_equal(te, task_errors(task, basis, W, demos.X))
        np.testing.assert_array_equal(ce, constraint_errors(task, basis, W, demos.X))
        np.testing.assert_array_equal(achieved, task.achieved(via_postures(task, basis, W)))
