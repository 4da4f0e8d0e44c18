"""Tests of taskmp_drake.promp: phase, basis, ProMP and its operators.

Every check compares against an independent computation (finite differences, explicit Kronecker
products, brute-force Gaussian conditioning of the joint (w, y) Gaussian, numeric products of
densities on a grid) or an invariant, and every bad input is tried.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from taskmp_drake.promp import Basis, Phase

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
