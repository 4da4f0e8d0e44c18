import numpy as np
import pytest

from taskmp_drake import PlanarArm
from taskmp_drake.arms import model_file, planar_arm_sdf


@pytest.fixture(scope="module", params=[1, 7, 20])
def arm(request):
    return PlanarArm(request.param)


def test_model_files_equal_generator():
    for n in (7, 20):
        assert model_file(n).read_text() == planar_arm_sdf(n)


def test_fast_fk_matches_plant(arm):
    rng = np.random.default_rng(1)
    Q = rng.uniform(-np.pi, np.pi, size=(25, arm.n_links))
    tips = arm.link_tips(Q)
    poses = arm.end_effector_pose(Q)
    for q, t, p in zip(Q, tips, poses):
        np.testing.assert_allclose(t, arm.plant_link_tips(q), atol=1e-9, rtol=0)
        ref = arm.plant_end_effector_pose(q)
        np.testing.assert_allclose(p[:2], ref[:2], atol=1e-9, rtol=0)
        # orientation is unwrapped in the fast path, wrapped by the plant
        assert abs(np.angle(np.exp(1j * (p[2] - ref[2])))) < 1e-9


def test_jacobians_match_plant_and_finite_differences(arm):
    rng = np.random.default_rng(2)
    q = rng.uniform(-np.pi, np.pi, size=arm.n_links)
    J = arm.tip_jacobians(q)
    for link in {0, arm.n_links // 2, arm.n_links - 1}:
        np.testing.assert_allclose(J[link], arm.plant_tip_jacobian(q, link), atol=1e-9, rtol=0)
    eps = 1e-6
    fd = np.stack(
        [(arm.link_tips(q + eps * e) - arm.link_tips(q - eps * e)) / (2 * eps) for e in np.eye(arm.n_links)],
        axis=-1,
    )
    np.testing.assert_allclose(J, fd, atol=1e-7)


def test_batch_shapes_and_known_configuration():
    arm = PlanarArm(3, link_length=2.0)
    assert arm.joint_positions(np.zeros((4, 5, 3))).shape == (4, 5, 4, 2)
    np.testing.assert_allclose(arm.end_effector_pose([0, 0, 0]), [6, 0, 0])
    np.testing.assert_allclose(arm.end_effector_pose([np.pi / 2, 0, 0]), [0, 6, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(arm.link_tips([np.pi / 2, -np.pi / 2, 0])[1], [2, 2], atol=1e-12)
    assert arm.reach == 6.0


@pytest.mark.parametrize(
    "bad, exc",
    [
        (np.zeros(6), ValueError),  # wrong number of joints
        (np.full(7, np.nan), ValueError),
        (np.array([np.inf] + [0.0] * 6), ValueError),
        ("abc", TypeError),
    ],
)
def test_bad_configurations(bad, exc):
    arm = PlanarArm(7)
    with pytest.raises(exc):
        arm.link_tips(bad)


def test_bad_construction():
    with pytest.raises(ValueError):
        PlanarArm(0)
    with pytest.raises(TypeError):
        PlanarArm(2.5)
    with pytest.raises(ValueError):
        PlanarArm(3, link_length=-1.0)
    with pytest.raises(ValueError):
        PlanarArm(3).plant_tip_jacobian(np.zeros(3), 3)


def test_selected_tip_kinematics_are_rows_of_the_full_ones(arm):
    from taskmp_drake.arms import planar_tip_kinematics

    rng = np.random.default_rng(3)
    Q = rng.uniform(-np.pi, np.pi, size=(4, 3, arm.n_links))
    full = arm.tip_jacobians(Q)
    tips = sorted({arm.n_links - 1, arm.n_links // 2, 0})
    P, J, angles = planar_tip_kinematics(Q, arm.link_length, tips)
    np.testing.assert_array_equal(J, full[..., tips, :, :])
    np.testing.assert_array_equal(arm.tip_jacobians(Q, tips=tips), J)
    np.testing.assert_allclose(P, arm.link_tips(Q)[..., tips, :], rtol=0, atol=1e-12)
    np.testing.assert_allclose(angles[..., -1], arm.end_effector_pose(Q)[..., 2], rtol=0, atol=1e-12)
    # against the plant, for the end-effector alone
    q = Q[0, 0]
    np.testing.assert_allclose(arm.tip_jacobians(q, tips=[arm.n_links - 1])[0],
                               arm.plant_tip_jacobian(q, arm.n_links - 1), atol=1e-9, rtol=0)
    with pytest.raises(ValueError, match="tips"):
        planar_tip_kinematics(Q, arm.link_length, [arm.n_links])
    with pytest.raises(ValueError, match="tips"):
        arm.tip_jacobians(q, tips=[-1])


# ---------------------------------------------------------------------- general arms, iiwa14
from taskmp_drake.arms import IIWA14_LIMITS_DEG, SHIPPED_MODELS, Arm, model_text  # noqa: E402


@pytest.fixture(scope="module")
def iiwa():
    return Arm.from_model("iiwa14")


def test_all_model_files_equal_generator():
    for name in SHIPPED_MODELS:
        assert model_file(name).read_text() == model_text(name)
    assert model_file(7) == model_file("planar_arm_7")
    with pytest.raises(ValueError, match="unknown arm model"):
        model_file("ur5")
    with pytest.raises(TypeError):
        model_file(1.5)


@pytest.mark.parametrize("which", ["iiwa14", "planar7"])
def test_general_fk_and_jacobian_match_plant(which, iiwa):
    arm = iiwa if which == "iiwa14" else PlanarArm(7)
    rng = np.random.default_rng(4)
    lo, hi = np.maximum(arm.lower, -np.pi), np.minimum(arm.upper, np.pi)
    Q = rng.uniform(lo, hi, size=(30, arm.n_joints))
    p, R = arm.ee_pose(Q)
    J = arm.ee_jacobian(Q)
    assert p.shape == (30, 3) and R.shape == (30, 3, 3) and J.shape == (30, 6, arm.n_joints)
    for q, pi, Ri, Ji in zip(Q, p, R, J):
        pp, RR = arm.plant_ee_pose(q)
        np.testing.assert_allclose(pi, pp, atol=1e-9, rtol=0)
        np.testing.assert_allclose(Ri, RR, atol=1e-9, rtol=0)
        np.testing.assert_allclose(Ji, arm.plant_ee_jacobian(q), atol=1e-9, rtol=0)
    # independent check of the Jacobian: finite differences of the pose
    q, eps = Q[0], 1e-6
    for j in range(arm.n_joints):
        e = np.eye(arm.n_joints)[j] * eps
        (p1, R1), (p0, R0) = arm.ee_pose(q + e), arm.ee_pose(q - e)
        np.testing.assert_allclose((p1 - p0) / (2 * eps), J[0, 3:, j], atol=1e-7)
        W = (R1 - R0) / (2 * eps) @ R[0].T  # skew(omega)
        np.testing.assert_allclose([W[2, 1], W[0, 2], W[1, 0]], J[0, :3, j], atol=1e-7)
    if which == "planar7":
        np.testing.assert_allclose(p[:, :2], arm.end_effector_pose(Q)[:, :2], atol=1e-12)


def test_iiwa_geometry_and_limits_from_plant(iiwa):
    np.testing.assert_allclose(iiwa.lower, -np.deg2rad(IIWA14_LIMITS_DEG))
    np.testing.assert_allclose(iiwa.upper, np.deg2rad(IIWA14_LIMITS_DEG))
    np.testing.assert_allclose(iiwa.plant.GetPositionUpperLimits(), iiwa.upper)
    p, R = iiwa.ee_pose(np.zeros(7))
    np.testing.assert_allclose(p, [0, 0, 0.36 + 0.42 + 0.40 + 0.126], atol=1e-12)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    # joint 2 (about y) by 90 deg lays the arm along +x: shoulder at 0.36, reach 0.946 beyond it
    p, _ = iiwa.ee_pose([0, np.pi / 2, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(p, [0.42 + 0.40 + 0.126, 0, 0.36], atol=1e-12)
    assert iiwa.within_limits(np.zeros(7)) and not iiwa.within_limits(np.r_[0, 2.2, 0, 0, 0, 0, 0])
    skel = iiwa.link_frame_origins(np.zeros((2, 7)))
    assert skel.shape == (2, 8, 3)
    # every inertia is valid and the masses are positive
    ctx = iiwa.plant.CreateDefaultContext()
    assert iiwa.plant.CalcTotalMass(ctx) > 0
    with pytest.raises(ValueError):
        iiwa.ee_pose(np.zeros(6))


def test_arm_bad_plants():
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant

    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(str(model_file("iiwa14")))
    with pytest.raises(ValueError, match="finalised"):
        Arm(plant)
    plant.Finalize()
    with pytest.raises(ValueError, match="no frame"):
        Arm(plant, ee_frame="tool0")
    with pytest.raises(TypeError):
        Arm(plant, ee_frame=3)
    # a free-floating body adds positions off the chain
    plant2 = MultibodyPlant(0.0)
    (inst,) = Parser(plant2).AddModels(str(model_file("iiwa14")))
    from pydrake.multibody.tree import SpatialInertia

    plant2.AddRigidBody("loose", inst, SpatialInertia.SolidSphereWithMass(1.0, 0.1))
    plant2.Finalize()
    with pytest.raises(ValueError, match="positions"):
        Arm(plant2)


# ---------------------------------------------------------------------- the arm model registry
def test_a_registered_arm_model_is_usable_by_name(tmp_path):
    """One registration makes a model (or a family of models) buildable and writable by name;
    an unknown name raises a ValueError naming the registered models."""
    from taskmp_drake.arms import ARM_MODELS, SPATIAL_MODELS, ArmModel, write_model_files

    def toy(n=2):
        return planar_arm_sdf(n).replace(f'name="planar_arm_{n}"', f'name="toy_{n}"')

    ARM_MODELS.register("toy_arm", ArmModel(toy, spatial={"ee_frame": "link_2"}))
    ARM_MODELS.register("toy_chain_<N>", ArmModel(toy))
    try:
        arm = Arm.from_model("toy_arm")  # parsed from the generator's text
        assert arm.n_joints == 2 and arm.ee_frame_name == "link_2"  # its spatial ee frame
        assert SPATIAL_MODELS["toy_arm"] == {"ee_frame": "link_2"}
        assert "toy_chain_<N>" not in SPATIAL_MODELS
        assert Arm.from_model("toy_chain_2").ee_frame_name == "ee"
        assert Arm.from_model("toy_chain_3").n_joints == 3
        assert model_text("toy_chain_4") == toy(4)
        (path,) = write_model_files(["toy_chain_5"], tmp_path)
        assert path == tmp_path / "toy_chain_5.sdf" and path.read_text() == toy(5)
        with pytest.raises(ValueError, match="arm model 'toy_arm' is registered already"):
            ARM_MODELS.register("toy_arm", ArmModel(toy))
        with pytest.raises(ValueError, match=r"unknown arm model 'toy'; expected one of .*iiwa14"
                                             r".*planar_arm_<N>.*toy_arm.*toy_chain_<N>"):
            model_file("toy")
        with pytest.raises(ValueError, match="names a family"):
            model_text("toy_chain_<N>")
    finally:
        for name in ("toy_arm", "toy_chain_<N>"):
            dict.pop(ARM_MODELS, name)
    assert list(SPATIAL_MODELS) == ["iiwa14", "ur5e"]
    with pytest.raises(ValueError, match="unknown arm model 'toy_arm'"):
        Arm.from_model("toy_arm")
