"""Tests of taskmp_drake.point_tasks: residuals against the Drake plant's link tips, Jacobians
against finite differences, reach against a least-squares solve, registration and bad input."""

import numpy as np
import pytest
from scipy.optimize import least_squares

from taskmp_drake import point_tasks as P
from taskmp_drake.tasks import TASKS, make_task, task_from_config

PLANAR = sorted(n for n in TASKS if "-point" in n)


def test_registered_and_named():
    assert set(P.POINT_SUB_TASKS["task1"]) == {"task1-y11-point", "task1-yee-point"}
    assert len(P.POINT_SUB_TASKS["task3"]) == 3
    t = make_task("task1-y11-point")
    assert t.variable_names == ("y_11",) and t.constraint_names == ("x_11 - x_c", "y_11 - y_11*")
    g = make_task(P.GOAL_TASKS["task1-y11-point"])
    assert g.variable_names == ("y_11", "gx_ee", "gy_ee")
    assert task_from_config(g.config()).config() == g.config()


@pytest.mark.parametrize("name", PLANAR)
def test_residual_matches_plant_and_jacobian_finite_differences(name):
    task = make_task(name)
    rng = np.random.default_rng(0)
    Q = rng.normal(size=(3, task.n_links)) * 0.5
    X = task.sample(3, 1)
    R, J = task.residual_and_jacobian(Q, X)
    tips = {"11": 10, "7": 6, "14": 13, "ee": task.n_links - 1}
    for q, x, r in zip(Q, X, R):
        pts = task.arm.plant_link_tips(q)
        expected, j = [], 0
        for _, label, own in task.targets:
            p = pts[tips[label]]
            if own:
                expected += [p[0] - task.x_c, p[1] - x[j]]
                j += 1
            else:
                expected += [p[0] - x[j], p[1] - x[j + 1]]
                j += 2
        np.testing.assert_allclose(r, expected, atol=1e-10)
    eps = 1e-6
    for k in range(task.n_links):
        e = np.zeros(task.n_links)
        e[k] = eps
        fd = (task.residual(Q + e, X) - task.residual(Q - e, X)) / (2 * eps)
        np.testing.assert_allclose(J[..., k], fd, atol=1e-7)
    # achieved meets the own points' heights and the goals exactly
    A = task.achieved(Q)
    own_rows = [i for i, c in enumerate(task.constraint_names) if not c.startswith("x_") or "gx" in c]
    np.testing.assert_allclose(task.residual(Q, A)[:, own_rows], 0, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["task1-y11-point+goal", "task3-y14-point+goal"])
def test_reach_agrees_with_a_least_squares_solve(name):
    task = make_task(name)
    rng = np.random.default_rng(2)
    lo, hi = task.bounds()
    X = lo + (hi - lo) * rng.uniform(-0.6, 1.6, size=(30, task.dim))  # inside and outside the box
    ok = task.reachable(X)
    assert ok.any() and (~ok).any()
    for x, reach in zip(X[:12], ok[:12]):
        best = min((least_squares(lambda q: task.residual(q, x), rng.normal(size=task.n_links) * 0.3)
                    for _ in range(4)), key=lambda s: s.cost)
        assert (best.cost < 1e-12) == bool(reach) or abs(best.cost) < 1e-6 and reach


def test_bad_ranges():
    with pytest.raises(ValueError, match="reach"):
        make_task("task1-y11-point+goal", ranges={"y_11": (-4, 4), "gx_ee": (6, 30), "gy_ee": (-4, 4)})


def test_point_tasks_pickle_for_worker_processes():
    import pickle

    for name in PLANAR:
        t = make_task(name)
        assert pickle.loads(pickle.dumps(t)).config() == t.config()
