"""Tests of taskmp_drake.promp: phase, basis, ProMP and its operators.

Every check compares against an independent computation (finite differences, explicit Kronecker
products, brute-force Gaussian conditioning of the joint (w, y) Gaussian, numeric products of
densities on a grid) or an invariant, and every bad input is tried.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from taskmp_drake.promp import Basis, Marginal, Phase, ProMP, blend, coactivate

SETTINGS = settings(max_examples=25, deadline=None)
KINDS = ["gaussian", "vonmises"]


# ---------------------------------------------------------------------------- phase
def test_phase_maps_time_to_unit_interval():
    phase = Phase(speed=2.0)
    t = np.linspace(0.0, 0.5, 11)
    np.testing.assert_allclose(phase.z(t), 2.0 * t)
    np.testing.assert_allclose(phase.z_dot(t), 2.0)
    assert phase.duration == 0.5


@pytest.mark.parametrize("t", [[-0.1, 0.2], [0.0, 0.51], [np.nan], [[0.1, 0.2]], []])
def test_phase_rejects_bad_times(t):
    with pytest.raises(ValueError):
        Phase(speed=2.0).z(t)


@pytest.mark.parametrize("speed", [0.0, -1.0, np.inf, np.nan])
def test_phase_rejects_bad_speed(speed):
    with pytest.raises(ValueError):
        Phase(speed)


def test_phase_rejects_non_number():
    with pytest.raises(TypeError):
        Phase("fast")


# ---------------------------------------------------------------------------- basis
@pytest.mark.parametrize("kind", KINDS)
def test_features_match_formula_and_are_normalised(kind):
    basis = Basis(6, kind=kind, width=0.02)
    t = np.linspace(0, 1, 37)
    phi = basis.features(t)
    c = basis.centres
    if kind == "gaussian":
        b = np.exp(-((t[:, None] - c[None]) ** 2) / (2 * 0.02))
    else:
        b = np.exp(np.cos(2 * np.pi * (t[:, None] - c[None])) / 0.02)
    np.testing.assert_allclose(phi, b / b.sum(1, keepdims=True), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(phi.sum(1), 1.0)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("speed", [1.0, 2.5])
def test_features_dot_matches_finite_differences(kind, speed):
    basis = Basis(7, kind=kind, phase=Phase(speed))
    h = 1e-6
    t = np.linspace(2 * h, 1 / speed - 2 * h, 23)
    fd = (basis.features(t + h) - basis.features(t - h)) / (2 * h)
    np.testing.assert_allclose(basis.features_dot(t), fd, rtol=1e-6, atol=1e-6 * speed)
    np.testing.assert_allclose(basis.features_dot(t).sum(1), 0.0, atol=1e-10)


def test_vonmises_is_periodic():
    basis = Basis(5, kind="vonmises")
    np.testing.assert_allclose(basis.features([0.0]), basis.features([1.0]), atol=1e-14)
    np.testing.assert_allclose(basis.features_dot([0.0]), basis.features_dot([1.0]), atol=1e-12)


def test_narrow_width_does_not_underflow():
    phi = Basis(4, width=1e-5).features(np.linspace(0, 1, 50))
    assert np.all(np.isfinite(phi))
    np.testing.assert_allclose(phi.sum(1), 1.0)


def test_time_array_not_mutated():
    t = np.linspace(0, 1, 9)
    t0 = t.copy()
    basis = Basis(4)
    basis.features(t)
    basis.features_dot(t)
    basis.weights(t, np.ones((9, 2)))
    np.testing.assert_array_equal(t, t0)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("derivative", [0, 1])
def test_block_features_is_kronecker_and_matches_trajectories(kind, derivative):
    rng = np.random.default_rng(0)
    basis = Basis(5, kind=kind)
    t = np.linspace(0, 1, 13)
    D = 3
    phi = basis.features(t) if derivative == 0 else basis.features_dot(t)
    psi = basis.block_features(t, D, derivative)
    assert psi.shape == (13, D, D * 5)
    for k in range(len(t)):
        np.testing.assert_array_equal(psi[k], np.kron(np.eye(D), phi[k]))
    W = rng.standard_normal((4, D * 5))
    Y = basis.trajectories(t, W, D, derivative)
    np.testing.assert_allclose(Y, np.einsum("tdk,nk->ntd", psi, W), atol=1e-12)
    np.testing.assert_allclose(basis.trajectories(t, W[0], D, derivative), Y[0])


@pytest.mark.parametrize("kind", KINDS)
def test_weights_recover_trajectory_in_span(kind):
    rng = np.random.default_rng(1)
    basis = Basis(8, kind=kind)
    t = np.linspace(0, 1, 60)
    W = rng.standard_normal((5, 3 * 8))
    Y = basis.trajectories(t, W, 3)
    np.testing.assert_allclose(basis.weights(t, Y, ridge=0.0), W, atol=1e-8)
    np.testing.assert_allclose(basis.weights(t, Y[2], ridge=0.0), W[2], atol=1e-8)
    # the default tiny ridge barely moves them
    np.testing.assert_allclose(basis.weights(t, Y), W, atol=1e-6)


def test_weights_equal_lstsq_per_dof_with_ridge():
    rng = np.random.default_rng(2)
    basis = Basis(6)
    t = np.sort(rng.uniform(0, 1, 40))
    Y = rng.standard_normal((3, 40, 2))
    lam = 0.3
    phi = basis.features(t)
    A = np.vstack([phi, np.sqrt(lam) * np.eye(6)])  # ridge as an augmented least-squares problem
    W = basis.weights(t, Y, ridge=lam)
    for n in range(3):
        for d in range(2):
            ref = np.linalg.lstsq(A, np.concatenate([Y[n, :, d], np.zeros(6)]), rcond=None)[0]
            np.testing.assert_allclose(W[n, d * 6:(d + 1) * 6], ref, atol=1e-10)


@SETTINGS
@given(
    n_basis=st.integers(1, 9),
    n_dofs=st.integers(1, 4),
    n_demos=st.integers(1, 5),
    kind=st.sampled_from(KINDS),
    seed=st.integers(0, 2**31 - 1),
)
def test_property_weights_roundtrip(n_basis, n_dofs, n_demos, kind, seed):
    rng = np.random.default_rng(seed)
    basis = Basis(n_basis, kind=kind)
    t = np.linspace(0, 1, 3 * n_basis + 5)
    W = rng.standard_normal((n_demos, n_dofs * n_basis))
    Y = basis.trajectories(t, W, n_dofs)
    assert Y.shape == (n_demos, len(t), n_dofs)
    np.testing.assert_allclose(basis.weights(t, Y, ridge=0.0), W, atol=1e-7)
    psi = basis.block_features(t, n_dofs)
    np.testing.assert_allclose(np.einsum("tdk,nk->ntd", psi, W), Y, atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, exc",
    [
        ({"n_basis": 0}, ValueError),
        ({"n_basis": -3}, ValueError),
        ({"n_basis": 2.5}, TypeError),
        ({"n_basis": 4, "width": 0.0}, ValueError),
        ({"n_basis": 4, "width": -1.0}, ValueError),
        ({"n_basis": 4, "width": np.nan}, ValueError),
        ({"n_basis": 4, "kind": "sigmoid"}, ValueError),
        ({"n_basis": 4, "phase": 1.0}, TypeError),
    ],
)
def test_basis_rejects_bad_arguments(kwargs, exc):
    with pytest.raises(exc):
        Basis(**kwargs)


def test_basis_methods_reject_bad_input():
    basis = Basis(4)
    t = np.linspace(0, 1, 10)
    with pytest.raises(ValueError, match="phase range"):
        basis.features([0.5, 1.2])
    with pytest.raises(ValueError, match="T = len"):
        basis.weights(t, np.ones((9, 2)))
    with pytest.raises(ValueError, match="NaN"):
        basis.weights(t, np.full((10, 2), np.nan))
    with pytest.raises(ValueError, match="dimension"):
        basis.weights(t, np.ones(10))
    with pytest.raises(ValueError, match="ridge"):
        basis.weights(t, np.ones((10, 2)), ridge=-1.0)
    with pytest.raises(ValueError, match="singular"):
        basis.weights(t[:2], np.ones((2, 1)), ridge=0.0)
    with pytest.raises(ValueError, match="columns"):
        basis.trajectories(t, np.ones(7), 2)
    with pytest.raises(ValueError, match="inf"):
        basis.trajectories(t, np.full(8, np.inf), 2)
    with pytest.raises(ValueError, match="derivative"):
        basis.trajectories(t, np.ones(8), 2, derivative=2)
    with pytest.raises(ValueError, match="n_dofs"):
        basis.block_features(t, 0)


# ---------------------------------------------------------------------------- ProMP helpers
def random_promp(rng, n_basis=5, n_dofs=2, kind="gaussian", obs=0.0, speed=1.0):
    """A ProMP with a random mean and a random well-conditioned covariance."""
    K = n_basis * n_dofs
    A = rng.standard_normal((K, K))
    cov = A @ A.T / K + 0.05 * np.eye(K)
    return ProMP(Basis(n_basis, kind=kind, phase=Phase(speed)), n_dofs, rng.standard_normal(K), cov, obs)


def explicit_rows(basis, t, n_dofs, derivs, dofs):
    """Observation matrix built independently with np.kron: shape (len(t)*m, D*B)."""
    rows = []
    for k in range(len(t)):
        for der in derivs:
            f = basis.features(t) if der == 0 else basis.features_dot(t)
            psi = np.kron(np.eye(n_dofs), f[k][None, :])  # (D, D*B)
            rows.append(psi[list(dofs)])
    return np.vstack(rows)


def brute_force_condition(mu, S, H, y, R):
    """Condition the explicit joint Gaussian of (w, y = H w + e), e ~ N(0, R), on y."""
    n = len(mu)
    joint_mean = np.concatenate([mu, H @ mu])
    joint_cov = np.block([[S, S @ H.T], [H @ S, H @ S @ H.T + R]])
    if np.all(np.linalg.eigvalsh(R) > 1e-8):
        # precision route: the joint is non-singular; p(w | y) from the joint precision
        P = np.linalg.inv(joint_cov)
        Pww, Pwy = P[:n, :n], P[:n, n:]
        cov = np.linalg.inv(Pww)
        mean = mu - cov @ Pwy @ (y - joint_mean[n:])
    else:
        # covariance route (the joint is singular when R = 0): Schur complement of the y block
        Cwy, Cyy = joint_cov[:n, n:], joint_cov[n:, n:]
        G = Cwy @ np.linalg.inv(Cyy)
        mean = mu + G @ (y - joint_mean[n:])
        cov = S - G @ Cwy.T
    return mean, cov


# ---------------------------------------------------------------------------- ProMP basics
def test_fit_is_ml_mean_and_covariance_plus_regulariser():
    rng = np.random.default_rng(3)
    basis = Basis(6)
    t = np.linspace(0, 1, 30)
    Y = rng.standard_normal((7, 30, 2))
    promp = ProMP.fit(basis, t, Y, ridge=1e-3, reg_covar=1e-4)
    W = basis.weights(t, Y, ridge=1e-3)
    np.testing.assert_allclose(promp.mean, W.mean(0), atol=1e-12)
    np.testing.assert_allclose(promp.cov, np.cov(W.T, bias=True) + 1e-4 * np.eye(12), atol=1e-12)
    resid = Y - basis.trajectories(t, W, 2)
    np.testing.assert_allclose(np.diag(promp.obs_cov)[:2], (resid**2).mean(axis=(0, 1)))
    np.testing.assert_array_equal(promp.obs_cov[2:], 0.0)
    assert promp.mean.flags.writeable is False and promp.cov.flags.writeable is False


def test_fit_in_span_has_zero_residual_noise():
    rng = np.random.default_rng(4)
    basis = Basis(5)
    t = np.linspace(0, 1, 40)
    Y = basis.trajectories(t, rng.standard_normal((4, 10)), 2)
    assert np.max(ProMP.fit(basis, t, Y).obs_cov) < 1e-18


@pytest.mark.parametrize("derivative", [0, 1, (0, 1), (1, 0)])
def test_marginal_matches_explicit_kronecker(derivative):
    rng = np.random.default_rng(5)
    D = 3
    obs = rng.standard_normal((2 * D, 2 * D))
    obs = obs @ obs.T * 0.01
    promp = random_promp(rng, n_basis=4, n_dofs=D, obs=obs)
    t = np.linspace(0, 1, 7)
    derivs = (derivative,) if isinstance(derivative, int) else derivative
    mean, cov = promp.marginal(t, derivative)
    rows = np.concatenate([k * D + np.arange(D) for k in derivs])
    for k in range(len(t)):
        H = explicit_rows(promp.basis, t[k:k + 1], D, derivs, range(D))
        np.testing.assert_allclose(mean[k], H @ promp.mean, atol=1e-12)
        np.testing.assert_allclose(cov[k], H @ promp.cov @ H.T + obs[np.ix_(rows, rows)], atol=1e-12)


def test_marginal_dof_subset_is_sub_block():
    rng = np.random.default_rng(6)
    promp = random_promp(rng, n_dofs=3)
    t = np.linspace(0, 1, 5)
    full = promp.marginal(t, (0, 1))
    sub = promp.marginal(t, (0, 1), dofs=[2, 0])
    idx = [2, 0, 5, 3]
    np.testing.assert_allclose(sub.mean, full.mean[:, idx])
    np.testing.assert_allclose(sub.cov, full.cov[:, idx][:, :, idx])
    np.testing.assert_allclose(sub.std, np.sqrt(np.diagonal(sub.cov, axis1=1, axis2=2)))


def test_sample_is_seeded_and_has_the_marginal_statistics():
    rng = np.random.default_rng(7)
    promp = random_promp(rng, n_basis=4, n_dofs=2)
    t = np.linspace(0, 1, 6)
    a = promp.sample(t, 20000, random_state=0)
    np.testing.assert_array_equal(a, promp.sample(t, 20000, random_state=0))
    assert a.shape == (20000, 6, 2)
    mean, cov = promp.marginal(t)
    np.testing.assert_allclose(a.mean(0), mean, atol=0.05)
    emp = np.einsum("ntd,nte->tde", a - a.mean(0), a - a.mean(0)) / len(a)
    np.testing.assert_allclose(emp, cov, atol=0.05 * np.max(np.abs(cov)))
    v = promp.sample(t, 3, random_state=1, derivative=1)
    W = promp.sample_weights(3, random_state=1)
    np.testing.assert_allclose(v, promp.basis.trajectories(t, W, 2, derivative=1))


# ---------------------------------------------------------------------------- conditioning
CONDITION_CASES = [
    # (times, dofs, derivative, cov)
    ([0.3], None, 0, 0.0),
    ([0.3], None, 0, 0.01),
    ([0.5], [1], 1, 0.0),  # velocity of one DoF
    ([0.2, 0.7], [0, 2], 0, 0.0),  # two via-points, DoF subset
    ([0.2, 0.7, 1.0], [1], (0, 1), 0.02),  # position and velocity at three times
    ([0.0, 0.45], None, (0, 1), "matrix"),  # shared (m, m) covariance
    ([0.1, 0.9], [0, 1], 0, "stack"),  # per-via (K, m, m) covariance
]


@pytest.mark.parametrize("times, dofs, derivative, cov", CONDITION_CASES)
def test_condition_equals_brute_force_joint_gaussian(times, dofs, derivative, cov):
    rng = np.random.default_rng(8)
    D = 3
    promp = random_promp(rng, n_basis=6, n_dofs=D, obs=0.3)
    derivs = (derivative,) if isinstance(derivative, int) else derivative
    obs_dofs = list(range(D)) if dofs is None else dofs
    K, m = len(times), len(obs_dofs) * len(derivs)
    y = rng.standard_normal((K, m))
    if cov == "matrix":
        A = rng.standard_normal((m, m))
        cov = A @ A.T * 0.01
        R = np.kron(np.eye(K), cov)
    elif cov == "stack":
        A = rng.standard_normal((K, m, m))
        cov = np.einsum("kij,klj->kil", A, A) * 0.01 + 1e-3 * np.eye(m)
        R = np.zeros((K * m, K * m))
        for k in range(K):
            R[k * m:(k + 1) * m, k * m:(k + 1) * m] = cov[k]
    else:
        R = cov * np.eye(K * m)
    post = promp.condition(times, y, dofs=dofs, derivative=derivative, cov=cov)
    H = explicit_rows(promp.basis, np.array(times), D, derivs, obs_dofs)
    mean, covw = brute_force_condition(promp.mean, promp.cov, H, y.ravel(), R)
    np.testing.assert_allclose(post.mean, mean, atol=1e-8)
    np.testing.assert_allclose(post.cov, covw, atol=1e-8)
    # the inputs are untouched and the noise model is carried over
    assert post is not promp
    np.testing.assert_array_equal(post.obs_cov, promp.obs_cov)


def test_exact_via_point_is_hit_in_position_and_velocity():
    rng = np.random.default_rng(9)
    promp = random_promp(rng, n_basis=8, n_dofs=2)
    mean0 = promp.mean.copy()
    t_v = np.array([0.35])
    q_v, v_v = np.array([0.4, -1.2]), np.array([2.0, 0.5])
    post = promp.condition(t_v, np.concatenate([q_v, v_v]), derivative=(0, 1))
    np.testing.assert_allclose(post.basis.trajectories(t_v, post.mean, 2)[0], q_v, atol=1e-10)
    np.testing.assert_allclose(
        post.basis.trajectories(t_v, post.mean, 2, derivative=1)[0], v_v, atol=1e-9
    )
    m = post.marginal(t_v, (0, 1))  # obs_cov is zero here, so the via-point is certain
    np.testing.assert_allclose(m.cov[0], 0.0, atol=1e-9)
    np.testing.assert_array_equal(promp.mean, mean0)
    # posterior covariance never exceeds the prior (Loewner order)
    assert np.linalg.eigvalsh(promp.cov - post.cov)[0] > -1e-10


def test_velocity_only_conditioning_leaves_position_free():
    rng = np.random.default_rng(10)
    promp = random_promp(rng, n_basis=7, n_dofs=1)
    t_v = 0.6
    post = promp.condition(t_v, 3.0, derivative=1)
    np.testing.assert_allclose(post.marginal([t_v], 1).mean, [[3.0]], atol=1e-10)
    assert post.marginal([t_v], 0).cov[0, 0, 0] > 1e-3  # position at t_v still uncertain


def test_sequential_conditioning_equals_joint():
    rng = np.random.default_rng(11)
    promp = random_promp(rng, n_basis=6, n_dofs=2)
    y = rng.standard_normal((2, 2))
    joint = promp.condition([0.2, 0.8], y, cov=0.05)
    seq = promp.condition(0.2, y[0], cov=0.05).condition(0.8, y[1], cov=0.05)
    np.testing.assert_allclose(joint.mean, seq.mean, atol=1e-10)
    np.testing.assert_allclose(joint.cov, seq.cov, atol=1e-10)


def test_condition_accepts_lists():
    rng = np.random.default_rng(12)
    promp = random_promp(rng, n_dofs=1)
    a = promp.condition([0.2, 0.6], [1.0, -1.0], cov=0.1)  # m = 1: y given as (K,)
    b = promp.condition(np.array([0.2, 0.6]), np.array([[1.0], [-1.0]]), cov=0.1)
    np.testing.assert_allclose(a.mean, b.mean)


def test_condition_phase_speed_respected():
    rng = np.random.default_rng(13)
    promp = random_promp(rng, n_basis=5, n_dofs=1, speed=2.0)  # times in [0, 0.5]
    post = promp.condition(0.5, 1.0)
    np.testing.assert_allclose(post.marginal([0.5]).mean, [[1.0]], atol=1e-10)
    with pytest.raises(ValueError, match="phase range"):
        promp.condition(0.75, 1.0)


# ---------------------------------------------------------------------------- product / blend
def grid_moments(log_density, axes):
    """Mean and covariance of a density known up to a constant on a regular grid."""
    mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(axes))
    logp = log_density(mesh)
    p = np.exp(logp - logp.max())
    p /= p.sum()
    mean = p @ mesh
    c = mesh - mean
    return mean, (c * p[:, None]).T @ c


def log_gauss(x, mean, cov):
    d = x - mean
    return -0.5 * np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d) - 0.5 * np.log(np.linalg.det(cov))


@pytest.mark.parametrize("n_dofs, alphas", [(1, (1.0, 1.0)), (2, (1.0, 1.0)), (1, (0.3, 1.7)), (2, (0.6, 0.4))])
def test_product_equals_normalised_pointwise_product_on_grid(n_dofs, alphas):
    rng = np.random.default_rng(14)
    p1 = random_promp(rng, n_basis=4, n_dofs=n_dofs, obs=0.05)
    p2 = random_promp(rng, n_basis=4, n_dofs=n_dofs, obs=0.05)
    t = [0.4]
    m1, m2 = p1.marginal(t), p2.marginal(t)

    def logp(x):
        return alphas[0] * log_gauss(x, m1.mean[0], m1.cov[0]) + alphas[1] * log_gauss(x, m2.mean[0], m2.cov[0])

    centre = 0.5 * (m1.mean[0] + m2.mean[0])
    half = 8 * np.sqrt(max(np.max(np.diag(m1.cov[0])), np.max(np.diag(m2.cov[0]))))
    n = 4001 if n_dofs == 1 else 401
    axes = [np.linspace(c - half, c + half, n) for c in centre]
    g_mean, g_cov = grid_moments(logp, axes)
    if alphas == (1.0, 1.0):
        res = coactivate([p1, p2], t)
    else:
        res = blend([p1, p2], t, alphas)
    np.testing.assert_allclose(res.mean[0], g_mean, atol=1e-6)
    np.testing.assert_allclose(res.cov[0], g_cov, atol=1e-6)


def test_blend_one_zero_reproduces_first_primitive():
    rng = np.random.default_rng(15)
    p1 = random_promp(rng, n_basis=5, n_dofs=2)
    p2 = random_promp(rng, n_basis=5, n_dofs=2)
    t = np.linspace(0, 1, 9)
    res = blend([p1, p2], t, (1.0, 0.0), derivative=(0, 1))
    ref = p1.marginal(t, (0, 1))
    np.testing.assert_allclose(res.mean, ref.mean, atol=1e-10)
    np.testing.assert_allclose(res.cov, ref.cov, atol=1e-10)
    # an absent primitive may even have a singular covariance: it is never factorised
    singular = Marginal(np.zeros((9, 4)), np.zeros((9, 4, 4)))
    res2 = blend([p1, singular], t, (1.0, 0.0), derivative=(0, 1))
    np.testing.assert_allclose(res2.cov, ref.cov, atol=1e-10)


def test_blend_time_varying_matches_closed_form_per_time():
    rng = np.random.default_rng(16)
    p1 = random_promp(rng, n_basis=5, n_dofs=2, obs=0.01)
    p2 = random_promp(rng, n_basis=6, n_dofs=2, obs=0.01)  # different bases are fine
    t = np.linspace(0, 1, 11)
    alpha = np.stack([1 - t, t], axis=1)  # (T, 2): hand over from p1 to p2
    res = blend([p1, p2], t, alpha)
    m1, m2 = p1.marginal(t), p2.marginal(t)
    for k in range(len(t)):
        terms = [(a, m.mean[k], m.cov[k]) for a, m in zip(alpha[k], (m1, m2)) if a > 0]
        prec = sum(np.linalg.inv(c / a) for a, _, c in terms)
        cov = np.linalg.inv(prec)
        mean = cov @ sum(np.linalg.inv(c / a) @ mu for a, mu, c in terms)
        np.testing.assert_allclose(res.cov[k], cov, atol=1e-10)
        np.testing.assert_allclose(res.mean[k], mean, atol=1e-10)
    np.testing.assert_allclose(res.mean[0], m1.mean[0], atol=1e-10)
    np.testing.assert_allclose(res.mean[-1], m2.mean[-1], atol=1e-10)


def test_coactivate_three_accepts_marginals_and_promps_alike():
    rng = np.random.default_rng(17)
    ps = [random_promp(rng, n_dofs=2, obs=0.02) for _ in range(3)]
    t = np.linspace(0, 1, 4)
    a = coactivate(ps, t, derivative=(0, 1))
    b = coactivate([ps[0], ps[1].marginal(t, (0, 1)), ps[2]], t, derivative=(0, 1))
    np.testing.assert_allclose(a.mean, b.mean)
    np.testing.assert_allclose(a.cov, b.cov)


# ---------------------------------------------------------------------------- properties
@SETTINGS
@given(
    n_basis=st.integers(2, 8),
    n_dofs=st.integers(1, 3),
    n_demos=st.integers(1, 6),
    kind=st.sampled_from(KINDS),
    t_v=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_property_fit_marginal_condition_product(n_basis, n_dofs, n_demos, kind, t_v, seed):
    rng = np.random.default_rng(seed)
    basis = Basis(n_basis, kind=kind)
    t = np.linspace(0, 1, 2 * n_basis + 3)
    Y = rng.standard_normal((n_demos, len(t), n_dofs))
    promp = ProMP.fit(basis, t, Y, reg_covar=1e-2)
    mean, cov = promp.marginal(t, (0, 1))
    assert mean.shape == (len(t), 2 * n_dofs) and cov.shape == (len(t), 2 * n_dofs, 2 * n_dofs)
    np.testing.assert_allclose(cov, cov.transpose(0, 2, 1))
    assert np.min(np.linalg.eigvalsh(cov)) > -1e-10
    # exact via-point on all DoFs: the conditioned mean passes through it
    y = rng.standard_normal(n_dofs)
    post = promp.condition(t_v, y)
    np.testing.assert_allclose(basis.trajectories([t_v], post.mean, n_dofs)[0], y, atol=1e-7)
    assert np.linalg.eigvalsh(promp.cov - post.cov)[0] > -1e-9
    # product of a primitive with itself: same mean, half the covariance
    sq = coactivate([promp, promp], t)
    m = promp.marginal(t)
    np.testing.assert_allclose(sq.mean, m.mean, atol=1e-8)
    np.testing.assert_allclose(sq.cov, m.cov / 2, atol=1e-8 * max(1.0, np.max(np.abs(m.cov))))


# ---------------------------------------------------------------------------- bad input
def test_promp_constructor_rejects_bad_input():
    basis = Basis(3)
    good = np.eye(6)
    with pytest.raises(TypeError, match="Basis"):
        ProMP("basis", 2, np.zeros(6), good)
    with pytest.raises(ValueError, match="shape"):
        ProMP(basis, 2, np.zeros(5), good)
    with pytest.raises(ValueError, match="shape"):
        ProMP(basis, 2, np.zeros(6), np.eye(5))
    with pytest.raises(ValueError, match="NaN"):
        ProMP(basis, 2, np.full(6, np.nan), good)
    asym = good.copy()
    asym[0, 1] = 0.5
    with pytest.raises(ValueError, match="symmetric"):
        ProMP(basis, 2, np.zeros(6), asym)
    with pytest.raises(ValueError, match="semi-definite"):
        ProMP(basis, 2, np.zeros(6), -good)
    with pytest.raises(ValueError, match="obs_cov"):
        ProMP(basis, 2, np.zeros(6), good, obs_cov=np.eye(3))
    with pytest.raises(ValueError, match="obs_cov"):
        ProMP(basis, 2, np.zeros(6), good, obs_cov=-1.0)
    with pytest.raises(ValueError, match="n_dofs"):
        ProMP(basis, 0, np.zeros(0), np.eye(0))


def test_fit_rejects_bad_input():
    basis = Basis(3)
    t = np.linspace(0, 1, 10)
    with pytest.raises(TypeError):
        ProMP.fit(None, t, np.zeros((2, 10, 1)))
    with pytest.raises(ValueError, match="reg_covar"):
        ProMP.fit(basis, t, np.zeros((2, 10, 1)), reg_covar=-1.0)
    with pytest.raises(ValueError):
        ProMP.fit(basis, t, np.zeros((2, 11, 1)))
    with pytest.raises(ValueError, match="NaN"):
        ProMP.fit(basis, t, np.full((2, 10, 1), np.inf))


def test_operators_reject_bad_input():
    rng = np.random.default_rng(18)
    promp = random_promp(rng, n_basis=4, n_dofs=2)
    with pytest.raises(ValueError, match="unknown DoF"):
        promp.condition(0.5, [1.0], dofs=[2])
    with pytest.raises(ValueError, match="unknown DoF"):
        promp.condition(0.5, [1.0], dofs=[-1])
    with pytest.raises(TypeError, match="integers"):
        promp.condition(0.5, [1.0], dofs=[0.5])
    with pytest.raises(ValueError, match="distinct"):
        promp.condition(0.5, [1.0, 1.0], dofs=[0, 0], cov=0.1)
    with pytest.raises(ValueError, match="phase range"):
        promp.condition(1.5, [1.0, 1.0])
    with pytest.raises(ValueError, match="shape"):
        promp.condition([0.2, 0.4], [1.0, 1.0])  # needs (2, 2)
    with pytest.raises(ValueError, match="NaN"):
        promp.condition(0.2, [np.nan, 1.0])
    with pytest.raises(ValueError, match="cov"):
        promp.condition(0.2, [1.0, 1.0], cov=-0.1)
    with pytest.raises(ValueError, match="cov"):
        promp.condition(0.2, [1.0, 1.0], cov=np.eye(3))
    with pytest.raises(ValueError, match="derivative"):
        promp.condition(0.2, [1.0, 1.0], derivative=2)
    with pytest.raises(ValueError, match="derivative"):
        promp.marginal([0.2], derivative=(0, 0))
    with pytest.raises(ValueError, match="n_samples"):
        promp.sample([0.2], 0)
    # singular update: the same exact via-point twice, and an exactly known DoF
    with pytest.raises(ValueError, match="singular"):
        promp.condition([0.3, 0.3], np.ones((2, 2)))
    pinned = promp.condition(0.3, [1.0, 2.0])
    with pytest.raises(ValueError, match="singular"):
        pinned.condition(0.3, [1.0], dofs=[0])
    with pytest.raises(ValueError, match="singular"):
        ProMP(Basis(3), 1, np.zeros(3), np.zeros((3, 3))).condition(0.5, 1.0)


def test_blend_rejects_bad_input():
    rng = np.random.default_rng(19)
    p1, p2 = random_promp(rng, n_dofs=2), random_promp(rng, n_dofs=2)
    p3 = random_promp(rng, n_dofs=3)
    t = np.linspace(0, 1, 5)
    with pytest.raises(ValueError, match="zero"):
        blend([p1, p2], t, np.zeros(2))
    alpha = np.ones((5, 2))
    alpha[3] = 0.0
    with pytest.raises(ValueError, match="every activation is zero"):
        blend([p1, p2], t, alpha)
    with pytest.raises(ValueError, match=">= 0"):
        blend([p1, p2], t, [1.0, -0.5])
    with pytest.raises(ValueError, match="shape"):
        blend([p1, p2], t, np.ones((4, 2)))
    with pytest.raises(ValueError, match="NaN"):
        blend([p1, p2], t, [np.nan, 1.0])
    with pytest.raises(ValueError, match="same shape"):
        coactivate([p1, p3], t)
    with pytest.raises(ValueError, match="at least one"):
        coactivate([], t)
    with pytest.raises(TypeError):
        coactivate(p1, t)
    with pytest.raises(TypeError):
        coactivate([p1, "p2"], t)
    with pytest.raises(ValueError, match="phase range"):
        coactivate([p1, p2], [0.5, 2.0])
    with pytest.raises(ValueError, match="positive definite"):
        coactivate([p1, Marginal(np.zeros((5, 2)), np.zeros((5, 2, 2)))], t)
    with pytest.raises(ValueError, match="shape"):
        coactivate([Marginal(np.zeros((5, 2)), np.zeros((5, 2, 2))) for _ in range(2)], t[:3])


def test_basis_and_phase_equality_is_exact():
    assert Basis(6) == Basis(6) and hash(Basis(6)) == hash(Basis(6))
    assert Basis(6) != Basis(7)
    assert Basis(6, kind="vonmises") != Basis(6)
    a, b = Basis(6, width=0.010101), Basis(6, width=0.010102)
    assert repr(a) == repr(b) and a != b  # reprs agree to 4 digits, the bases do not
    assert Basis(6, phase=Phase(2.0)) != Basis(6)
    assert Phase(2.0) == Phase(2.0) and Phase(2.0) != Phase(1.0)
    assert Basis(6) != "Basis(6)"


def test_blend_of_marginals_validates_times():
    m = Marginal(np.zeros((2, 1)), np.ones((2, 1, 1)))
    with pytest.raises(ValueError, match="NaN"):
        blend([m, m], [0.0, np.nan], [1.0, 1.0])


# ---------------------------------------------------------------------------- bridges
def test_fit_one_time_grid_per_demo_matches_independent_regressions():
    """Per-demo grids (different lengths and spacings) against one Basis.weights call per demo."""
    rng = np.random.default_rng(41)
    basis = Basis(6)
    ts = [np.sort(rng.uniform(0, 1, n)) for n in (30, 45, 60, 38)]
    Ys = [np.column_stack([np.sin(3 * tn + k), np.cos(2 * tn - k)]) + 0.01 * rng.standard_normal((len(tn), 2))
          for k, tn in enumerate(ts)]
    promp = ProMP.fit(basis, ts, Ys, ridge=1e-6, reg_covar=1e-5)
    W = np.array([basis.weights(tn, yn, ridge=1e-6) for tn, yn in zip(ts, Ys)])
    np.testing.assert_allclose(promp.mean, W.mean(0), atol=1e-10)
    np.testing.assert_allclose(promp.cov, np.cov(W.T, bias=True) + 1e-5 * np.eye(12), atol=1e-10)
    resid = np.concatenate([yn - basis.trajectories(tn, w, 2) for tn, yn, w in zip(ts, Ys, W)])
    np.testing.assert_allclose(np.diag(promp.obs_cov)[:2], (resid**2).mean(axis=0), rtol=1e-8)
    # (N, T) grids with (N, T, D) demos, as movement_primitives' imitate(Ts, Ys)
    T2 = np.stack([np.linspace(0, 1, 40), np.linspace(0, 1, 40) ** 1.5])
    Y2 = np.stack([np.column_stack([np.sin(t), t]) for t in T2])
    a = ProMP.fit(basis, T2, Y2)
    b = ProMP.fit(basis, list(T2), list(Y2))
    np.testing.assert_allclose(a.mean, b.mean, atol=1e-12)
    W2 = np.array([basis.weights(t, y) for t, y in zip(T2, Y2)])
    np.testing.assert_allclose(a.mean, W2.mean(0), atol=1e-9)


def test_fit_per_demo_grids_rejects_bad_input():
    basis = Basis(4)
    t = np.linspace(0, 1, 20)
    with pytest.raises(ValueError, match="sequence of the same length"):
        ProMP.fit(basis, t, [np.zeros((20, 1))])
    with pytest.raises(ValueError, match=r"Y\[1\] must have shape"):
        ProMP.fit(basis, [t, t], [np.zeros((20, 1)), np.zeros((19, 1))])
    with pytest.raises(ValueError, match=r"\(N, T, D\)"):
        ProMP.fit(basis, np.stack([t, t]), np.zeros((2, 19, 1)))
    with pytest.raises(ValueError, match="phase range"):
        ProMP.fit(basis, [t, t + 2.0], [np.zeros((20, 1))] * 2)
    with pytest.raises(ValueError, match="singular"):
        ProMP.fit(basis, [t, t[:2]], [np.zeros((20, 1)), np.zeros((2, 1))], ridge=0.0)
    with pytest.raises(ValueError, match="NaN"):
        ProMP.fit(basis, [t], [np.full((20, 1), np.nan)])


def test_from_gaussian_infers_dofs_and_validates():
    rng = np.random.default_rng(43)
    basis = Basis(5)
    A = rng.standard_normal((15, 15))
    p = ProMP.from_gaussian(basis, np.arange(15.0), A @ A.T)
    assert p.n_dofs == 3 and p.n_weights == 15
    with pytest.raises(ValueError, match="multiple of the basis size"):
        ProMP.from_gaussian(basis, np.zeros(14), np.eye(14))
    with pytest.raises(ValueError, match="symmetric"):
        ProMP.from_gaussian(basis, np.zeros(15), A)
    with pytest.raises(ValueError, match="positive semi-definite"):
        ProMP.from_gaussian(basis, np.zeros(15), -np.eye(15))
    with pytest.raises(TypeError, match="Basis"):
        ProMP.from_gaussian("basis", np.zeros(15), np.eye(15))


def test_condition_result_is_exactly_symmetric_read_only_and_leaves_inputs_alone():
    rng = np.random.default_rng(47)
    promp = random_promp(rng, n_basis=6, n_dofs=3)
    y = rng.standard_normal((2, 3))
    via = 1e-4 * np.eye(3)
    y0, via0 = y.copy(), via.copy()
    post = promp.condition([0.3, 0.7], y, cov=via)
    assert np.array_equal(post.cov, post.cov.T)
    assert not post.cov.flags.writeable and not post.mean.flags.writeable
    np.testing.assert_array_equal(y, y0)
    np.testing.assert_array_equal(via, via0)
    assert via.flags.writeable and y.flags.writeable
    # the user's via-point covariance is still validated: asymmetric, indefinite
    with pytest.raises(ValueError, match="symmetric"):
        promp.condition(0.3, y[0], cov=via + np.triu(np.ones((3, 3)), 1))
    with pytest.raises(ValueError, match="positive semi-definite"):
        promp.condition(0.3, y[0], cov=-via)
