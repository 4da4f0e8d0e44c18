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
