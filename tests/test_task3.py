"""Tests of Task3 (three points on the line x = x_c) and its sub-tasks: residuals against the Drake
plant, reach against least squares and points just outside, bad input (Jacobians, Lagrangian
Hessians and mirror symmetry: the planar tests of test_tasks.py)."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from taskmp_drake.tasks import SUB_TASKS, TASKS, Task3, make_task, task_from_config

NAMES = ["task3", "task3-y7", "task3-y14", "task3-yee"]
HEIGHT_TIP = {"y_7": 6, "y_14": 13, "y_ee": 19}


@pytest.fixture(scope="module")
def tasks():
    return {name: make_task(name) for name in NAMES}


def _plant_residual(task, q, x):
    """Independent residual from the Drake plant: x rows of every tip, y rows of prescribed ones."""
    tips = task.arm.plant_link_tips(q)
    out = []
    for name in ("y_7", "y_14", "y_ee"):
        p = tips[HEIGHT_TIP[name]]
        out.append(p[0] - task.x_c)
        if name in task.variable_names:
            out.append(p[1] - x[task.variable_names.index(name)])
    return np.array(out)


def test_registry_and_sub_tasks():
    assert SUB_TASKS["task3"] == ("task3-y7", "task3-y14", "task3-yee")
    assert all(n in TASKS for n in NAMES)
    t = Task3()
    assert t.dim == 3 and t.n_constraints == 6 and t.x_c == 5.0 and t.tips == (6, 13, 19)
    assert t.constraint_names[:2] == ("x_7 - x_c", "y_7 - y_7*")
    for n in NAMES:
        task = make_task(n)
        again = task_from_config(task.config())
        assert type(again) is type(task) and again.ranges == task.ranges


@pytest.mark.parametrize("name", NAMES)
def test_residual_and_achieved_match_plant(tasks, name):
    task = tasks[name]
    Q = np.random.default_rng(1).normal(size=(3, task.n_links))
    X = task.sample(3, random_state=2)
    R = task.residual(Q, X)
    assert R.shape == (3, task.n_constraints)
    for q, x, r in zip(Q, X, R):
        np.testing.assert_allclose(r, _plant_residual(task, q, x), atol=1e-10)
    tips = task.arm.link_tips(Q)
    expected = np.stack([tips[:, HEIGHT_TIP[v], 1] for v in task.variable_names], -1)
    np.testing.assert_allclose(task.achieved(Q), expected, atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_box_corners_are_solvable(tasks, name):
    task = tasks[name]
    rng = np.random.default_rng(0)
    for x in task._corners():
        best = np.inf
        for _ in range(5):
            sol = least_squares(lambda q: task.residual(q, x), rng.normal(scale=0.5, size=task.n_links),
                                jac=lambda q: task.residual_jacobian(q, x), xtol=1e-14, ftol=1e-14,
                                gtol=1e-14)
            best = min(best, np.max(np.abs(sol.fun)))
            if best < 1e-8:
                break
        assert best < 1e-8, (name, x)


def test_reach_limits_exact():
    h0 = np.sqrt(7.0**2 - 5.0**2)  # tip 7 on x = 5: |y_7| <= sqrt(49 - 25)
    t = make_task("task3-y7", ranges={"y_7": (-1.0, 1.0)})
    assert t.reachable(np.array([[h0 - 1e-9], [h0 + 1e-6]])).tolist() == [True, False]
    t = make_task("task3-y14", ranges={"y_14": (-1.0, 1.0)})
    assert t.reachable(np.array([[h0 + 7 - 1e-9], [h0 + 7 + 1e-6]])).tolist() == [True, False]
    t = make_task("task3-yee", ranges={"y_ee": (-1.0, 1.0)})
    assert t.reachable(np.array([[h0 + 13 - 1e-9], [h0 + 13 + 1e-6]])).tolist() == [True, False]
    t = Task3()
    X = np.array([[0.0, 7.0, 13.0], [0.0, 7.0 + 1e-6, 13.0], [0.0, 7.0, 13.0 + 1e-6], [h0 + 1e-6, 0, 0]])
    assert t.reachable(X).tolist() == [True, False, False, False]


def test_bad_ranges_and_arguments():
    with pytest.raises(ValueError, match="not all reachable"):
        Task3(ranges={"y_7": (-5.0, 5.0), "y_14": (-1, 1), "y_ee": (-1, 1)})
    with pytest.raises(ValueError, match="not all reachable"):
        Task3(ranges={"y_7": (0, 0), "y_14": (-3, -3), "y_ee": (3.5, 3.5)})
    with pytest.raises(ValueError, match="at least 16 links"):
        Task3(n_links=15)
    with pytest.raises(TypeError, match="x_c"):
        Task3(x_c="5")
    with pytest.raises(ValueError, match="exactly the variables"):
        make_task("task3-y7", ranges={"y_ee": (0, 1)})
