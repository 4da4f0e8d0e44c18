"""Sequential tasks: profiles, the coupled posture problem, the generator against the full
trajectory optimisation (a Drake MathematicalProgram), joint limits along the whole motion."""

import numpy as np
import pytest

from taskmp_drake import sequential as S
from taskmp_drake.tasks import TASKS, make_task, task_from_config

TIMES = [(0.35, 0.7), (0.2, 0.5), (0.5, 0.9)]


@pytest.mark.parametrize("tv", TIMES)
def test_profiles_interpolate_rest_to_rest_and_are_c2(tv):
    t1, t2 = tv
    s = S.sequential_profiles(np.array([0.0, t1, t2, 1.0]), tv)
    np.testing.assert_allclose(s, [[0, 0], [1, 0], [0, 1], [0, 0]], atol=1e-14)
    np.testing.assert_allclose(S.sequential_profiles(np.array([0.0, 1.0]), tv, 1), 0, atol=1e-13)
    for knot in (t1, t2):  # q'' continuous, q''' jumps
        eps = 1e-9
        lo = S.sequential_profiles(np.array([knot - eps]), tv, 2)
        hi = S.sequential_profiles(np.array([knot + eps]), tv, 2)
        np.testing.assert_allclose(lo, hi, atol=1e-6)


@pytest.mark.parametrize("tv", TIMES)
def test_gram_matches_fine_quadrature_and_is_the_minimum(tv):
    t = np.linspace(0, 1, 200001)
    s2 = S.sequential_profiles(t, tv, 2)
    C = S.profile_gram(tv)
    np.testing.assert_allclose(C, np.trapezoid(s2[:, :, None] * s2[:, None, :], t, axis=0),
                               rtol=1e-7)
    # any other rest-to-rest curve through the same via values costs more: perturb by a bump
    # vanishing with its slope at 0, t1, t2, 1
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=2)
    q2 = s2 @ np.array([a, b])
    base = np.trapezoid(q2**2, t)
    assert base == pytest.approx(np.array([a, b]) @ C @ np.array([a, b]), rel=1e-7)
    bump = (t * (t - tv[0]) * (t - tv[1]) * (t - 1)) ** 2  # zero value and slope at the knots
    bump2 = np.gradient(np.gradient(bump, t), t)
    for eps in (1e-2, -1e-2, 1.0):
        assert np.trapezoid((q2 + eps * bump2) ** 2, t) > base


def test_motion_range_matches_dense_sampling():
    rng = np.random.default_rng(1)
    A, B = rng.normal(size=(2, 50, 7))
    lo, hi = S.motion_range(A, B, (0.35, 0.7))
    t = np.linspace(0, 1, 20001)
    s = S.sequential_profiles(t, (0.35, 0.7))
    Q = s[None, :, 0, None] * A[:, None] + s[None, :, 1, None] * B[:, None]
    np.testing.assert_allclose(lo, Q.min(axis=1), atol=1e-7)
    np.testing.assert_allclose(hi, Q.max(axis=1), atol=1e-7)
    assert np.all(lo <= Q.min(axis=1) + 1e-12) and np.all(hi >= Q.max(axis=1) - 1e-12)


@pytest.mark.parametrize("name", ["seq-task2", "seq-task1", "seq-spatial"])
def test_registry_config_roundtrip_and_columns(name):
    assert name in TASKS
    task = make_task(name)
    again = task_from_config(task.config())
    assert again.config() == task.config()
    assert [s.via_time for s in task.subtasks] == list(S.SEQUENTIAL_TIMES)
    X = task.sample(5, 0)
    X1, X2 = task.split(X)
    assert X1.shape[1] + X2.shape[1] == task.dim and np.all(task.reachable(X))
    with pytest.raises(ValueError):
        make_task(name, via_times=(0.7, 0.35))


@pytest.mark.parametrize("name", ["seq-task2", "seq-task1", "seq-spatial"])
def test_coupled_jacobian_and_hessian_match_finite_differences(name):
    task = make_task(name)
    cp = S.CoupledPostures(task)
    rng = np.random.default_rng(2)
    X = task.sample(3, 1)
    U = rng.normal(scale=0.4, size=(3, cp.n_links))
    r, J = cp.residual_and_jacobian(U, X)
    # cost of the whitened variables is c0 |u|^2
    A, B = cp.postures(U)
    np.testing.assert_allclose(S.sequential_cost(A, B, task.via_times),
                               cp.c0 * np.sum(U**2, 1), rtol=1e-12)
    np.testing.assert_allclose(cp.whiten(A, B), U, atol=1e-12)
    h = 1e-6
    Jfd = np.stack([(cp.residual(U + h * e, X) - cp.residual(U - h * e, X)) / (2 * h)
                    for e in np.eye(cp.n_links)], axis=-1)
    np.testing.assert_allclose(J, Jfd, atol=1e-6)
    lam = rng.normal(size=(3, cp.n_constraints))
    H = cp.lagrangian_hessian(U, lam)
    g = lambda V: np.einsum("km,kmn->kn", lam, cp.residual_jacobian(V, X))  # noqa: E731
    Hfd = np.stack([(g(U + h * e) - g(U - h * e)) / (2 * h) for e in np.eye(cp.n_links)], -1)
    np.testing.assert_allclose(H, Hfd, atol=1e-5)
    np.testing.assert_allclose(H, np.swapaxes(H, -1, -2), atol=1e-12)


@pytest.fixture(scope="module")
def fast():
    out = {}
    for name, seed in [("seq-task2", 5), ("seq-task1", 6), ("seq-spatial", 7)]:
        task = make_task(name)
        X = task.sample(3, seed)
        out[name] = (task, X, S.solve_sequential_postures(task, X, seed=0))
    return out


@pytest.mark.parametrize("name", ["seq-task2", "seq-task1", "seq-spatial"])
def test_generator_matches_the_full_trajectory_program(fast, name):
    """The fast path's cost equals the MathematicalProgram's (1e-8 relative) on random tasks:
    seeded from the fast postures on a non-optimal time profile (the structure: the program
    cannot lower the cost of the coupled posture optimum), and from its own independent IK
    postures (the fast path is never above it)."""
    task, X, sol = fast[name]
    assert sol["solved"].all()
    assert np.all(sol["drake_residual"] <= 1e-9)
    for i, x in enumerate(X):
        c = sol["costs"][i]
        ref = S.solve_sequential_trajectory(task, x, q_seed=(sol["A"][i], sol["B"][i]))
        assert ref.success and ref.residual_norm < 1e-9
        assert abs(ref.cost - c) <= 1e-8 * c
        np.testing.assert_allclose(ref.q_via, np.stack([sol["A"][i], sol["B"][i]]), atol=1e-5)
        ind = S.solve_sequential_trajectory(task, x)
        assert ind.success and ind.residual_norm < 1e-9
        assert c <= ind.cost * (1 + 1e-8)
        # the trajectory itself: s_1 a + s_2 b against the spline (independent evaluation)
        t = np.linspace(0, 1, 301)
        s = S.sequential_profiles(t, task.via_times)
        np.testing.assert_allclose(ref.evaluate(t), s[:, :1] * sol["A"][i] + s[:, 1:] * sol["B"][i],
                                   atol=1e-5)


def test_spatial_motion_within_joint_limits_everywhere(fast):
    task, X, sol = fast["seq-spatial"]
    lower, upper = task.joint_limits
    t = np.linspace(0, 1, 5001)
    s = S.sequential_profiles(t, task.via_times)
    Q = s[None, :, 0, None] * sol["A"][:, None] + s[None, :, 1, None] * sol["B"][:, None]
    assert np.all(Q >= lower) and np.all(Q <= upper)
    assert sol["within_limits"].all()


def test_limits_violation_is_reported_unsolved(monkeypatch):
    task = make_task("seq-spatial")
    X = task.sample(4, 3)
    lower, upper = task.joint_limits
    sub = task.subtasks[0]
    # shrink every limit far inside the demos' motions: nothing may count as solved
    monkeypatch.setattr(type(sub), "joint_limits", property(lambda self: (lower * 1e-3,
                                                                          upper * 1e-3)))
    sol = S.solve_sequential_postures(task, X, polish="none")
    assert not sol["solved"].any() and not sol["within_limits"].any()


def test_demo_set_cached_and_consistent(tmp_path):
    task = make_task("seq-task2")
    d = S.generate_sequential_demos(task, 12, seed=3, cache_dir=tmp_path)
    assert d.X.shape == (12, 6) and d.q_v.shape == d.q_v2.shape == (12, 7)
    assert d.W.shape == (12, 70) and d.task.config() == task.config()
    s = S.sequential_profiles(d.times, task.via_times)
    np.testing.assert_allclose(d.Q, s[None, :, 0, None] * d.q_v[:, None]
                               + s[None, :, 1, None] * d.q_v2[:, None], atol=1e-12)
    np.testing.assert_allclose(task.achieved(d.q_v, d.q_v2), d.X, atol=1e-9)
    again = S.generate_sequential_demos(task, 12, seed=3, cache_dir=tmp_path)
    np.testing.assert_array_equal(again.W, d.W)
    files = list(tmp_path.glob("demos_seq-task2_*.npz"))
    assert len(files) == 1
    with pytest.raises(TypeError):
        S.generate_sequential_demos(make_task("task2"), 3, 0)



def test_via_exact_weights_reproduce_both_via_postures(tmp_path):
    """The default fit passes through q(t1) and q(t2) exactly; the thesis's ridge fit does not."""
    from taskmp_drake.promp import Basis

    task = make_task("seq-task2")
    exact = S.generate_sequential_demos(task, 6, seed=4, cache_dir=tmp_path)
    ridge = S.generate_sequential_demos(task, 6, seed=4, cache_dir=tmp_path, weight_fit="ridge")
    phi = Basis(10).features(np.asarray(task.via_times))  # (2, B)
    for d, tol in ((exact, 1e-12), (ridge, None)):
        W = d.W.reshape(len(d), 7, 10)  # (n, D, B)
        at = np.einsum("vb,ndb->nvd", phi, W)
        gap = np.abs(at - np.stack([d.q_v, d.q_v2], axis=1)).max()
        if tol is None:
            assert gap > 1e-6
        else:
            assert gap < tol
    np.testing.assert_array_equal(exact.q_v, ridge.q_v)
    with pytest.raises(ValueError, match="weight_fit"):
        S.generate_sequential_demos(task, 3, 0, cache_dir=tmp_path, weight_fit="bogus")

def test_bad_via_times():
    for bad in [(0.5, 0.5), (0.0, 0.5), (0.3, 1.0), (0.3,)]:
        with pytest.raises(ValueError):
            S.check_via_times(bad)
