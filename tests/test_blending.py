"""Blending TaskMPs over time: against promp.blend (Eq. 19-21), one-hot and product limits,
batched vs single-task paths, the learned activations, the ProMP API."""

import numpy as np
import pytest

from taskmp_drake import blending as BL, sequential as S
from taskmp_drake.promp import ProMP, blend, coactivate
from taskmp_drake.taskmp import TaskMP
from taskmp_drake.tasks import make_task


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    task = make_task("seq-task2")
    d1 = BL.subtask_demos(task, 0, 40, 1, cache_dir=cache)
    d2 = BL.subtask_demos(task, 1, 40, 2, cache_dir=cache)
    assert d1.task.via_time == 0.35 and d2.task.via_time == 0.7
    kw = dict(n_components=2, reg_covar=3e-2, standardize=True, random_state=0)
    models = [TaskMP(**kw).fit(d1.X, d1.W), TaskMP(**kw).fit(d2.X, d2.W)]
    return task, d1.basis, models, BL.BlendedTaskMP(models, task, d1.basis)


def _promps(setup, x):
    task, basis, models, _ = setup
    parts = task.split(x[None])
    return [m.to_promp(p[0], basis, task.n_links) for m, p in zip(models, parts)]


def test_mean_is_the_projection_of_eq21(setup):
    task, basis, _, bl = setup
    x = task.sample(1, 3)[0]
    promps = _promps(setup, x)
    t = bl.times
    act = BL.SigmoidActivations.cross_fade(task.via_times)
    out = BL.blend_promps(promps, t, act)
    ref = blend(promps, t, act(t))  # the package's independent Eq. 21
    A = BL.projection_matrix(basis, t)
    np.testing.assert_allclose(out.mean.reshape(task.n_links, -1), (A @ ref.mean).T, atol=1e-9)
    prod = BL.blend_promps(promps, t, BL.PRODUCT)
    np.testing.assert_allclose(prod.mean.reshape(task.n_links, -1),
                               (A @ coactivate(promps, t).mean).T, atol=1e-9)


def test_one_hot_activations_give_the_primitive_back(setup):
    task, basis, _, bl = setup
    x = task.sample(1, 4)[0]
    promps = _promps(setup, x)
    for i in range(2):
        alpha = np.zeros((bl.times.size, 2))
        alpha[:, i] = 1.0
        out = BL.blend_promps(promps, bl.times, alpha)
        np.testing.assert_allclose(out.mean, promps[i].mean, atol=1e-6)
        np.testing.assert_allclose(out.cov, promps[i].cov, atol=1e-6 * np.abs(promps[i].cov).max())


def test_batched_prediction_equals_single_task_promp(setup):
    task, basis, _, bl = setup
    X = task.sample(6, 5)
    for act in (None, BL.PRODUCT, BL.SigmoidActivations((0.3, 0.6), (0.02, 0.1))):
        W = bl.predict(X, act)
        for i in (0, 5):
            np.testing.assert_allclose(bl.to_promp(X[i], act).mean, W[i], atol=1e-9)


def test_blended_promp_conditions_and_samples(setup):
    task, basis, _, bl = setup
    x = task.sample(1, 6)[0]
    p = bl.to_promp(x)
    assert isinstance(p, ProMP)
    moved = p.condition([1.0], np.zeros(task.n_links))
    np.testing.assert_allclose(basis.trajectories(np.array([1.0]), moved.mean, task.n_links), 0,
                               atol=1e-6)
    s = moved.sample(bl.times, 3, random_state=0)
    assert s.shape == (3, bl.times.size, task.n_links) and np.all(np.isfinite(s))
    assert np.all(np.linalg.eigvalsh(p.cov) > -1e-9 * np.abs(p.cov).max())


def test_learned_activations_deterministic_and_not_worse_than_start(setup):
    task, basis, _, bl = setup
    X = task.sample(12, 7)
    a1, info = BL.learn_activations(bl, X, max_iter=60)
    a2, _ = BL.learn_activations(bl, X, max_iter=60)
    assert a1 == a2
    assert info["objective"] <= info["start_objective"] * (1 + 1e-12)
    W = bl.predict(X, a1)
    e = BL.sequential_task_errors(task, basis, W, X).sum(1).mean()
    assert e == pytest.approx(info["objective"], rel=1e-9)
    lo, hi = BL.WIDTH_BOUNDS
    assert all(lo * (1 - 1e-9) <= w <= hi * (1 + 1e-9) for w in a1.widths)


def test_errors_and_cost_of_optimal_demonstrations(tmp_path):
    task = make_task("seq-task2")
    d = S.generate_sequential_demos(task, 8, 1, cache_dir=tmp_path)
    e = BL.sequential_task_errors(task, d.basis, d.W, d.X)
    assert e.shape == (8, 6) and e.sum(1).max() < 1e-2  # the basis' representation floor
    c = S.trajectory_cost(d.basis, d.W, task.n_links)
    fine = S.trajectory_cost(d.basis, d.W, task.n_links, n_intervals=1000)
    np.testing.assert_allclose(c, fine, rtol=1e-8)
    # an independent estimate: second differences of the sampled trajectories
    t = np.linspace(0, 1, 20001)
    Q = d.basis.trajectories(t, d.W, task.n_links)
    acc = np.diff(Q, 2, axis=1) / (t[1] - t[0]) ** 2
    np.testing.assert_allclose(c, np.sum(acc**2, axis=(1, 2)) * (t[1] - t[0]), rtol=1e-3)
    A, B = S.via_postures(task, d.basis, d.W)
    np.testing.assert_allclose(A, d.q_v, atol=0.05)


def test_bad_activations():
    with pytest.raises(ValueError):
        BL.SigmoidActivations((0.5, 0.5), (0.0, 0.1))
    with pytest.raises(ValueError):
        BL._check_alpha(np.zeros((3, 2)), 3, 2)
    with pytest.raises(ValueError):
        BL._check_alpha(-np.ones((3, 2)), 3, 2)
    with pytest.raises(TypeError):
        BL.blend_promps([], np.linspace(0, 1, 20), BL.PRODUCT)


def test_single_via_demonstrations_at_their_own_via_time(setup, tmp_path):
    """Sub-task demonstrations follow the single-via optimum at t1 (t2), and their cache key
    differs from the default t_v = 0.5 set's (the default sets are untouched)."""
    from taskmp_drake.demos import config_key, demo_config, profile_cost, time_profile

    task = make_task("seq-task2")
    d = BL.subtask_demos(task, 0, 6, 4, cache_dir=tmp_path)
    s = time_profile(d.times, 0.35)
    np.testing.assert_allclose(d.Q, s[None, :, None] * d.q_v[:, None], atol=1e-12)
    np.testing.assert_allclose(d.costs, profile_cost(0.35) * np.sum(d.q_v**2, 1))
    np.testing.assert_allclose(task.subtasks[0].achieved(d.q_v), d.X, atol=1e-9)
    default = make_task("task2")
    assert config_key(demo_config(task.subtasks[0], 6, 4)) != config_key(demo_config(default, 6, 4))
    assert demo_config(default, 6, 4)["task"]["via_time"] == 0.5
