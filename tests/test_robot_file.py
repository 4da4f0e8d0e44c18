"""Any arm from a file: a URDF written here (not shipped) and the shipped UR5e-like arm, end to
end -- FK against the Drake plant, clear errors for bad files, the rest posture, demonstrations
within the limits along the whole motion and meeting the task (Drake check passing), the CLI and
a quick single study."""

import json

import numpy as np
import pytest

from taskmp_drake.arms import Arm, default_rest_posture, model_file
from taskmp_drake.demos import drake_residual_error, generate_demos, via_limits
from taskmp_drake.tasks import make_task, task_from_config, task_on_model
from taskmp_drake.ur5e_model import dh_fk, ur5e_limits


def _link(name, mass=1.0):
    return (f'  <link name="{name}"><inertial><mass value="{mass}"/>'
            '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>')


def _joint(name, parent, child, xyz, rpy, axis, lower=None, upper=None, kind="revolute"):
    lim = "" if lower is None else f'<limit lower="{lower}" upper="{upper}" effort="1" velocity="1"/>'
    return (f'  <joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>{lim}</joint>')


#: a 6-DoF test arm (no world link: the root is welded by Arm.from_file); joint 2's limits
#: exclude 0, so its rest posture is not 0
JOINTS = [("j1", "0 0 0.2", "0 0 0", "0 0 1", -2.5, 2.5),
          ("j2", "0 0 0.1", "1.5707963267948966 0 0", "0 0 1", 0.2, 1.8),
          ("j3", "0.4 0 0", "0 0 0", "0 0 1", -2.0, 2.0),
          ("j4", "0.35 0 0", "0 0 0", "0 0 1", -2.0, 2.0),
          ("j5", "0 0.05 0.1", "-1.5707963267948966 0 0", "0 0 1", -2.5, 2.5),
          ("j6", "0 0 0.08", "1.5707963267948966 0 0", "0 0 1", -3.0, 3.0)]


def write_urdf(path, joints=JOINTS, extra="", tool=True):
    links = ["base"] + [f"l{i}" for i in range(1, len(joints) + 1)]
    parts = ['<?xml version="1.0"?>', '<robot name="test_arm">', _link("base", 2.0)]
    for (name, xyz, rpy, axis, lo, hi), parent, child in zip(joints, links, links[1:]):
        parts += [_link(child), _joint(name, parent, child, xyz, rpy, axis, lo, hi)]
    if tool:
        parts += ['  <link name="tcp"/>', '  <joint name="tcp_joint" type="fixed">'
                  f'<parent link="{links[-1]}"/><child link="tcp"/>'
                  '<origin xyz="0 0 0.08" rpy="0 0 0"/></joint>']
    parts += [extra, "</robot>", ""]
    path.write_text("\n".join(parts))
    return path


@pytest.fixture(scope="module")
def urdf(tmp_path_factory):
    return write_urdf(tmp_path_factory.mktemp("robot") / "test_arm.urdf")


@pytest.fixture(scope="module")
def arm(urdf):
    return Arm.from_file(urdf, ee_frame="tcp")


def test_fk_and_jacobian_of_a_written_urdf_match_the_plant(arm, urdf):
    assert arm.n_joints == 6 and arm.model == str(urdf.resolve()) and len(arm.model_sha256) == 64
    np.testing.assert_allclose(arm.lower, [j[4] for j in JOINTS])
    np.testing.assert_allclose(arm.upper, [j[5] for j in JOINTS])
    rng = np.random.default_rng(1)
    Q = rng.uniform(arm.lower, arm.upper, size=(25, 6))
    p, R = arm.ee_pose(Q)
    J = arm.ee_jacobian(Q)
    for q, pi, Ri, Ji in zip(Q, p, R, J):
        pp, RR = arm.plant_ee_pose(q)
        np.testing.assert_allclose(pi, pp, atol=1e-12)
        np.testing.assert_allclose(Ri, RR, atol=1e-12)
        np.testing.assert_allclose(Ji, arm.plant_ee_jacobian(q), atol=1e-12)


def test_rest_posture_default_and_checks(arm):
    # 0 inside the limits -> 0; joint 2 in [0.2, 1.8] -> a quarter of the range in: 0.2 + 0.4
    np.testing.assert_allclose(arm.q_rest, [0, 0.6, 0, 0, 0, 0], atol=1e-15)
    np.testing.assert_array_equal(default_rest_posture([-1, -np.inf, -3], [1, np.inf, -1]),
                                  [0, 0, -1.5])
    np.testing.assert_array_equal(default_rest_posture([0.0], [2.0]), [0.5])
    assert Arm.from_model("iiwa14").q_rest.tolist() == [0.0] * 7
    with pytest.raises(ValueError, match="outside the joint limits"):
        Arm.from_file(arm.model, ee_frame="tcp", q_rest=[0, 0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="shape"):
        Arm.from_file(arm.model, ee_frame="tcp", q_rest=[0, 0.5])


def test_clear_errors_for_bad_files(tmp_path, urdf):
    with pytest.raises(FileNotFoundError, match="no model file"):
        Arm.from_file(tmp_path / "missing.urdf")
    bad_suffix = tmp_path / "arm.xml"
    bad_suffix.write_text("<robot/>")
    with pytest.raises(ValueError, match=r"\.urdf or \.sdf"):
        Arm.from_file(bad_suffix)
    with pytest.raises(ValueError, match="no frame 'tool0'.*tcp"):
        Arm.from_file(urdf, ee_frame="tool0")
    # a prismatic joint on the chain
    pris = list(JOINTS)
    write_urdf(tmp_path / "pris.urdf", pris)
    text = (tmp_path / "pris.urdf").read_text().replace('name="j3" type="revolute"',
                                                        'name="j3" type="prismatic"')
    (tmp_path / "pris.urdf").write_text(text)
    with pytest.raises(ValueError, match="'j3' is a PrismaticJoint.*serial chain of revolute"):
        Arm.from_file(tmp_path / "pris.urdf", ee_frame="tcp")
    # a branch: a second revolute joint off the chain to tcp
    branch = _link("side") + "\n" + _joint("side_joint", "l2", "side", "0 0 0.1", "0 0 0",
                                           "0 0 1", -1, 1)
    with pytest.raises(ValueError, match="serial chain.*side_joint"):
        Arm.from_file(write_urdf(tmp_path / "branch.urdf", extra=branch), ee_frame="tcp")
    # a joint without limits: a URDF 'continuous' joint, or a revolute one without <limit>
    unlimited = list(JOINTS)
    unlimited[3] = JOINTS[3][:4] + (None, None)
    write_urdf(tmp_path / "nolimit.urdf", unlimited)
    text = (tmp_path / "nolimit.urdf").read_text()
    (tmp_path / "cont.urdf").write_text(text.replace('name="j4" type="revolute"',
                                                     'name="j4" type="continuous"'))
    for name in ("nolimit.urdf", "cont.urdf"):
        with pytest.raises(ValueError, match=r"\['j4'\] have no finite position limits"):
            Arm.from_file(tmp_path / name, ee_frame="tcp")
    # a file Drake cannot parse
    (tmp_path / "broken.urdf").write_text("<robot name='x'><link name='a'>")
    with pytest.raises(ValueError, match="Drake cannot parse"):
        Arm.from_file(tmp_path / "broken.urdf")


def test_tasks_on_a_file_derive_ranges_from_the_workspace(arm, urdf):
    pose = task_on_model("pose", str(urdf), "tcp")
    assert pose.name == "spatial-pose" and pose.n_links == 6
    # the box is centred on the pose of a posture inside the limits; its orientation is nominal
    lo, hi = pose.bounds()
    assert np.all(hi > lo) and np.allclose((lo + hi)[3:], 0.0)
    centre = (lo + hi)[:3] / 2
    base, d_min, d_max = pose.reach_bounds
    assert d_min <= np.linalg.norm(centre - base) <= d_max
    # the sub-tasks share the pose's box and nominal orientation
    position = make_task("spatial-position", model=str(urdf), ee_frame="tcp")
    assert position.ranges == {k: pose.ranges[k] for k in ("x", "y", "z")}
    np.testing.assert_array_equal(position.nominal_rotation, pose.nominal_rotation)
    cfg = pose.config()
    assert cfg["model"] == str(urdf.resolve()) and cfg["ee_frame"] == "tcp"
    assert cfg["q_rest"] == arm.q_rest.tolist() and cfg["model_sha256"] == arm.model_sha256
    again = task_from_config(json.loads(json.dumps(cfg)))
    assert again.config() == cfg
    # the rest posture moves the via limits: the whole motion q_rest + s (q_v - q_rest) is inside
    vl = via_limits(make_task("spatial-pose", model=str(urdf), ee_frame="tcp", via_time=0.3))
    assert np.all(vl[0] >= arm.lower) and np.all(vl[1] <= arm.upper)
    with pytest.raises(ValueError, match="spatial task"):
        task_on_model("task2", str(urdf), "tcp")
    with pytest.raises(ValueError, match="workspace"):
        make_task("spatial-position", model=str(urdf), ee_frame="tcp",
                  ranges={"x": (5.0, 5.1), "y": (0, 0), "z": (0, 0)})


@pytest.mark.parametrize("kind", ["pose", "position"])
def test_demonstrations_on_a_written_urdf(tmp_path, urdf, arm, kind):
    task = task_on_model(kind, str(urdf), "tcp")
    ds = generate_demos(task, 30, 2, n_basis=8, n_times=101, cache_dir=tmp_path, progress=False)
    # rest -> via -> rest, inside the limits along the whole motion, meeting the task
    np.testing.assert_allclose(ds.Q[:, 0], np.broadcast_to(arm.q_rest, (30, 6)), atol=1e-15)
    np.testing.assert_allclose(ds.Q[:, -1], np.broadcast_to(arm.q_rest, (30, 6)), atol=1e-12)
    assert np.all((ds.Q >= arm.lower) & (ds.Q <= arm.upper))
    assert np.abs(task.residual(ds.q_v, ds.X)).max() < 1e-9
    assert drake_residual_error(task, ds.q_v, ds.X).max() < 1e-9
    assert ds.metadata["warm_start"]["drake_check_failed"] == 0
    np.testing.assert_allclose(ds.costs, 192.0 * np.sum((ds.q_v - arm.q_rest) ** 2, 1))
    # cached under the model's configuration, and rebuilt from it
    assert ds.task.config() == task.config()
    again = generate_demos(task, 30, 2, n_basis=8, n_times=101, cache_dir=tmp_path, progress=False)
    np.testing.assert_array_equal(again.q_v, ds.q_v)


def test_rest_posture_is_the_min_effort_reference(tmp_path, urdf, arm):
    """The demo minimises |q_v - q_rest|: no other solved posture of the same target (from the
    set's other starts) is nearer to q_rest than the chosen one, and the chosen one is nearer
    to q_rest than to 0 for a joint whose rest is far from 0."""
    from taskmp_drake.demos import solve_postures

    task = task_on_model("pose", str(urdf), "tcp")
    X = task.sample(8, random_state=4)
    out = solve_postures(task, X, seed=0, polish="none")
    zero = solve_postures(task, X, seed=0, polish="none", q_ref=np.zeros(6))
    both = out["solved"] & zero["solved"]
    assert both.sum() >= 6
    d_rest = np.linalg.norm(out["q_v"] - arm.q_rest, axis=1)
    d_rest_of_zero = np.linalg.norm(zero["q_v"] - arm.q_rest, axis=1)
    assert np.all(d_rest[both] <= d_rest_of_zero[both] + 1e-9)


def test_shipped_ur5e_matches_its_dh_table_and_the_plant():
    arm = Arm.from_model("ur5e")
    assert model_file("ur5e").suffix == ".urdf" and arm.ee_frame_name == "tool0"
    lower, upper = ur5e_limits()
    np.testing.assert_array_equal(arm.lower, lower)
    np.testing.assert_array_equal(arm.upper, upper)
    assert lower[2] > 0  # the elbow's limits exclude 0: a non-zero rest posture
    np.testing.assert_allclose(arm.q_rest, [0, 0, 0.925, 0, 0, 0], atol=1e-15)
    rng = np.random.default_rng(3)
    Q = rng.uniform(lower, upper, size=(25, 6))
    p, R = arm.ee_pose(Q)
    for q, pi, Ri in zip(Q, p, R):
        T = dh_fk(q)
        np.testing.assert_allclose(pi, T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(Ri, T[:3, :3], atol=1e-12)
        pp, RR = arm.plant_ee_pose(q)
        np.testing.assert_allclose(pi, pp, atol=1e-12)
        np.testing.assert_allclose(Ri, RR, atol=1e-12)
    # at q = 0 the arm is stretched along -x: x = a2 + a3, y = -(d4 + d6), z = d1 - d5
    np.testing.assert_allclose(arm.ee_pose(np.zeros(6))[0], [-0.8172, -0.2329, 0.0628], atol=1e-12)
    # from_file on the shipped file is the same arm
    again = Arm.from_file(model_file("ur5e"), ee_frame="tool0")
    np.testing.assert_allclose(again.ee_pose(Q)[0], p, atol=1e-15)


@pytest.mark.parametrize("kind", ["pose", "orientation"])
def test_ur5e_demonstrations_within_limits_and_checked_by_drake(tmp_path, kind):
    task = task_on_model(kind, "ur5e")
    ds = generate_demos(task, 25, 1, n_basis=8, n_times=101, cache_dir=tmp_path, progress=False)
    lower, upper = task.joint_limits
    assert np.all((ds.Q >= lower) & (ds.Q <= upper))
    np.testing.assert_allclose(ds.Q[:, 0], np.broadcast_to(task.q_rest, (25, 6)), atol=1e-15)
    assert np.abs(task.residual(ds.q_v, ds.X)).max() < 1e-9
    assert drake_residual_error(task, ds.q_v, ds.X).max() < 1e-9
    assert ds.metadata["failures"]["n_replaced"] == 0


def test_cli_demos_with_a_model_file(tmp_path, urdf, capsys):
    from taskmp_drake.cli import main

    code = main(["demos", "--model", str(urdf), "--ee-frame", "tcp", "--task", "pose", "--n", "12",
                 "--n-jobs", "1", "--quiet", "--cache-dir", str(tmp_path / "c"),
                 "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "spatial-pose (6 links), n = 12" in out and "rest posture [0.0, 0.6" in out
    assert (tmp_path / "o" / "demos_pose_n12_seed0.npz").is_file()
    assert main(["demos", "--model", str(tmp_path / "nope.urdf"), "--task", "pose",
                 "--n", "3"]) == 2
    assert "no model file" in capsys.readouterr().err
    assert main(["demos", "--model", str(urdf), "--task", "task2", "--n", "3"]) == 2


def _tiny_single(model, ee_frame, **kw):
    from taskmp_drake import study as S

    return S.make_config("single", trials=1, n_train=30, n_validation=12, n_test=12,
                         components=[1, 2], reg_covar=0.03, knn_neighbors=3,
                         methods=["gating", "knn"], selection_components=[2],
                         tasks=["spatial-pose"], model=model, ee_frame=ee_frame, **kw)


def test_study_config_carries_the_model_and_keeps_default_keys(urdf):
    from taskmp_drake import study as S
    from taskmp_drake.sweep import Cell

    default = S.make_config("single", quick=True)
    assert "model" not in default.to_json() and "arm" not in default.demo_options()
    cfg = _tiny_single(str(urdf), "tcp")
    spec = cfg.demo_options()["arm"]
    assert spec["model"] == str(urdf.resolve()) and spec["ee_frame"] == "tcp"
    assert len(spec["model_sha256"]) == 64
    other = _tiny_single("ur5e", None)
    p1 = cfg.cell_params("spatial-pose", 0, 2, ("train",))
    p2 = other.cell_params("spatial-pose", 0, 2, ("train",))
    p0 = _tiny_single(None, None).cell_params("spatial-pose", 0, 2, ("train",))
    assert len({Cell(p).key for p in (p0, p1, p2)}) == 3
    assert "arm" not in p0["demos"]
    with pytest.raises(S.ConfigError, match="model"):
        _tiny_single("/no/such/arm.urdf", None)
    with pytest.raises(S.ConfigError, match="spatial"):
        S.make_config("single", quick=True, tasks=["task2"], model="ur5e")
    with pytest.raises(S.ConfigError, match="ee_frame"):
        S.make_config("single", quick=True, ee_frame="tool0")


@pytest.mark.parametrize("which", ["ur5e", pytest.param("written", marks=pytest.mark.slow)])
def test_quick_single_study_on_a_model(tmp_path, urdf, which):
    from taskmp_drake import study as S

    cfg = _tiny_single("ur5e", None) if which == "ur5e" else _tiny_single(str(urdf), "tcp")
    res = S.run_study(cfg, out=tmp_path / "out", n_jobs=1, progress=False,
                      cache_dir=tmp_path / "cache")
    rows = list(__import__("csv").DictReader(open(res["run_dir"] / "results.csv")))
    assert rows and {r["task"] for r in rows} == {"spatial-pose"}
    test_mse = [float(r["mse"]) for r in rows if r["split"] == "test"]
    assert test_mse and np.all(np.isfinite(test_mse))
    saved = json.loads((res["run_dir"] / "config.json").read_text())
    assert saved["model"] == cfg.model


def test_an_sdformat_file_reads_as_the_shipped_model():
    sdf = Arm.from_file(model_file("iiwa14"))
    ref = Arm.from_model("iiwa14")
    Q = np.random.default_rng(0).uniform(ref.lower, ref.upper, size=(10, 7))
    np.testing.assert_array_equal(sdf.ee_pose(Q)[0], ref.ee_pose(Q)[0])
    assert sdf.model == str(model_file("iiwa14").resolve()) and ref.model == "iiwa14"
