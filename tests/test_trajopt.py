"""Tests of the reference full-trajectory solver (taskmp_drake/trajopt.py).

Independent yardsticks: the closed-form optimal time profile (two cubics, solved here from its own
4x4 linear system), Drake's BsplineTrajectory (values and derivatives), brute-force quadrature,
finite differences, the first-order condition of the min-norm posture problem, a second formulation
(plain control points) and a second solver (IPOPT); and, when demos provides it, the fast solver.
"""

import numpy as np
import pytest

from taskmp_drake import trajopt
from taskmp_drake.arms import PlanarArm
from taskmp_drake.tasks import make_task

TOL_CONSTRAINT = 1e-6


# ----------------------------------------------------------------------------- closed forms
def optimal_profile(t_v):
    """Rest-to-rest minimiser of integral s''^2 with s(t_v) = 1, built from scratch.

    Left s = a t^2 + b t^3 on [0, t_v]; right s = c u^2 + d u^3 with u = 1 - t; s(t_v) = 1 on both
    sides, s' and s'' continuous at t_v (the Euler-Lagrange conditions of the interior point).

    Returns
    -------
    profile : callable t (T,) -> s (T,)
    cost : float
        integral_0^1 s''^2 dt, by exact polynomial integration.
    """
    h, g = t_v, 1.0 - t_v
    A = np.array(
        [
            [h**2, h**3, 0.0, 0.0],
            [0.0, 0.0, g**2, g**3],
            [2 * h, 3 * h**2, 2 * g, 3 * g**2],  # s'_left(t_v) = -d/du s_right
            [2.0, 6 * h, -2.0, -6 * g],  # s''_left(t_v) = s''_right
        ]
    )
    a, b, c, d = np.linalg.solve(A, np.array([1.0, 1.0, 0.0, 0.0]))

    def profile(t):
        t = np.asarray(t, dtype=float)
        u = 1.0 - t
        return np.where(t <= t_v, a * t**2 + b * t**3, c * u**2 + d * u**3)

    P = np.polynomial.Polynomial
    left = P([2 * a, 6 * b]) ** 2
    right = P([2 * c, 6 * d]) ** 2
    cost = left.integ()(h) - left.integ()(0) + right.integ()(g) - right.integ()(0)
    return profile, float(cost)


def test_closed_form_profile_cost_is_192_at_half():
    profile, cost = optimal_profile(0.5)
    assert cost == pytest.approx(192.0, rel=1e-12)
    assert profile(np.array([0.0, 0.5, 1.0])) == pytest.approx([0.0, 1.0, 0.0], abs=1e-14)


# ----------------------------------------------------------------------------- spline pieces
@pytest.mark.parametrize("K,t_v", [(21, 0.5), (20, 0.5), (12, 0.3), (5, 0.5)])
def test_knots_contain_via_time_and_basis_is_partition_of_unity(K, t_v):
    knots = trajopt.make_knots(K, t_v)
    assert knots.shape == (K + 4,)
    assert np.all(np.diff(knots) >= 0)
    assert np.min(np.abs(knots - t_v)) < 1e-15
    t = np.linspace(0, 1, 57)
    B = trajopt.basis_matrix(knots, t)
    assert B.shape == (57, K)
    np.testing.assert_allclose(B.sum(axis=1), 1.0, atol=1e-13)
    # derivatives of a partition of unity vanish
    np.testing.assert_allclose(trajopt.basis_matrix(knots, t, 2).sum(axis=1), 0.0, atol=1e-8)


def test_uniform_knots_without_via_knot():
    knots = trajopt.make_knots(20, 0.5, knot_at_via=False)
    np.testing.assert_allclose(np.diff(np.unique(knots)), 1.0 / 17.0)
    assert np.min(np.abs(knots - 0.5)) > 1e-3


@pytest.mark.parametrize("K,t_v,at_via", [(21, 0.5, True), (9, 0.3, True), (10, 0.5, False)])
def test_acceleration_gram_matches_brute_force_quadrature(K, t_v, at_via):
    knots = trajopt.make_knots(K, t_v, at_via)
    G = trajopt.acceleration_gram(knots)
    # brute force: fine trapezoid on a grid that is independent of the knots
    t = np.linspace(0.0, 1.0, 200001)
    B2 = trajopt.basis_matrix(knots, t, 2)  # (T, K)
    w = np.full(t.size, t[1] - t[0])
    w[[0, -1]] *= 0.5
    G_bf = (B2 * w[:, None]).T @ B2
    np.testing.assert_allclose(G, G_bf, rtol=1e-6, atol=1e-6 * np.abs(G).max())
    np.testing.assert_allclose(G, G.T)
    # positive definite on the interior control points (q'' = 0 and rest => q = 0)
    assert np.linalg.eigvalsh(G[2:-2, 2:-2]).min() > 0


@pytest.mark.parametrize("t_v", [0.5, 0.3])
def test_exact_optimum_lies_in_spline_space_with_via_knot(t_v):
    profile, cost = optimal_profile(t_v)
    K = 21
    knots = trajopt.make_knots(K, t_v)
    t = np.linspace(0, 1, 401)
    B = trajopt.basis_matrix(knots, t)[:, 2:-2]  # interior control points only (rest at ends)
    c = np.linalg.lstsq(B, profile(t), rcond=None)[0]
    np.testing.assert_allclose(B @ c, profile(t), atol=1e-12)
    G = trajopt.acceleration_gram(knots)[2:-2, 2:-2]
    assert c @ G @ c == pytest.approx(cost, rel=1e-10)
    # and not without the via knot (K = 20, uniform): the best fit is off and its cost is higher
    knots_u = trajopt.make_knots(20, t_v, knot_at_via=False)
    B_u = trajopt.basis_matrix(knots_u, t)[:, 2:-2]
    c_u = np.linalg.lstsq(B_u, profile(t), rcond=None)[0]
    assert np.max(np.abs(B_u @ c_u - profile(t))) > 1e-6


def test_bump_seed_profile_is_rest_to_rest_and_not_optimal():
    t = np.linspace(0, 1, 1001)
    s = trajopt.bump_profile(t, 0.5)
    assert s[0] == 0 and s[-1] == 0 and s[500] == pytest.approx(1.0)
    assert np.max(np.abs(s - optimal_profile(0.5)[0](t))) > 0.01


# ----------------------------------------------------------------------------- solved tasks
@pytest.fixture(scope="module")
def task2():
    return make_task("task2")


@pytest.fixture(scope="module")
def task1():
    return make_task("task1")


@pytest.fixture(scope="module")
def solved(task2, task1):
    """3 Task2 tasks and 1 Task1 task, solved once for the module."""
    out = []
    for task, n, seed in [(task2, 3, 11), (task1, 1, 12)]:
        for x in task.sample(n, seed):
            out.append((task, x, trajopt.solve_full_trajectory(task, x)))
    return out


def _independent_checks(task, x, res):
    """Constraint, rest-to-rest, exact cost and first-order structure, checked independently."""
    n = task.n_links
    assert res.success, res.status
    assert res.q.shape == (res.times.size, n)
    traj = res.trajectory()  # Drake's own B-spline evaluation
    q_v = traj.value(task.via_time)[:, 0]
    np.testing.assert_allclose(q_v, res.q_via, atol=1e-12)
    assert np.max(np.abs(task.residual(q_v, x))) < TOL_CONSTRAINT
    np.testing.assert_allclose(task.achieved(q_v), x, atol=TOL_CONSTRAINT)
    # rest to rest
    vel = traj.MakeDerivative(1)
    for t in (0.0, 1.0):
        np.testing.assert_allclose(traj.value(t)[:, 0], 0.0, atol=1e-14)
        np.testing.assert_allclose(vel.value(t)[:, 0], 0.0, atol=1e-12)
    # cost: Drake's second derivative, composite Simpson on a grid aligned with the knots
    # (exact for the piecewise-quadratic integrand |q''|^2)
    acc = traj.MakeDerivative(2)
    breaks = np.unique(res.knots)
    total = 0.0
    for lo, hi in zip(breaks[:-1], breaks[1:]):
        ts = np.array([lo + 1e-12, 0.5 * (lo + hi), hi - 1e-12])
        f = np.array([np.sum(acc.value(t)[:, 0] ** 2) for t in ts])
        total += (hi - lo) / 6.0 * (f[0] + 4 * f[1] + f[2])
    assert res.cost == pytest.approx(total, rel=1e-7)
    # and against finite differences of the sampled trajectory (coarser: O(h^2) error)
    t = np.linspace(0, 1, 4001)
    q = np.array([traj.value(s)[:, 0] for s in t]) if n <= 7 else res.evaluate(t)
    qdd = np.diff(q, 2, axis=0) / (t[1] - t[0]) ** 2
    fd_cost = np.sum(qdd**2) * (t[1] - t[0])
    assert res.cost == pytest.approx(fd_cost, rel=2e-3)
    # structure: any local minimum is the optimal profile times its posture
    profile, c = optimal_profile(task.via_time)
    assert res.cost == pytest.approx(c * q_v @ q_v, rel=1e-6)
    big = np.abs(q_v) > 1e-3 * np.abs(q_v).max()
    ratio = res.q[:, big] / q_v[big]
    expected = np.repeat(profile(res.times)[:, None], big.sum(), axis=1)  # (T, n_big)
    np.testing.assert_allclose(ratio, expected, atol=1e-5)
    # the posture is a stationary point of min |q|^2 s.t. residual = 0: q_v in the row space of J
    J = task.residual_jacobian(q_v, x)  # (m, n)
    lam = np.linalg.lstsq(J.T, q_v, rcond=None)[0]
    assert np.linalg.norm(J.T @ lam - q_v) < 1e-5 * np.linalg.norm(q_v)


def test_reference_solutions_are_feasible_exact_and_structured(solved):
    assert {task.name for task, _, _ in solved} == {"task1", "task2"}
    for task, x, res in solved:
        _independent_checks(task, x, res)
        assert res.seed_kind == "ik" and res.solver == "snopt"
        assert res.solve_time > 0 and res.total_time >= res.solve_time


def test_other_formulations_and_ipopt_agree_with_default(task2, solved):
    task, x, ref = next(s for s in solved if s[0] is task2)
    plain = trajopt.solve_full_trajectory(task, x, formulation="plain", via_variable=True)
    kto = trajopt.solve_full_trajectory(task, x, formulation="kto")
    ipopt = trajopt.solve_full_trajectory(task, x, solver="ipopt")
    for other in (plain, kto, ipopt):
        _independent_checks(task, x, other)
        assert other.cost == pytest.approx(ref.cost, rel=1e-7)
    assert ipopt.solver == "ipopt"
    assert kto.info["formulation"] == "kto" and kto.info["knot_at_via"]
    assert ref.info["ik_feasible"] is True and kto.info["ik_feasible"] is True
    # Drake's KTO basis is uniform: the same knots as make_knots(21, knot_at_via=False) ...
    np.testing.assert_allclose(kto.knots, trajopt.make_knots(21, 0.5, knot_at_via=False))
    # ... which for K = 21 at t_v = 0.5 coincide with the via-knot vector
    np.testing.assert_allclose(kto.knots, ref.knots, atol=1e-15)


def test_arm_input_is_end_effector_pose_task(task2, solved):
    task, x, ref = next(s for s in solved if s[0] is task2)
    res = trajopt.solve_full_trajectory(PlanarArm(7), x)
    assert res.cost == pytest.approx(ref.cost, rel=1e-7)
    np.testing.assert_allclose(PlanarArm(7).end_effector_pose(res.q_via), x, atol=TOL_CONSTRAINT)


def test_without_via_knot_cost_is_slightly_higher(task2, solved):
    task, x, ref = next(s for s in solved if s[0] is task2)
    res = trajopt.solve_full_trajectory(task, x, n_control_points=20, knot_at_via=False)
    assert np.max(np.abs(task.residual(res.q_via, x))) < TOL_CONSTRAINT
    # same posture basin: the spline cannot represent the optimal profile, so the cost rises
    profile, c = optimal_profile(0.5)
    assert res.cost > c * res.q_via @ res.q_via * (1 + 1e-6)
    assert ref.cost < res.cost < ref.cost * 1.01


def test_random_seed_is_deterministic_and_feasible(task2):
    x = task2.sample(1, 5)[0]
    a = trajopt.solve_full_trajectory(task2, x, q_seed="random", random_state=3)
    b = trajopt.solve_full_trajectory(task2, x, q_seed="random", random_state=3)
    assert a.seed_kind == "random"
    np.testing.assert_array_equal(a.control_points, b.control_points)
    _independent_checks(task2, x, a)


def test_posture_and_control_point_seeds(task2, solved):
    task, x, ref = next(s for s in solved if s[0] is task2)
    res = trajopt.solve_full_trajectory(task, x, q_seed=ref.q_via)
    assert res.info["ik_feasible"] is None  # no IK seed ran
    assert res.seed_kind == "posture" and res.cost == pytest.approx(ref.cost, rel=1e-7)
    res = trajopt.solve_full_trajectory(task, x, q_seed=ref.control_points)
    assert res.seed_kind == "control_points" and res.cost == pytest.approx(ref.cost, rel=1e-7)


# ----------------------------------------------------------------------------- fast vs reference
def _fast_postures(task, X):
    """The fast solver's postures for rows of X, or skip when demos does not provide one."""
    demos = pytest.importorskip("taskmp_drake.demos")
    if not hasattr(demos, "solve_postures"):
        pytest.skip("taskmp_drake.demos has no solve_postures yet")
    out = demos.solve_postures(task, X)
    assert out["solved"].all()
    return np.asarray(out["q_v"])


def test_fast_solver_not_worse_than_reference(solved):
    profile_cost = optimal_profile(0.5)[1]
    for task in {id(t): t for t, _, _ in solved}.values():
        rows = [(x, r) for t, x, r in solved if t is task]
        X = np.array([x for x, _ in rows])
        Q = _fast_postures(task, X)
        assert Q.shape == (len(rows), task.n_links)
        for q_v, (x, ref) in zip(Q, rows):
            assert np.max(np.abs(task.residual(q_v, x))) < TOL_CONSTRAINT
            assert profile_cost * q_v @ q_v <= ref.cost * (1 + 1e-6)


def test_reference_started_at_fast_posture_cannot_improve_it(solved):
    """The fast demo is a local optimum of the *full* trajectory problem: the reference, seeded with
    the fast posture (and the non-optimal bump profile), ends at the same cost, never lower."""
    profile_cost = optimal_profile(0.5)[1]
    for task in {id(t): t for t, _, _ in solved}.values():
        X = np.array([x for t, x, _ in solved if t is task])
        Q = _fast_postures(task, X)
        for q_v, x in zip(Q, X):
            res = trajopt.solve_full_trajectory(task, x, q_seed=q_v)
            assert res.success and res.residual_norm < TOL_CONSTRAINT
            assert res.cost == pytest.approx(profile_cost * q_v @ q_v, rel=1e-7)
            np.testing.assert_allclose(res.q_via, q_v, atol=1e-5)


def test_fast_solver_profile_matches_reference_shape(solved):
    demos = pytest.importorskip("taskmp_drake.demos")
    if not hasattr(demos, "time_profile"):
        pytest.skip("taskmp_drake.demos has no time_profile yet")
    for task, x, ref in solved:
        assert demos.profile_cost(task.via_time) == pytest.approx(
            ref.cost / (ref.q_via @ ref.q_via), rel=1e-6
        )
        s = demos.time_profile(ref.times, task.via_time)  # (T,)
        # reference q(t) against the fast path's s(t) q(t_v), all joints at once
        scale = np.abs(ref.q_via).max()
        np.testing.assert_allclose(ref.q, s[:, None] * ref.q_via[None, :], atol=1e-5 * scale)


# ----------------------------------------------------------------------------- slow sweeps
@pytest.mark.slow
@pytest.mark.parametrize("name,n", [("task2", 10), ("task1", 3)])
def test_many_reference_solutions(name, n):
    task = make_task(name)
    X = task.sample(n, 100)
    results = trajopt.solve_full_trajectories(task, X)
    for x, res in zip(X, results):
        _independent_checks(task, x, res)
    try:
        Q = _fast_postures(task, X)
    except pytest.skip.Exception:
        return
    c = optimal_profile(0.5)[1]
    for q_v, x, res in zip(Q, X, results):
        assert np.max(np.abs(task.residual(q_v, x))) < TOL_CONSTRAINT
        assert c * q_v @ q_v <= res.cost * (1 + 1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("name,n_tasks,n_seeds", [("task2", 3, 6), ("task1", 1, 4)])
def test_random_trajectory_seeds_never_beat_fast_solver(name, n_tasks, n_seeds):
    """Stress: full-trajectory solves from random control points reach feasible, structured local
    minima, and none is cheaper than the fast solver's demo (its global-optimality claim)."""
    task = make_task(name)
    X = task.sample(n_tasks, 7)
    Q = _fast_postures(task, X)
    c = optimal_profile(0.5)[1]
    for q_v, x in zip(Q, X):
        for seed in range(n_seeds):
            res = trajopt.solve_full_trajectory(
                task, x, q_seed="random", random_state=seed, random_scale=0.5
            )
            _independent_checks(task, x, res)
            assert res.cost >= c * q_v @ q_v * (1 - 1e-6)


# ----------------------------------------------------------------------------- bad input
def test_bad_inputs(task2):
    x = task2.sample(1, 0)[0]
    arm = PlanarArm(7)
    with pytest.raises(ValueError, match="via_time"):
        trajopt.solve_full_trajectory(arm, x, via_time=1.0)
    with pytest.raises(ValueError, match="via_time"):
        trajopt.solve_full_trajectory(arm, x, via_time=-0.1)
    with pytest.raises(ValueError, match="via_time"):
        trajopt.solve_full_trajectory(task2, x, via_time=0.3)
    with pytest.raises(ValueError, match="shape"):
        trajopt.solve_full_trajectory(task2, x[:2])
    with pytest.raises(ValueError, match="n_control_points"):
        trajopt.solve_full_trajectory(task2, x, n_control_points=4)
    with pytest.raises(TypeError, match="n_control_points"):
        trajopt.solve_full_trajectory(task2, x, n_control_points=20.0)
    with pytest.raises(ValueError, match="solver"):
        trajopt.solve_full_trajectory(task2, x, solver="gurobi")
    with pytest.raises(ValueError, match="formulation"):
        trajopt.solve_full_trajectory(task2, x, formulation="dense")
    with pytest.raises(ValueError, match="via_variable"):
        trajopt.solve_full_trajectory(task2, x, formulation="kto", via_variable=True)
    with pytest.raises(ValueError, match="q_seed"):
        trajopt.solve_full_trajectory(task2, x, q_seed="zeros")
    with pytest.raises(ValueError, match="q_seed"):
        trajopt.solve_full_trajectory(task2, x, q_seed=np.zeros(5))
    with pytest.raises(ValueError, match="times"):
        trajopt.solve_full_trajectory(task2, x, times=[0.0, 1.5])
    with pytest.raises(TypeError, match="task_or_arm"):
        trajopt.solve_full_trajectory(object(), x)
    with pytest.raises(ValueError, match="NaN"):
        trajopt.solve_full_trajectory(task2, np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="X"):
        trajopt.solve_full_trajectories(task2, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="derivative"):
        trajopt.basis_matrix(trajopt.make_knots(8), [0.5], derivative=4)
    # times outside the spline's [0, 1] are an error, not silently clamped to the end values
    knots = trajopt.make_knots(8)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        trajopt.basis_matrix(knots, [0.5, 1.2])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        trajopt.basis_matrix(knots, [-0.1], derivative=2)
    np.testing.assert_allclose(trajopt.basis_matrix(knots, [1.0 + 1e-13]), trajopt.basis_matrix(knots, [1.0]))


def test_ik_seed_reports_an_unreachable_task(task2):
    x = np.array([50.0, 0.0, 0.0])  # 50 m away from the base of a 7 m arm
    q_v, feasible = trajopt.solve_posture(task2, x, trajopt._ik_starts(7, 2))
    assert not feasible and q_v.shape == (7,)
    assert np.max(np.abs(task2.residual(q_v, x))) > 1.0
