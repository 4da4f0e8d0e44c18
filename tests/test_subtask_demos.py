"""Tests of taskmp_drake.subtask_demos: the three demonstrator models, the nominal-posture solver
(KKT and local optimality checked independently), caching and bad input."""

import numpy as np
import pytest

from taskmp_drake import subtask_demos as sd
from taskmp_drake.demos import generate_demos, time_profile
from taskmp_drake.promp import Basis
from taskmp_drake.tasks import make_task

N = 16


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("subtask_cache")


@pytest.mark.parametrize("combined,factor,variability", [
    ("task1", 0, "deterministic"), ("task1", 0, "secondary-goal"), ("task1", 0, "nominal-posture"),
    ("task3", 1, "nominal-posture"),
    pytest.param("task3", 1, "deterministic", marks=pytest.mark.slow),
    pytest.param("task3", 1, "secondary-goal", marks=pytest.mark.slow),
])
def test_sets_meet_their_sub_task_and_weights_reproduce_trajectories(cache, variability, combined, factor):
    d = sd.subtask_demos(combined, factor, variability, N, 7, cache_dir=cache)
    sub = make_task(sd.SUB_TASKS[combined][factor])
    assert d.task.name == sub.name and d.X.shape == (N, 1) and len(d) == N
    assert d.metadata["variability"]["model"] == variability
    np.testing.assert_allclose(sub.residual(d.q_v, d.X), 0, atol=1e-9)
    assert np.all(sub.reachable(d.X))
    # trajectories are s(t) q_v and the weights their ridge fit in the stored basis
    np.testing.assert_allclose(d.Q, time_profile(d.times, 0.5)[None, :, None] * d.q_v[:, None, :])
    np.testing.assert_allclose(d.W, Basis(10).weights(d.times, d.Q, ridge=1e-10), atol=1e-10)
    assert d.basis == Basis(10)


def test_secondary_goal_is_the_combined_set_with_a_column_dropped(cache):
    d = sd.subtask_demos("task1", 1, "secondary-goal", N, 9, cache_dir=cache)
    full = generate_demos("task1", N, 9, cache_dir=cache, progress=False)
    np.testing.assert_array_equal(d.X[:, 0], full.X[:, 1])
    np.testing.assert_array_equal(d.W, full.W)
    # the unrecorded secondary goal: the free height (y_11) spreads over the combined box
    free = make_task("task1").achieved(d.q_v)[:, 0]
    np.testing.assert_allclose(free, full.X[:, 0], atol=1e-8)


def test_seeds_make_different_sets(cache):
    a = sd.subtask_demos("task1", 0, "nominal-posture", N, 1, cache_dir=cache)
    b = sd.subtask_demos("task1", 0, "nominal-posture", N, 2, cache_dir=cache)
    assert not np.allclose(a.X, b.X)


def test_nominal_postures_vary_at_equal_x_deterministic_do_not():
    task = make_task("task1-y11")
    X = np.full((12, 1), 1.5)
    R = np.random.default_rng(0).standard_normal((12, task.n_links)) * sd.NOMINAL_SCALE
    sol = sd.solve_nominal(task, X, R)
    assert sol["solved"].all()
    free = make_task("task1").achieved(sol["q"])[:, 1]
    assert free.std() > 0.5  # the end-effector height follows the nominal posture
    R0 = np.zeros_like(R)
    same = sd.solve_nominal(task, X, R0)["q"]
    np.testing.assert_allclose(same, same[:1].repeat(12, 0), atol=1e-9)


def test_nominal_solution_is_kkt_and_a_local_minimum():
    task = make_task("task3-y14")
    rng = np.random.default_rng(4)
    X = task.sample(6, 5)
    R = rng.standard_normal((6, task.n_links)) * 0.3
    sol = sd.solve_nominal(task, X, R)
    assert sol["solved"].all()
    q = sol["q"]
    # independent KKT check: q - q_ref = J^T mu for some mu (least squares from the arm's Jacobians)
    tips = task.arm.tip_jacobians(q)  # (6, n, 2, n)
    for k in range(6):
        J = np.concatenate([tips[k, 6, :1], tips[k, 13], tips[k, 19, :1]])  # rows x7, x14, y14, xee
        mu, *_ = np.linalg.lstsq(J.T, q[k] - R[k], rcond=None)
        np.testing.assert_allclose(J.T @ mu, q[k] - R[k], atol=1e-7)
    # local optimality: feasible points nearby (small perturbations projected back) are not nearer
    for k in range(3):
        for _ in range(5):
            p = q[k] + rng.normal(scale=0.02, size=task.n_links)
            for _ in range(30):  # Newton projection back onto the constraint: p -= J^+ r
                r, J = task.residual_and_jacobian(p, X[k])
                p = p - np.linalg.pinv(J) @ r
            assert np.abs(task.residual(p, X[k])).max() < 1e-12
            assert np.linalg.norm(p - R[k]) >= sol["distance"][k] - 1e-9


def test_nominal_cache_is_used_and_validated(tmp_path, monkeypatch):
    a = sd.subtask_demos("task1", 1, "nominal-posture", 10, 3, cache_dir=tmp_path)
    files = list(tmp_path.glob("demos_task1-yee_*.npz"))
    assert len(files) == 1
    monkeypatch.setattr(sd, "solve_nominal", lambda *a, **k: (_ for _ in ()).throw(AssertionError("recomputed")))
    b = sd.subtask_demos("task1", 1, "nominal-posture", 10, 3, cache_dir=tmp_path)
    np.testing.assert_array_equal(a.W, b.W)
    files[0].write_bytes(files[0].read_bytes()[:200])  # truncate: must be rebuilt, with a warning
    monkeypatch.undo()
    with pytest.warns(RuntimeWarning, match="rebuilding"):
        c = sd.subtask_demos("task1", 1, "nominal-posture", 10, 3, cache_dir=tmp_path)
    np.testing.assert_array_equal(a.W, c.W)
    # another scale is another configuration, another file
    sd.subtask_demos("task1", 1, "nominal-posture", 10, 3, scale=0.2, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("demos_task1-yee_*.npz"))) == 2


def test_bad_input():
    with pytest.raises(ValueError, match="variability"):
        sd.subtask_demos("task1", 0, "noisy", 5, 0)
    with pytest.raises(ValueError, match="combined"):
        sd.subtask_demos("task2", 0, "deterministic", 5, 0)
    with pytest.raises(ValueError, match="factor"):
        sd.subtask_demos("task1", 2, "deterministic", 5, 0)
    with pytest.raises(ValueError, match="scale"):
        sd.subtask_demos("task1", 0, "nominal-posture", 5, 0, scale=0.0)
    task = make_task("task1-y11")
    with pytest.raises(ValueError, match="Q_ref"):
        sd.solve_nominal(task, np.zeros((2, 1)), np.zeros((3, 20)))
    with pytest.raises(ValueError, match="starts"):
        sd.solve_nominal(task, np.zeros((2, 1)), np.zeros((2, 20)), starts=[])
    with pytest.raises(TypeError, match="Task"):
        sd.solve_nominal("task1-y11", np.zeros((2, 1)), np.zeros((2, 20)))
