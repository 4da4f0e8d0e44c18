"""The spatial 7-DoF arm's tasks and demonstrations: residuals against the Drake plant,
Jacobians and Lagrangian Hessians against finite differences, ranges inside the workspace,
joint limits along whole demonstrations, the profile's range."""

import pickle

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from taskmp_drake.demos import (generate_demos, profile_range, solve_postures, time_profile,
                                via_limits)
from taskmp_drake.tasks import (SPATIAL_NOMINAL_ROTATION, SPATIAL_TASKS, make_task,
                                task_from_config)

NAMES = sorted(SPATIAL_TASKS)


@pytest.fixture(scope="module")
def tasks():
    return {name: make_task(name) for name in NAMES}


def _plant_residual(task, q, x):
    """Residual from the plant's ee pose and scipy's rotation-vector map (independent path)."""
    p, R = task.arm.plant_ee_pose(q)
    phi = Rotation.from_matrix(SPATIAL_NOMINAL_ROTATION.T @ R).as_rotvec()
    parts = {"spatial-pose": np.r_[p, phi], "spatial-position": p, "spatial-orientation": phi}
    return parts[task.name] - x


@pytest.mark.parametrize("name", NAMES)
def test_residual_matches_plant_and_derivatives_match_finite_differences(tasks, name):
    task = tasks[name]
    rng = np.random.default_rng(0)
    X = task.sample(6, random_state=1)
    Q = rng.normal(scale=0.6, size=(6, 7))
    r, J = task.residual_and_jacobian(Q, X)
    assert r.shape == (6, task.n_constraints) and J.shape == (6, task.n_constraints, 7)
    for q, x, ri in zip(Q, X, r):
        np.testing.assert_allclose(ri, _plant_residual(task, q, x), atol=1e-10)
    eps = 1e-6
    fd = np.stack([(task.residual(Q + eps * e, X) - task.residual(Q - eps * e, X)) / (2 * eps)
                   for e in np.eye(7)], axis=-1)
    np.testing.assert_allclose(J, fd, atol=1e-7)
    lam = rng.normal(size=(6, task.n_constraints))
    H = task.lagrangian_hessian(Q, lam)
    g = lambda qq: np.einsum("kmn,km->kn", task.residual_jacobian(qq, X), lam)  # noqa: E731
    fdH = np.stack([(g(Q + 1e-4 * e) - g(Q - 1e-4 * e)) / 2e-4 for e in np.eye(7)], axis=-1)
    np.testing.assert_allclose(H, fdH, atol=1e-6)
    np.testing.assert_allclose(task.achieved(Q), X + r, atol=1e-12)


def test_default_ranges_are_solved_within_limits(tasks):
    """Corners and random points of every default box get a demonstration within the limits."""
    for name in NAMES:
        task = tasks[name]
        lo, hi = task.bounds()
        rng = np.random.default_rng(5)
        corners = np.where(rng.uniform(size=(8, task.dim)) < 0.5, lo, hi)
        X = np.concatenate([corners, task.sample(8, random_state=2)])
        out = solve_postures(task, X, seed=0, polish="none")
        assert out["solved"].all(), name
        lim_lo, lim_hi = via_limits(task)
        assert np.all((out["q_v"] >= lim_lo) & (out["q_v"] <= lim_hi))
        assert np.abs(task.residual(out["q_v"], X)).max() < 1e-9


def test_bad_ranges_and_inputs():
    with pytest.raises(ValueError, match="workspace"):
        make_task("spatial-pose", ranges={"x": (0.55, 1.2), "y": (-0.1, 0.1), "z": (0.3, 0.5),
                                          "rx": (0, 0), "ry": (0, 0), "rz": (0, 0)})
    with pytest.raises(ValueError, match="workspace"):
        make_task("spatial-position", ranges={"x": (0.0, 0.1), "y": (0, 0), "z": (0.36, 0.4)})
    with pytest.raises(ValueError, match="exactly the variables"):
        make_task("spatial-orientation", ranges={"x": (0, 1)})
    with pytest.raises(ValueError, match="iiwa14"):
        make_task("spatial-pose", model="ur5")
    with pytest.raises(TypeError):
        make_task("spatial-pose", arm="iiwa")
    task = make_task("spatial-pose")
    with pytest.raises(ValueError):
        task.residual(np.zeros(6), np.zeros(6))
    with pytest.raises(NotImplementedError):
        task.mirror(np.zeros(6))


def test_config_round_trip_and_pickle(tasks):
    for name in NAMES:
        task = tasks[name]
        again = task_from_config(task.config())
        assert again.config() == task.config()
        X = task.sample(3, random_state=0)
        clone = pickle.loads(pickle.dumps(task))
        q = np.full((3, 7), 0.1)
        np.testing.assert_array_equal(clone.residual(q, X), task.residual(q, X))


def test_profile_range_and_limits_along_the_motion():
    assert profile_range(0.5) == (0.0, 1.0)
    t = np.linspace(0, 1, 200001)
    for tv in (0.3, 0.5, 0.65):
        s = time_profile(t, tv)
        lo, hi = profile_range(tv)
        assert abs(s.max() - hi) < 1e-9 and abs(s.min() - lo) < 1e-9
        assert (hi > 1 + 1e-3) == (tv != 0.5)
    # a demonstration at t_v = 0.3 (s overshoots 1) stays within the limits along the motion
    task = make_task("spatial-pose", via_time=0.3)
    lo, hi = via_limits(task)
    np.testing.assert_allclose(hi, task.joint_limits[1] / profile_range(0.3)[1])
    assert np.all(lo > task.joint_limits[0])


def test_generated_spatial_demos_within_limits_along_trajectories(tmp_path):
    task = make_task("spatial-pose")
    ds = generate_demos(task, 12, 3, n_basis=8, n_times=101, cache_dir=tmp_path, progress=False)
    lower, upper = task.joint_limits
    assert np.all((ds.Q >= lower) & (ds.Q <= upper))
    assert np.abs(task.residual(ds.q_v, ds.X)).max() < 1e-9
    np.testing.assert_allclose(ds.costs, 192.0 * np.sum(ds.q_v**2, 1))
    again = generate_demos(task, 12, 3, n_basis=8, n_times=101, cache_dir=tmp_path, progress=False)
    np.testing.assert_array_equal(again.q_v, ds.q_v)
    assert ds.task.config() == task.config()


def test_link_points_and_3d_arm_motion_in_rerun(tmp_path, tasks):
    from taskmp_drake.runlog import RunLog, rrd_entity_row_counts

    task = tasks["spatial-pose"]
    Q = np.linspace(0, 1, 15)[:, None] * np.full(7, 0.3)
    P = task.link_points(Q)
    assert P.shape == (15, 9, 3)
    np.testing.assert_allclose(P[:, -1], task.arm.ee_pose(Q)[0], atol=1e-12)
    np.testing.assert_allclose(P[0, :, :2], 0.0, atol=1e-12)  # upright at q = 0
    x = task.sample(1, random_state=0)[0]
    np.testing.assert_array_equal(task.target_points(x), x[None, :3])
    assert tasks["spatial-orientation"].target_points(np.zeros(3)).shape == (0, 3)
    with RunLog(tmp_path, "spatial") as log:
        log.log_arm_motion("arm/spatial", np.linspace(0, 1, 15), P, P + 0.01,
                           target=task.target_points(x))
    counts = rrd_entity_row_counts(tmp_path / "run.rrd")
    assert any("arm/spatial/achieved" in k for k in counts)


def test_task_errors_of_a_spatial_task_as_3d_points(tmp_path):
    from rerun.chunk import RrdReader

    from taskmp_drake.runlog import RunLog

    rng = np.random.default_rng(1)
    Xd = rng.normal(size=(5, 6))
    Xa = Xd + 0.01 * rng.normal(size=(5, 6))
    with RunLog(tmp_path, "errors") as log:
        err = log.log_task_errors("errors/pose", Xd, Xa, dims=3)
        with pytest.raises(ValueError, match="dims"):
            log.log_task_errors("errors/bad", Xd[:, :2], Xa[:, :2], dims=3)
    np.testing.assert_allclose(err, ((Xa - Xd) ** 2).sum(1))
    got = {}
    for c in RrdReader(str(tmp_path / "run.rrd")).stream():
        if c.entity_path in ("/errors/pose/desired", "/errors/pose/achieved"):
            batch = c.to_record_batch()
            if "Points3D:positions" in batch.schema.names:
                got[c.entity_path] = np.array(batch.column("Points3D:positions").to_pylist()[0])
    np.testing.assert_allclose(got["/errors/pose/desired"], Xd[:, :3], rtol=1e-6)
    np.testing.assert_allclose(got["/errors/pose/achieved"], Xa[:, :3], rtol=1e-6)


@pytest.mark.slow
def test_fast_demos_not_worse_than_kinematic_trajectory_optimization():
    """The reference (Drake's KinematicTrajectoryOptimization + SNOPT, joint limits on the control
    points) never finds a lower cost than the fast path on the same targets."""
    from taskmp_drake.trajopt import solve_full_trajectory

    task = make_task("spatial-pose")
    X = task.sample(3, random_state=8)
    out = solve_postures(task, X, seed=0)
    fast = 192.0 * np.sum(out["q_v"] ** 2, axis=1)
    for x, c in zip(X, fast):
        ref = solve_full_trajectory(task, x, formulation="kto")
        assert ref.residual_norm < 1e-8
        lower, upper = task.joint_limits
        assert np.all((ref.q >= lower - 1e-9) & (ref.q <= upper + 1e-9))
        assert c <= ref.cost * (1 + 1e-6)


@pytest.mark.slow
def test_spatial_results_do_not_depend_on_n_jobs():
    task = make_task("spatial-pose")
    X = task.sample(40, random_state=3)
    kw = dict(seed=1, chunk_rows=64, polish="verify")
    a = solve_postures(task, X, n_jobs=1, **kw)
    b = solve_postures(task, X, n_jobs=2, **kw)
    np.testing.assert_array_equal(a["q_v"], b["q_v"])
    assert a["solved"].all()


def test_spatial_task_on_an_arm_built_from_a_plant_gets_its_own_workspace_box():
    """``SpatialPose(arm=...)`` on another arm does not keep the iiwa's box or orientation."""
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant

    from taskmp_drake.arms import Arm, model_file
    from taskmp_drake.tasks import SpatialPose

    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(str(model_file("ur5e")))
    plant.Finalize()
    arm = Arm(plant, ee_frame="tool0")
    task = SpatialPose(arm=arm)
    iiwa = make_task("spatial-pose")
    assert task.ranges != iiwa.ranges and task.model is None
    assert not np.allclose(task.nominal_rotation, SPATIAL_NOMINAL_ROTATION)
    # the same box as the shipped model's (same kinematics and rest posture, same samples)
    assert task.ranges == make_task("spatial-pose", model="ur5e").ranges
    # every checked point of the box is met within the limits (solved by the demo solver too)
    X = np.concatenate([task._corners()[::7], task.sample(8, random_state=0)])
    out = solve_postures(task, X, seed=0, polish="none")
    assert out["solved"].all()
    # its configuration cannot name a model file: rebuilding it says so
    clone = pickle.loads(pickle.dumps(task))
    with pytest.raises(RuntimeError, match="built from a plant"):
        clone.arm


def test_iiwa_reach_bounds_are_its_link_lengths():
    task = make_task("spatial-position")
    base, d_min, d_max = task.reach_bounds
    np.testing.assert_allclose(base, [0, 0, 0.36], atol=1e-12)
    assert np.isclose(d_max, 0.42 + 0.40 + 0.126)
    # sampled lower bound: below the true one (elbow at its 120 deg limit, flange folded back)
    a, b = 0.42, 0.40
    assert d_min <= np.sqrt(a * a + b * b + 2 * a * b * np.cos(np.deg2rad(120))) - 0.126 + 0.05
