"""Tests of taskmp_drake.tasks: residuals against the Drake plant, Jacobians against the arm and
finite differences, reachability against brute force and a least-squares solve, bad input."""

import pickle

import numpy as np
import pytest
from scipy.optimize import least_squares

from taskmp_drake.arms import PlanarArm
from taskmp_drake.tasks import TASK2_WIDE_RANGES, TASKS, Task1, Task1Y11, Task1Yee, Task2, make_task, task_from_config

NAMES = sorted(n for n in TASKS if not n.startswith(("task3", "spatial", "seq-")) and "-point" not in n)  # own test files
#: every planar line and pose task: the derivative and mirror tests below serve them all
PLANAR = NAMES + ["task3", "task3-y7", "task3-y14", "task3-yee"]


@pytest.fixture(scope="module")
def tasks():
    return {name: make_task(name) for name in PLANAR}


def _plant_residual(task, q, x):
    """Independent residual from the Drake plant for one posture."""
    arm = task.arm
    tips = arm.plant_link_tips(q)
    if task.name == "task2":
        ee = tips[-1]
        pose = arm.plant_end_effector_pose(q)
        dphi = np.sum(q) - x[2]  # unwrapped orientation
        assert np.isclose(np.angle(np.exp(1j * (pose[2] - np.sum(q)))), 0, atol=1e-9)
        return np.array([ee[0] - x[0], ee[1] - x[1], dphi])
    xc, t11, ee = task.x_c, tips[10], tips[-1]
    if task.name == "task1":
        return np.array([t11[0] - xc, t11[1] - x[0], ee[0] - xc, ee[1] - x[1]])
    if task.name == "task1-y11":
        return np.array([t11[0] - xc, t11[1] - x[0], ee[0] - xc])
    return np.array([t11[0] - xc, ee[0] - xc, ee[1] - x[0]])


@pytest.mark.parametrize("name", NAMES)
def test_residual_and_achieved_match_plant(tasks, name):
    task = tasks[name]
    rng = np.random.default_rng(1)
    Q = rng.normal(size=(4, task.n_links))
    X = task.sample(4, random_state=2)
    R = task.residual(Q, X)
    assert R.shape == (4, task.n_constraints)
    for q, x, r in zip(Q, X, R):
        np.testing.assert_allclose(r, _plant_residual(task, q, x), atol=1e-10)
    # achieved = the target that zeroes the y/pose rows; constraint_error = residual squared
    A = task.achieved(Q)
    assert A.shape == (4, task.dim)
    np.testing.assert_allclose(task.constraint_error(Q, X), R**2)
    if name == "task2":
        np.testing.assert_allclose(task.residual(Q, A), 0, atol=1e-12)
    else:
        tips = task.arm.link_tips(Q)
        heights = {"y_11": tips[:, 10, 1], "y_ee": tips[:, -1, 1]}
        np.testing.assert_allclose(A, np.stack([heights[v] for v in task.variable_names], -1))


@pytest.mark.parametrize("name", PLANAR)
def test_jacobian_matches_arm_and_finite_differences(tasks, name):
    task = tasks[name]
    rng = np.random.default_rng(3)
    Q = rng.normal(size=(3, 2, task.n_links))  # extra batch dimension
    X = task.sample(2, random_state=4)  # broadcasts against (3, 2)
    r, J = task.residual_and_jacobian(Q, X)
    assert r.shape == (3, 2, task.n_constraints) and J.shape == (3, 2, task.n_constraints, task.n_links)
    np.testing.assert_array_equal(task.residual_jacobian(Q, X), J)
    # rows from the arm's full tip Jacobians (which the arm tests check against the plant)
    Jt = task.arm.tip_jacobians(Q)  # (3, 2, n, 2, n)
    ee, t11 = Jt[..., -1, :, :], Jt[..., min(10, task.n_links - 1), :, :]
    ones = np.ones(Q.shape[:-1] + (1, task.n_links))
    expected = {
        "task2": lambda: np.concatenate([ee, ones], -2),
        "task1": lambda: np.concatenate([t11, ee], -2),
        "task1-y11": lambda: np.concatenate([t11, ee[..., :1, :]], -2),
        "task1-yee": lambda: np.concatenate([t11[..., :1, :], ee], -2),
    }.get(name)
    if expected is not None:  # (the Task3 family: finite differences only)
        np.testing.assert_allclose(J, expected(), atol=1e-12)
    # central finite differences
    eps = 1e-6
    E = np.eye(task.n_links)
    fd = np.stack(
        [(task.residual(Q + eps * E[j], X) - task.residual(Q - eps * E[j], X)) / (2 * eps)
         for j in range(task.n_links)],
        axis=-1,
    )
    np.testing.assert_allclose(J, fd, atol=1e-7)


def test_default_ranges_documented_values():
    t1, t2 = Task1(), Task2()
    assert t1.x_c == 8.0 and t1.ranges == {"y_11": (-4.0, 4.0), "y_ee": (-4.0, 4.0)}
    assert t2.ranges["x"] == (5.0, 6.0) and t2.ranges["y"] == (-1.0, 1.0)
    np.testing.assert_allclose(t2.ranges["phi"], (0.0, np.pi / 3))
    wide = Task2(ranges=TASK2_WIDE_RANGES)
    assert wide.ranges["x"] == (2.0, 5.0) and wide.reachable(wide.sample(200, 0)).all()
    assert t1.n_links == 20 and t2.n_links == 7 and t1.via_time == 0.5
    assert t1.variable_names == ("y_11", "y_ee") and t2.units == ("m", "m", "rad")


@pytest.mark.parametrize("name", NAMES)
def test_samples_in_box_deterministic_and_reachable(tasks, name):
    task = tasks[name]
    X = task.sample(500, random_state=7)
    assert X.shape == (500, task.dim)
    lo = np.array([task.ranges[v][0] for v in task.variable_names])
    hi = np.array([task.ranges[v][1] for v in task.variable_names])
    assert np.all(X >= lo) and np.all(X <= hi)
    np.testing.assert_array_equal(X, task.sample(500, random_state=7))
    assert task.reachable(X).all()


def test_task1_heights_weakly_correlated_large_spread():
    X = Task1().sample(2000, random_state=0)
    assert abs(np.corrcoef(X.T)[0, 1]) < 0.1
    assert np.all(X.std(axis=0) > 2.0)


@pytest.mark.parametrize("name", NAMES)
def test_reachable_box_points_are_solvable(tasks, name):
    """Independent check of reachability: least squares drives the residual to zero."""
    task = tasks[name]
    X = task._corners()  # the hardest points of the box
    rng = np.random.default_rng(0)
    for x in X:
        best = np.inf
        for _ in range(5):
            sol = least_squares(
                lambda q: task.residual(q, x), rng.normal(scale=0.5, size=task.n_links),
                jac=lambda q: task.residual_jacobian(q, x), xtol=1e-14, ftol=1e-14, gtol=1e-14,
            )
            best = min(best, np.max(np.abs(sol.fun)))
            if best < 1e-8:
                break
        assert best < 1e-8, (name, x)


def test_task2_range_check_agrees_with_brute_force():
    """Exact box check vs a dense grid of wrist distances."""
    def max_wrist(ranges):
        xs = np.linspace(*ranges["x"], 31)
        ys = np.linspace(*ranges["y"], 31)
        ps = np.linspace(*ranges["phi"], 721)
        x, y, p = np.meshgrid(xs, ys, ps, indexing="ij")
        return np.max(np.hypot(x - np.cos(p), y - np.sin(p)))

    assert max_wrist(Task2().ranges) <= 6.0
    assert np.isclose(max_wrist(Task2().ranges), np.hypot(6 - np.cos(np.pi / 3), 1 + np.sin(np.pi / 3)))
    assert max_wrist(TASK2_WIDE_RANGES) <= 6.0
    assert np.isclose(max_wrist(TASK2_WIDE_RANGES), np.hypot(5 - np.cos(np.pi / 3), 2 + np.sin(np.pi / 3)))
    bad = {"x": (2.0, 5.0), "y": (-2.0, 2.0), "phi": (-2.0, 2.0)}
    assert max_wrist(bad) > 6.0
    with pytest.raises(ValueError, match="not all reachable"):
        Task2(ranges=bad)
    # orientation range that contains the direction back towards the base from a far corner
    with pytest.raises(ValueError, match="wrist"):
        Task2(ranges={"x": (5.5, 5.5), "y": (0.0, 0.0), "phi": (3.0, 3.3)})
    Task2(ranges={"x": (5.5, 5.5), "y": (0.0, 0.0), "phi": (-0.1, 0.1)})  # reachable


def test_reachable_flags_points_out_of_reach():
    t1, t2, ty11, tyee = Task1(), Task2(), Task1Y11(), Task1Yee()
    assert t1.reachable(np.array([[0.0, 0.0], [7.7, 7.7], [-4.0, 4.5], [0.0, 18.0]])).tolist() == [
        True, False, True, False]  # |(8, 7.7)| > 11; |(8, 18)| > 20 and |18 - 0| > 9
    assert not t1.reachable(np.array([-4.5, 4.6]))  # 9.1 apart > 9 links
    assert t2.reachable(np.array([[3.0, 0.0, 0.0], [7.0, 0.0, 0.0], [6.9, 0.0, np.pi]])).tolist() == [
        True, True, False]
    assert ty11.reachable(np.array([[7.5], [7.6]])).tolist() == [True, False]  # sqrt(121-64)=7.55
    h = np.sqrt(121 - 64) + 9
    assert tyee.reachable(np.array([[h - 1e-6], [h + 1e-6]])).tolist() == [True, False]


def test_mirror_symmetry_of_task1():
    task = Task1()
    q = np.random.default_rng(5).normal(size=(6, 20))
    np.testing.assert_allclose(task.achieved(-q), -task.achieved(q), atol=1e-12)
    X = task.sample(6, 1)
    r, r_m = task.residual(q, X), task.residual(-q, -X)
    np.testing.assert_allclose(r_m, r * np.array([1, -1, 1, -1]), atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"via_time": 0.0}, "open interval"),
        ({"via_time": 1.0}, "open interval"),
        ({"via_time": -0.2}, "open interval"),
        ({"ranges": {"y_11": (-10.0, 10.0), "y_ee": (-4.0, 4.0)}}, "not all reachable"),
        ({"ranges": {"y_11": (-4.0, 4.0), "y_ee": (-14.0, 4.0)}}, "not all reachable"),
        ({"ranges": {"y_11": (-4.0, 4.0)}}, "exactly the variables"),
        ({"ranges": {"y_11": (4.0, -4.0), "y_ee": (-4.0, 4.0)}}, "lo <= hi"),
        ({"n_links": 12}, "at least 13 links"),
        ({"x_c": 12.0}, "not all reachable"),
    ],
)
def test_task1_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Task1(**kwargs)


def test_other_bad_input():
    with pytest.raises(TypeError, match="via_time"):
        Task2(via_time="0.5")
    with pytest.raises(ValueError, match="at least 3 links"):
        Task2(n_links=2)
    with pytest.raises(ValueError, match="at least 13 links"):
        Task1(arm=PlanarArm(7))
    with pytest.raises(TypeError, match="PlanarArm"):
        Task2(arm="seven links")
    with pytest.raises(ValueError, match="unknown task"):
        make_task("task4")
    with pytest.raises(ValueError, match="not all reachable"):
        Task2(ranges={"x": (2.0, 7.5), "y": (-2.0, 2.0), "phi": (-0.5, 0.5)})
    with pytest.raises(ValueError, match="not all reachable"):
        Task1Y11(ranges={"y_11": (-8.0, 0.0)})
    with pytest.raises(ValueError, match="not all reachable"):
        Task1Yee(ranges={"y_ee": (0.0, 17.0)})
    task = Task2()
    for n in (0, -3):
        with pytest.raises(ValueError, match="n must be >= 1"):
            task.sample(n)
    with pytest.raises(TypeError):
        task.sample(2.5)
    with pytest.raises(ValueError, match=r"q_v must have shape \(\.\.\., 7\)"):
        task.residual(np.zeros(6), np.zeros(3))
    with pytest.raises(ValueError, match="X must have shape"):
        task.residual(np.zeros(7), np.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        task.achieved(np.full(7, np.nan))


def test_arm_passed_in_config_roundtrip_and_pickle():
    arm = PlanarArm(20)
    task = Task1(arm=arm, via_time=0.4, x_c=7.0, ranges={"y_11": (-3.0, 3.0), "y_ee": (-2.0, 5.0)})
    assert task.arm is arm
    again = task_from_config(task.config())
    assert again.config() == task.config() and isinstance(again, Task1)
    clone = pickle.loads(pickle.dumps(task))
    assert clone._arm is None and clone.config() == task.config()
    q = np.random.default_rng(0).normal(size=20)
    np.testing.assert_array_equal(clone.achieved(q), task.achieved(q))
    with pytest.raises(ValueError, match="disagrees"):
        Task2(arm=PlanarArm(7), n_links=8)


@pytest.mark.parametrize("name", PLANAR)
def test_lagrangian_hessian_matches_finite_differences(tasks, name):
    task = tasks[name]
    rng = np.random.default_rng(8)
    q = rng.normal(size=(2, task.n_links))
    lam = rng.normal(size=(2, task.n_constraints))
    x = task.sample(2, 0)
    H = task.lagrangian_hessian(q, lam)
    assert H.shape == (2, task.n_links, task.n_links)
    np.testing.assert_allclose(H, np.swapaxes(H, -1, -2))
    eps = 1e-6
    E = np.eye(task.n_links)
    # d/dq_k of J^T lam, central differences
    grad = lambda qq: np.einsum("...mn,...m->...n", task.residual_jacobian(qq, x), lam)  # noqa: E731
    fd = np.stack([(grad(q + eps * E[k]) - grad(q - eps * E[k])) / (2 * eps)
                   for k in range(task.n_links)], axis=-1)
    np.testing.assert_allclose(H, fd, atol=1e-7)
    with pytest.raises(ValueError, match="lam must have shape"):
        task.lagrangian_hessian(q, lam[:, :1])


@pytest.mark.parametrize("name", PLANAR)
def test_mirror_maps_postures_to_negated_postures(tasks, name):
    task = tasks[name]
    q = np.random.default_rng(9).normal(size=(5, task.n_links))
    X = task.sample(5, 3)
    np.testing.assert_allclose(task.achieved(-q), task.mirror(task.achieved(q)), atol=1e-12)
    np.testing.assert_allclose(np.abs(task.residual(-q, task.mirror(X))), np.abs(task.residual(q, X)),
                               atol=1e-12)
    np.testing.assert_array_equal(task.mirror(task.mirror(X)), X)


def test_tasks_registry_refuses_a_name_twice_and_a_new_task_is_one_entry():
    """TASKS is the one extension mechanism's Registry: a second class under a registered name is
    refused, and a new task is one entry where its class is defined (then built by name, rebuilt
    from its configuration, and checked on the plant through its inherited row declaration)."""
    from taskmp_drake.demos import drake_residual_error
    from taskmp_drake.registry import Registry

    assert isinstance(TASKS, Registry)
    with pytest.raises(ValueError, match="registered already"):
        TASKS.register("task2", Task2)

    class ShortTask2(Task2):
        name = "task2-test-short"
        default_ranges = {"x": (5.0, 5.5), "y": (-0.5, 0.5), "phi": (0.0, 0.5)}

    TASKS.register(ShortTask2.name, ShortTask2)
    try:
        task = make_task("task2-test-short")
        assert type(task) is ShortTask2 and task.ranges == ShortTask2.default_ranges
        assert type(task_from_config(task.config())) is ShortTask2
        X = task.sample(2, random_state=0)
        assert np.all(drake_residual_error(task, np.zeros((2, 7)), X) > 0.1)
    finally:
        dict.pop(TASKS, ShortTask2.name)
    assert "task2-test-short" not in TASKS
