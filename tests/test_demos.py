"""Tests of taskmp_drake.demos: the closed-form time profile, the fast min-norm solver (feasibility,
KKT, global optimality against many extra starts), determinism, mirror symmetry, the cache and
failure reporting."""

import json

import numpy as np
import pytest
from scipy.integrate import quad

import taskmp_drake.demos as demos_mod
from taskmp_drake.demos import (
    DemoSet,
    default_n_starts,
    gauss_newton,
    generate_demos,
    profile_cost,
    solve_min_norm,
    solve_postures,
    start_postures,
    time_profile,
)
from taskmp_drake.promp import Basis
from taskmp_drake.tasks import Task, Task1, Task2, make_task

VIA_TIMES = [0.5, 0.3, 0.77, 0.1]


# ---------------------------------------------------------------------- time profile
@pytest.mark.parametrize("tv", VIA_TIMES)
def test_profile_boundary_conditions_and_continuity(tv):
    t = np.array([0.0, tv, 1.0])
    np.testing.assert_allclose(time_profile(t, tv), [0, 1, 0], atol=1e-14)
    np.testing.assert_allclose(time_profile(np.array([0.0, 1.0]), tv, 1), [0, 0], atol=1e-12)
    e = 1e-9
    around = np.array([tv - e, tv + e])
    for k in (0, 1, 2):  # C^2 at the via time
        left, right = time_profile(around, tv, k)
        assert abs(left - right) < 1e-5 * max(1, abs(left))
    # the slope at t_v from the closed form
    assert np.isclose(time_profile(np.array([tv]), tv, 1)[0], 1.5 * (1 / tv - 1 / (1 - tv)))


@pytest.mark.parametrize("tv", VIA_TIMES)
def test_profile_derivatives_match_finite_differences(tv):
    t = np.linspace(0.01, 0.99, 37)
    t = t[np.abs(t - tv) > 1e-3]
    h = 1e-6
    for k in (1, 2):
        fd = (time_profile(t + h, tv, k - 1) - time_profile(t - h, tv, k - 1)) / (2 * h)
        np.testing.assert_allclose(time_profile(t, tv, k), fd, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("tv", VIA_TIMES)
def test_profile_cost_matches_numeric_integral(tv):
    f = lambda t: time_profile(np.array([t]), tv, 2)[0] ** 2  # noqa: E731
    value = quad(f, 0, tv)[0] + quad(f, tv, 1)[0]
    assert np.isclose(value, profile_cost(tv), rtol=1e-10)
    assert np.isclose(profile_cost(tv), 3 / (tv * (1 - tv)) ** 3)


def test_profile_cost_192_at_half():
    assert profile_cost(0.5) == pytest.approx(192.0)


@pytest.mark.parametrize("tv", [0.5, 0.3])
def test_profile_matches_direct_discretised_qp(tv):
    """min sum (second differences)^2 / h^3 with the end and via constraints, as one KKT solve."""
    K = 1000
    h = 1.0 / K
    grid = np.linspace(0, 1, K + 1)
    iv = int(round(tv * K))
    D = (np.eye(K + 1, k=0)[:-2] - 2 * np.eye(K + 1, k=1)[:-2] + np.eye(K + 1, k=2)[:-2]) / h**2
    Hq = 2 * h * D.T @ D
    A = np.zeros((5, K + 1))
    A[0, 0] = A[1, K] = 1.0
    A[2, [0, 1]] = [-1 / h, 1 / h]  # s'(0) = 0
    A[3, [K - 1, K]] = [-1 / h, 1 / h]  # s'(1) = 0
    A[4, iv] = 1.0
    b = np.array([0, 0, 0, 0, 1.0])
    kkt = np.block([[Hq, A.T], [A, np.zeros((5, 5))]])
    s = np.linalg.solve(kkt, np.concatenate([np.zeros(K + 1), b]))[: K + 1]
    cost = 0.5 * s @ Hq @ s
    assert np.isclose(cost, profile_cost(grid[iv]), rtol=2e-2)
    np.testing.assert_allclose(s, time_profile(grid, grid[iv]), atol=5e-3)


def test_profile_bad_input():
    for tv in (0.0, 1.0, 1.3, -0.1):
        with pytest.raises(ValueError, match="open interval"):
            profile_cost(tv)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        time_profile(np.array([1.2]), 0.5)
    with pytest.raises(ValueError, match="derivative"):
        time_profile(np.array([0.2]), 0.5, 3)


# ---------------------------------------------------------------------- fast solver
@pytest.fixture(scope="module")
def solved():
    out = {}
    for name, n in (("task2", 24), ("task1", 24)):
        task = make_task(name)
        X = task.sample(n, random_state=11)
        out[name] = (task, X, solve_postures(task, X, seed=0, polish="snopt"))
    return out


def _null_component(task, q, X, q_ref=None):
    """|q - q_ref - its projection onto the row space of J(q)| by an independent least-squares solve."""
    J = task.residual_jacobian(q, X)
    res = []
    for Ji, qi in zip(J, q if q_ref is None else q - q_ref):
        lam = np.linalg.lstsq(Ji.T, qi, rcond=None)[0]
        res.append(np.abs(qi - Ji.T @ lam).max())
    return np.array(res)


@pytest.mark.parametrize("name", ["task2", "task1"])
def test_solutions_feasible_and_kkt(solved, name):
    task, X, out = solved[name]
    assert out["solved"].all()
    assert np.abs(task.residual(out["q_v"], X)).max() < 1e-9
    assert _null_component(task, out["q_v"], X).max() < 1e-8  # q in the row space of J
    np.testing.assert_allclose(out["norms"], np.linalg.norm(out["q_v"], axis=1))


@pytest.mark.parametrize("name", ["task2", "task1"])
def test_many_extra_random_starts_never_lower(solved, name):
    """64 extra starts (other seed, wider scales) per demo never beat the stored norm."""
    task, X, out = solved[name]
    idx = np.arange(0, len(X), 3)  # a sample of 8 demos
    rng = np.random.default_rng(12345)
    S = rng.standard_normal((64, task.n_links)) * np.repeat([0.2, 0.5, 1.0, 2.0], 16)[:, None]
    res = solve_min_norm(task, np.repeat(X[idx], 64, 0), np.tile(S, (idx.size, 1)))
    norms = np.where(res["local_min"], np.linalg.norm(res["q"], axis=1), np.inf).reshape(-1, 64)
    assert np.all(norms.min(axis=1) >= out["norms"][idx] * (1 - 1e-6))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["task2", "task1"])
def test_many_extra_random_starts_never_lower_big(name):
    task = make_task(name)
    X = task.sample(150, random_state=21)
    out = solve_postures(task, X, seed=3, polish="verify")
    rng = np.random.default_rng(999)
    S = rng.standard_normal((128, task.n_links)) * np.repeat([0.2, 0.5, 1.0, 2.0], 32)[:, None]
    best = np.full(len(X), np.inf)
    for i in range(0, len(X), 25):
        sub = X[i : i + 25]
        res = solve_min_norm(task, np.repeat(sub, 128, 0), np.tile(S, (len(sub), 1)))
        n = np.where(res["local_min"], np.linalg.norm(res["q"], axis=1), np.inf)
        best[i : i + 25] = n.reshape(-1, 128).min(axis=1)
    assert np.all(best >= out["norms"] * (1 - 1e-6)), np.flatnonzero(best < out["norms"] * (1 - 1e-6))


def test_newton_agrees_with_snopt(solved):
    """The Drake polish (SNOPT from the Newton point) never found a lower norm."""
    for name in ("task2", "task1"):
        task, X, out = solved[name]
        pol = demos_mod._polish(task, X[:6], out["q_v"][:6])
        assert pol["feasible"].all()
        np.testing.assert_allclose(np.linalg.norm(pol["q"], axis=1), out["norms"][:6], rtol=1e-9)


# ---------------------------------------------------------------------- Drake check and certificate
@pytest.mark.parametrize("name", ["task2", "task1", "task1-y11", "task1-yee", "task3", "task3-y14",
                                  "spatial-pose", "spatial-position", "spatial-orientation"])
def test_drake_residual_agrees_with_numpy_residual(name):
    """At random postures (far from any solution) the residual rebuilt from the plant and the row
    names equals the numpy residual to round-off: two independent implementations of every
    task's constraint (kinematics and targets)."""
    task = make_task(name)
    X = task.sample(40, random_state=1)
    Q = np.random.default_rng(2).normal(scale=0.6, size=(40, task.n_links))
    err = demos_mod.drake_residual_error(task, Q, X)
    want = np.abs(task.residual(Q, X)).max(axis=1)
    assert want.min() > 1e-3
    # (relative 1e-9: random iiwa postures reach rotation angles near pi, where the log is steep)
    np.testing.assert_allclose(err, want, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name", ["task2", "task1", "spatial-pose"])
def test_drake_check_sees_a_moved_target_and_bad_postures(name):
    task = make_task(name)
    X = task.sample(6, random_state=3)
    out = solve_postures(task, X, seed=0, polish="none")
    err = demos_mod.drake_residual_error(task, out["q_v"], X)
    assert err.max() < 1e-11
    shift = np.zeros(task.dim)
    shift[0] = 3e-9  # a target moved by 3x DRAKE_TOL along its first coordinate
    moved = demos_mod.drake_residual_error(task, out["q_v"], X + shift)
    np.testing.assert_allclose(moved, 3e-9, rtol=1e-2)
    Q = out["q_v"].copy()
    Q[2, 1] = np.nan
    assert demos_mod.drake_residual_error(task, Q, X)[2] == np.inf
    with pytest.raises(ValueError, match="Q must have shape"):
        demos_mod.drake_residual_error(task, Q[:, :3], X)
    with pytest.raises(ValueError, match="X must have shape"):
        demos_mod.drake_residual_error(task, Q, X[:3])


@pytest.mark.parametrize("polish", ["certify", "snopt", "verify"])
def test_drake_check_catches_wrong_numpy_kinematics(polish):
    """Injected fault: the solver's numpy kinematics use links 1e-7 m longer than the plant's.
    Every posture meets the (wrong) numpy constraint and has its certificate, yet none passes
    the plant check, so every demo is reported unsolved; without the Drake stage all pass."""
    task = Task2()
    task.arm  # the plant is built with the true link length
    task.link_length = 1.0 + 1e-7
    X = task.sample(5, random_state=0)
    base = solve_postures(task, X, seed=0, polish="none")
    assert base["solved"].all()
    out = solve_postures(task, X, seed=0, polish=polish)
    assert not out["solved"].any()
    assert out["start_stats"]["drake_check_failed"] == 5


class _OffsetTask2(Task2):
    """Injected fault in the task definition: the numpy constraint asks for phi + 0.01."""

    def _evaluate(self, q, X, jacobian):
        r, J = super()._evaluate(q, X, jacobian)
        return r - np.array([0.0, 0.0, 0.01]), J


def test_drake_check_catches_a_wrong_numpy_constraint():
    """The numpy residual is met exactly (to 1e-11) with every certificate, but its orientation
    target is off by 0.01 rad: the residual rebuilt from the plant and the row names sees it."""
    task = _OffsetTask2()
    X = task.sample(4, random_state=1)
    base = solve_postures(task, X, seed=0, polish="none")
    assert base["solved"].all()
    np.testing.assert_allclose(demos_mod.drake_residual_error(task, base["q_v"], X), 0.01, rtol=1e-6)
    out = solve_postures(task, X, seed=0)
    assert not out["solved"].any() and out["start_stats"]["drake_check_failed"] == 4


def test_drake_check_refuses_rows_it_cannot_rebuild():
    from taskmp_drake.tasks import PlantRow

    class Renamed(Task2):
        constraint_names = ("x_ee - x", "y_ee - y", "psi_ee - phi")

        def plant_constraints(self):
            return (PlantRow("x", "ee", 0), PlantRow("y", "ee", 1), PlantRow("psi", "ee", 2))

    task = Renamed()
    with pytest.raises(TypeError, match="psi_ee - phi"):
        demos_mod.drake_residual_error(task, np.zeros((1, 7)), task.sample(1, 0))

    class NamesOnly(Task2):  # no declaration of its own: the rows are read from the names
        constraint_names = ("x_ee - x", "y_ee - y", "psi_ee - phi")
        plant_constraints = Task.plant_constraints

    with pytest.raises(TypeError, match="psi_ee - phi"):
        demos_mod.drake_residual_error(NamesOnly(), np.zeros((1, 7)), task.sample(1, 0))


def test_every_task_declares_the_plant_rows_its_names_describe():
    """Each family's own declaration of its constraint (what the plant check rebuilds) says what
    its row names say, and a wrong declaration is caught by the plant check."""
    from taskmp_drake.tasks import TASKS, PlantRow, Task3, rows_from_names

    for name, cls in TASKS.items():
        if isinstance(cls, type) and issubclass(cls, Task):
            task = make_task(name)
            assert task.plant_constraints() == rows_from_names(task), name
    task = Task3()
    rows = task.plant_constraints()
    assert rows[0] == PlantRow("x", 7, "x_c") and rows[-1] == PlantRow("y", "ee", 2)

    class Swapped(Task2):  # declares y where the residual has x: the plant sees the mismatch
        def plant_constraints(self):
            return (PlantRow("y", "ee", 0), PlantRow("x", "ee", 1), PlantRow("phi", "ee", 2))

    task = Swapped()
    X = task.sample(3, random_state=0)
    q = solve_postures(task, X, seed=0, polish="none")["q_v"]
    assert np.all(demos_mod.drake_residual_error(task, q, X) > 1e-3)
    assert np.all(demos_mod.drake_residual_error(Task2(), q, X) <= demos_mod.DRAKE_TOL)


def test_certify_skips_snopt_only_where_certified(monkeypatch):
    """Default: the plant check of every demo and no SNOPT on certified Task2 demos; with an
    impossible certificate threshold SNOPT re-solves every demo, and it returns the same postures
    (the certified points are strict local minima)."""
    task = Task2()
    X = task.sample(12, random_state=6)
    calls = {"snopt": 0, "check": 0}
    real_polish, real_check = demos_mod._polish, demos_mod.drake_residual_error

    def polish_spy(task, X, Q, **kw):
        calls["snopt"] += len(X)
        return real_polish(task, X, Q, **kw)

    def check_spy(task, Q, X):
        calls["check"] += len(X)
        return real_check(task, Q, X)

    monkeypatch.setattr(demos_mod.postures, "_polish", polish_spy)
    monkeypatch.setattr(demos_mod.postures, "drake_residual_error", check_spy)
    out = solve_postures(task, X, seed=0)
    assert out["solved"].all() and out["start_stats"]["snopt_polished"] == 0
    assert calls == {"snopt": 0, "check": 12}
    monkeypatch.setattr(demos_mod.solver, "CERT_MIN_EIG", 1e6)
    forced = solve_postures(task, X, seed=0)
    assert forced["start_stats"]["snopt_polished"] == 12 and calls == {"snopt": 12, "check": 24}
    assert forced["solved"].all()
    np.testing.assert_allclose(forced["q_v"], out["q_v"], atol=1e-9)
    snopt = solve_postures(task, X, seed=0, polish="snopt")
    assert snopt["start_stats"]["snopt_polished"] == 12
    np.testing.assert_allclose(snopt["q_v"], out["q_v"], atol=1e-9)


def test_certify_polishes_postures_near_joint_limits(monkeypatch):
    """On the iiwa a certified posture within LIMIT_MARGIN of a via limit goes to SNOPT (with the
    bounds); a margin wider than every limit sends every demo there, with the same result."""
    task = make_task("spatial-pose")
    X = task.sample(6, random_state=2)
    out = solve_postures(task, X, seed=0)
    assert out["solved"].all()
    monkeypatch.setattr(demos_mod.postures, "LIMIT_MARGIN", 10.0)
    near = solve_postures(task, X, seed=0)
    assert near["start_stats"]["snopt_polished"] == 6 and near["solved"].all()
    np.testing.assert_allclose(near["q_v"], out["q_v"], atol=1e-9)


def test_second_order_flags_match_independent_check(monkeypatch):
    """Every converged row flagged a local minimum has a positive semi-definite reduced Hessian,
    and every certified row one with its eigenvalues above CERT_MIN_EIG, computed here
    independently (SVD null space, Hessian of the Lagrangian by finite differences)."""
    task = make_task("task1-yee")
    X = task.sample(3, random_state=0)
    S = np.random.default_rng(0).normal(size=(8, task.n_links)) * 2.0
    res = solve_min_norm(task, np.repeat(X, 8, 0), np.tile(S, (3, 1)))
    assert res["converged"].sum() >= 12
    eps = 1e-6
    E = np.eye(task.n_links)
    eigs = []
    for q, x, flag, cert, conv in zip(res["q"], np.repeat(X, 8, 0), res["local_min"],
                                      res["certified"], res["converged"]):
        if not conv:
            continue
        J = task.residual_jacobian(q, x)
        lam = np.linalg.lstsq(J.T, -q, rcond=None)[0]
        grad = lambda qq: qq + task.residual_jacobian(qq, x).T @ lam  # noqa: E731
        H = np.stack([(grad(q + eps * e) - grad(q - eps * e)) / (2 * eps) for e in E], axis=1)
        Z = np.linalg.svd(J)[2][task.n_constraints :].T
        eig = np.linalg.eigvalsh(Z.T @ (H + H.T) / 2 @ Z).min()
        assert (eig > -1e-6) == flag
        assert (eig > demos_mod.solver.CERT_MIN_EIG) == cert
        eigs.append((eig, q, x))
    # the certificate's threshold: just above a point's smallest eigenvalue it fails, just below
    # it holds (the point is already converged, so one iteration only re-tests it)
    eig, q, x = min(eigs, key=lambda e: e[0] if e[0] > 0 else np.inf)
    for factor, want in ((1.001, False), (0.999, True)):
        monkeypatch.setattr(demos_mod.solver, "CERT_MIN_EIG", factor * eig)
        again = solve_min_norm(task, x[None], q[None], max_iter=1)
        assert again["converged"][0] and again["certified"][0] == want
    monkeypatch.undo()
    # a feasible but non-stationary posture is not converged
    q0 = res["q"][res["converged"]][0]
    x0 = np.repeat(X, 8, 0)[res["converged"]][0]
    one = solve_min_norm(task, x0[None], q0[None], max_iter=1)
    assert one["converged"][0]
    assert not solve_min_norm(task, x0[None], (q0 + 0.3)[None], max_iter=1)["converged"][0]


def test_batched_cholesky_and_modified_newton_step_match_eigendecomposition():
    """The Cholesky test flags exactly the non-positive-definite matrices (eigvalsh), its factors
    match numpy's, and the step equals V diag(1/max(|w|, floor)) V^T g from numpy's eigh."""
    rng = np.random.default_rng(3)
    B = rng.standard_normal((300, 9, 9))
    A = B @ np.swapaxes(B, 1, 2) / 9 + rng.uniform(-1.5, 0.5, (300, 1, 1)) * np.eye(9)
    L, ok = demos_mod._batched_cholesky(A)
    np.testing.assert_array_equal(ok, np.linalg.eigvalsh(A)[:, 0] > 0)
    assert 20 < ok.sum() < 280  # both kinds present
    np.testing.assert_allclose(L[ok], np.linalg.cholesky(A[ok]), atol=1e-10)
    g = rng.standard_normal((300, 9))
    w, V = np.linalg.eigh(A)
    want = np.einsum("kij,kj->ki", V, np.einsum("kji,kj->ki", V, g) / np.maximum(np.abs(w), 0.05))
    np.testing.assert_allclose(demos_mod._modified_newton_solve(A, g, 0.05), want, rtol=1e-8, atol=1e-8)
    assert demos_mod._modified_newton_solve(A[:, :0, :0], g[:, :0], 0.05).shape == (300, 0)


def test_positive_definite_flags_match_eigenvalues_and_the_column_loop():
    """The LAPACK test of the solver flags exactly the matrices whose smallest eigenvalue is
    positive (eigvalsh), as the column-loop Cholesky does, per matrix of a mixed stack; NaN
    matrices are not positive definite; empty stacks and 0 x 0 matrices are handled."""
    rng = np.random.default_rng(5)
    B = rng.standard_normal((400, 16, 16))
    A = B @ np.swapaxes(B, 1, 2) / 16 + rng.uniform(-1.0, 0.3, (400, 1, 1)) * np.eye(16)
    A[7, 3, 3] = np.nan
    ok = demos_mod._positive_definite(A)
    want = np.linalg.eigvalsh(np.nan_to_num(A))[:, 0] > 0
    want[7] = False
    np.testing.assert_array_equal(ok, want)
    np.testing.assert_array_equal(ok, demos_mod._batched_cholesky(A)[1])
    assert 40 < ok.sum() < 360  # both kinds present
    assert demos_mod._positive_definite(A[:0]).shape == (0,)
    assert demos_mod._positive_definite(np.zeros((3, 0, 0))).all()


@pytest.mark.parametrize("name", ["task2", "task1", "spatial-pose"])
def test_gauss_newton_ends_near_kkt_points_that_newton_certifies(name):
    """Gauss-Newton's end points nearly meet the task and the stationarity q - q_ref = J^T mu
    (checked by an independent least-squares solve); the Newton-KKT solve from them converges in
    a few iterations to local minima with r = 0 to 1e-11."""
    task = make_task(name)
    X = task.sample(6, random_state=4)
    q_ref = np.random.default_rng(1).normal(scale=0.2, size=(6 * 4, task.n_links))
    XX = np.repeat(X, 4, 0)
    Q0 = np.tile(start_postures(task.n_links, 4, 0), (6, 1)) + q_ref
    Q = gauss_newton(task, XX, Q0, q_ref=q_ref, max_iter=200, tol=1e-12)
    assert np.abs(task.residual(Q, XX)).max() < 1e-8
    assert _null_component(task, Q, XX, q_ref).max() < 1e-6
    res = solve_min_norm(task, XX, Q, q_ref=q_ref)
    assert res["local_min"].mean() > 0.9 and res["residual"].max() < 1e-11
    assert res["iterations"].max() <= 5
    np.testing.assert_allclose(res["q"], Q, atol=1e-6)


def test_default_starts_follow_the_redundancy():
    assert default_n_starts(make_task("task2")) == 8  # n - m = 4
    assert default_n_starts(make_task("task1")) == 16  # 20 - 4
    assert default_n_starts(make_task("task1-yee")) == 18  # 20 - 2
    assert default_n_starts(make_task("spatial-pose")) == 8  # 6 (7 - 6), joint limits
    assert default_n_starts(make_task("spatial-position")) == 24  # 6 (7 - 3)
    assert generate_demos("task2", 2, 0, use_cache=False, progress=False, polish="none").metadata[
        "config"]["solver"]["n_starts"] == 8


def test_start_postures_mirrored_and_seeded():
    S = start_postures(7, 8, 4)
    assert S.shape == (8, 7)
    np.testing.assert_array_equal(S[1::2], -S[0::2])
    np.testing.assert_array_equal(S, start_postures(7, 8, 4))
    assert not np.array_equal(S, start_postures(7, 8, 5))
    assert start_postures(7, 5, 4).shape == (5, 7)


def test_mirror_targets_equal_cost_at_xc8():
    task = Task1()
    X = np.array([[4.0, 0.0], [-4.0, 0.0], [1.5, -3.0], [-1.5, 3.0], [3.0, 3.5], [-3.0, -3.5]])
    out = solve_postures(task, X, seed=0, polish="verify")
    assert out["solved"].all()
    np.testing.assert_allclose(out["norms"][0::2], out["norms"][1::2], rtol=1e-9)
    # and the postures are mirror images (q -> -q), not just equal norms
    np.testing.assert_allclose(out["q_v"][0::2], -out["q_v"][1::2], atol=1e-7)


def test_warm_start_passes_only_lower_norms_and_count_them():
    task = Task1()
    X = task.sample(30, random_state=8)
    # one start, so that the random starts alone leave demos above the best minimum
    no_pass = solve_postures(task, X, seed=0, n_starts=1, n_neighbours=0, polish="none")
    full = solve_postures(task, X, seed=0, n_starts=1, polish="none")
    assert no_pass["passes"] == [] and not no_pass["improved"].any()
    assert np.all(full["norms"] <= no_pass["norms"] * (1 + 1e-12))
    lower = full["norms"] < no_pass["norms"] * (1 - 1e-9)
    assert lower.any()  # on Task1 random starts alone leave some demos above the best minimum
    np.testing.assert_array_equal(lower, full["improved"])
    assert sum(full["passes"]) >= lower.sum()  # a demo may improve in several passes
    assert full["passes"][-1] == 0  # stops when nothing changes
    # unimproved demos are bit-identical to the random-start result
    np.testing.assert_array_equal(full["q_v"][~lower], no_pass["q_v"][~lower])


def test_deterministic_and_independent_of_order():
    task = Task1()
    X = task.sample(10, random_state=5)
    a = solve_postures(task, X, seed=2, polish="none")
    b = solve_postures(task, X, seed=2, polish="none")
    np.testing.assert_array_equal(a["q_v"], b["q_v"])
    perm = np.random.default_rng(0).permutation(10)
    c = solve_postures(task, X[perm], seed=2, polish="none")
    np.testing.assert_allclose(c["q_v"], a["q_v"][perm], atol=1e-9)
    # the same x in a different set gets the same demo
    d = solve_postures(task, X[:5], seed=2, polish="none")
    np.testing.assert_allclose(d["q_v"], a["q_v"][:5], atol=1e-9)


def test_n_jobs_two_equals_one():
    task = Task2()
    X = task.sample(10, random_state=3)
    kw = dict(seed=1, polish="snopt", chunk_rows=32)  # several chunks
    a = solve_postures(task, X, n_jobs=1, **kw)
    b = solve_postures(task, X, n_jobs=2, **kw)
    np.testing.assert_array_equal(a["q_v"], b["q_v"])
    np.testing.assert_array_equal(a["solved"], b["solved"])


def test_unreachable_target_named():
    task = Task1()
    X = np.array([[0.0, 0.0], [7.9, 0.0], [1.0, 1.0]])
    with pytest.raises(ValueError, match=r"1 of 3 .*#1: \[7\.9, 0\.0\]"):
        solve_postures(task, X)


# ---------------------------------------------------------------------- datasets and cache
def _small(task="task2", **kw):
    kw.setdefault("progress", False)
    kw.setdefault("polish", "verify")
    return generate_demos(task, 6, 4, n_basis=6, n_times=40, **kw)


def test_demoset_contents(tmp_path):
    ds = _small(cache_dir=tmp_path)
    task = ds.task
    assert isinstance(task, Task2) and len(ds) == 6
    assert ds.X.shape == (6, 3) and ds.q_v.shape == (6, 7) and ds.Q.shape == (6, 40, 7)
    assert ds.W.shape == (6, 42) and ds.times.shape == (40,)
    np.testing.assert_array_equal(ds.X, task.sample(6, 4))  # no replacements needed
    np.testing.assert_allclose(task.achieved(ds.q_v), ds.X, atol=1e-9)
    np.testing.assert_allclose(ds.Q, time_profile(ds.times, 0.5)[None, :, None] * ds.q_v[:, None])
    np.testing.assert_allclose(ds.W, Basis(6).weights(ds.times, ds.Q, ridge=1e-10, via_times=[0.5],
                                                      via_values=ds.q_v[:, None]))
    np.testing.assert_allclose(ds.costs, 192 * np.sum(ds.q_v**2, 1))
    # cost = the numeric integral of |q''|^2 along the stored trajectory profile
    f = lambda t: time_profile(np.array([t]), 0.5, 2)[0] ** 2  # noqa: E731
    np.testing.assert_allclose(ds.costs, (quad(f, 0, 0.5)[0] + quad(f, 0.5, 1)[0]) * np.sum(ds.q_v**2, 1))
    m = ds.metadata
    assert m["seed"] == 4 and m["failures"]["n_replaced"] == 0 and m["arm"]["n_links"] == 7
    assert m["basis"]["n_basis"] == 6 and m["version"]["package"]
    assert m["ranges"]["x"] == [5.0, 6.0] and "int_0^1" in m["cost"]["definition"]
    json.dumps(m)  # JSON-able


def test_cache_hit_corrupt_and_mismatch(tmp_path, monkeypatch):
    ds = _small(cache_dir=tmp_path)
    files = list(tmp_path.glob("demos_task2_*.npz"))
    assert len(files) == 1
    path = files[0]

    calls = []
    real = demos_mod.solve_postures

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(demos_mod.generate, "solve_postures", counting)
    hit = _small(cache_dir=tmp_path)
    assert calls == [] and np.array_equal(hit.W, ds.W) and hit.metadata == ds.metadata

    # truncated file -> detected, rebuilt, same content
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.warns(RuntimeWarning, match="rebuilding"):
        again = _small(cache_dir=tmp_path)
    assert calls == [1] and np.array_equal(again.W, ds.W)
    DemoSet.load(path)  # the rebuilt file is valid

    # altered array (hash mismatch)
    with np.load(path, allow_pickle=False) as f:
        content = {k: f[k] for k in f.files}
    bad = dict(content, W=content["W"] + 1e-3)
    np.savez(path, **bad)
    with pytest.raises(ValueError, match="hash"):
        DemoSet.load(path)
    with pytest.warns(RuntimeWarning, match="hash"):
        _small(cache_dir=tmp_path)
    assert calls == [1, 1]

    # altered metadata (configuration mismatch, arrays untouched)
    with np.load(path, allow_pickle=False) as f:
        content = {k: f[k] for k in f.files}
    meta = json.loads(str(content["metadata_json"]))
    meta["config"]["seed"] = 99
    np.savez(path, **dict(content, metadata_json=np.array(json.dumps(meta))))
    with pytest.warns(RuntimeWarning, match="configuration"):
        fixed = _small(cache_dir=tmp_path)
    assert calls == [1, 1, 1] and fixed.metadata["config"]["seed"] == 4

    # a different configuration is a different key (no reuse)
    _small(cache_dir=tmp_path, n_starts=4)
    assert calls == [1, 1, 1, 1] and len(list(tmp_path.glob("demos_task2_*.npz"))) == 2


def test_cache_dir_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("TASKMP_CACHE_DIR", str(tmp_path / "env_cache"))
    _small()
    assert len(list((tmp_path / "env_cache").glob("demos_task2_*.npz"))) == 1


def test_generate_same_result_twice_without_cache():
    a = _small(use_cache=False)
    b = _small(use_cache=False)
    np.testing.assert_array_equal(a.q_v, b.q_v)
    np.testing.assert_array_equal(a.W, b.W)


def test_failures_replaced_and_reported(tmp_path, monkeypatch):
    real = demos_mod.solve_postures
    state = {"first": True}

    def flaky(task, X, **k):
        out = real(task, X, **k)
        if state["first"]:
            state["first"] = False
            out["solved"][[1, 4]] = False  # pretend two demos failed
        return out

    monkeypatch.setattr(demos_mod.generate, "solve_postures", flaky)
    ds = _small(cache_dir=tmp_path)
    task = ds.task
    fails = ds.metadata["failures"]
    assert fails["n_replaced"] == 2
    assert [r["index"] for r in fails["replacements"]] == [1, 4]
    expected_new = task.sample(2, np.random.RandomState([4, 1]))
    np.testing.assert_array_equal(ds.X[[1, 4]], expected_new)
    np.testing.assert_array_equal([r["new_x"] for r in fails["replacements"]], expected_new)
    np.testing.assert_array_equal([r["old_x"] for r in fails["replacements"]], task.sample(6, 4)[[1, 4]])
    assert np.abs(task.residual(ds.q_v, ds.X)).max() < 1e-9


def test_unsolvable_raises_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(demos_mod.postures, "GN_ITERATIONS", 0)  # one Newton step from the random starts
    with pytest.raises(RuntimeError, match=r"6 of 6 task2 demonstrations stayed unsolved.*#0"):
        _small(cache_dir=tmp_path, max_iter=1)


def test_generate_bad_input(tmp_path):
    for n in (0, -2):
        with pytest.raises(ValueError, match="n must be >= 1"):
            generate_demos("task2", n, 0, cache_dir=tmp_path)
    with pytest.raises(ValueError, match="unknown task"):
        generate_demos("task9", 3, 0, cache_dir=tmp_path)
    with pytest.raises(ValueError, match="polish"):
        solve_postures(Task2(), Task2().sample(2, 0), polish="ipopt")
    with pytest.raises(ValueError, match="X must have shape"):
        solve_postures(Task2(), np.zeros((3, 2)))


def test_cli_writes_and_summarises(tmp_path, capsys):
    from taskmp_drake.cli import main

    rc = main(["demos", "--task", "task1", "--n", "5", "--seed", "2", "--out", str(tmp_path / "out"),
               "--cache-dir", str(tmp_path / "cache"), "--quiet", "--n-jobs", "1", "--polish",
               "verify"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "n = 5" in text and "correlation of y_11 and y_ee" in text and "failures replaced: 0" in text
    ds = DemoSet.load(tmp_path / "out" / "demos_task1_n5_seed2.npz")
    assert isinstance(ds.task, Task1) and ds.W.shape == (5, 200)


def test_cli_module_imports_no_solver():
    """``taskmp demos`` stays light: importing the command's module loads neither the demos nor
    the tasks package, and building its parser (``--help``) no Drake (a fresh interpreter, so
    this process's imports hide nothing)."""
    import subprocess
    import sys

    def loaded(code):
        probe = ("; print(sorted(m for m in sys.modules if m.startswith(('taskmp_drake.demos', "
                 "'taskmp_drake.tasks', 'pydrake'))))")
        out = subprocess.run([sys.executable, "-c", "import sys, argparse; " + code + probe],
                             capture_output=True, text=True, check=True)
        return out.stdout.strip()

    assert loaded("import taskmp_drake.cli.demos") == "[]"
    parser = loaded("import taskmp_drake.cli.demos as c; c.add_arguments(argparse.ArgumentParser())")
    assert "taskmp_drake.tasks" in parser and "pydrake" not in parser


# ---------------------------------------------------------------------- nominal posture q_ref
def test_nominal_posture_kkt_and_independent_check():
    """With q_ref the posture is a KKT point of min |q - q_ref|^2 (q - q_ref in the row space of
    J, checked by an independent least-squares solve), no closer posture is found from many extra
    starts around q_ref, and q_ref = 0 reproduces the default exactly."""
    task = make_task("task2")
    X = task.sample(6, random_state=5)
    q_ref = np.random.default_rng(3).normal(scale=0.4, size=(6, task.n_links))
    out = solve_postures(task, X, seed=0, polish="snopt", q_ref=q_ref)
    assert out["solved"].all()
    assert np.abs(task.residual(out["q_v"], X)).max() < 1e-9
    d = out["q_v"] - q_ref
    np.testing.assert_allclose(out["norms"], np.linalg.norm(d, axis=1))
    J = task.residual_jacobian(out["q_v"], X)
    for Ji, di in zip(J, d):
        lam = np.linalg.lstsq(Ji.T, di, rcond=None)[0]
        assert np.abs(di - Ji.T @ lam).max() < 1e-8
    # the nominal posture moved the solution towards q_ref: closer than the min-norm posture
    base = solve_postures(task, X, seed=0, polish="none")
    assert np.all(out["norms"] <= np.linalg.norm(base["q_v"] - q_ref, axis=1) * (1 + 1e-9))
    S = np.random.default_rng(7).normal(size=(48, task.n_links)) * np.repeat([0.3, 1.0, 2.0], 16)[:, None]
    res = solve_min_norm(task, np.repeat(X, 48, 0), np.tile(S, (6, 1)) + np.repeat(q_ref, 48, 0),
                         q_ref=np.repeat(q_ref, 48, 0))
    dist = np.where(res["local_min"], np.linalg.norm(res["q"] - np.repeat(q_ref, 48, 0), axis=1),
                    np.inf).reshape(6, 48)
    assert np.all(dist.min(axis=1) >= out["norms"] * (1 - 1e-6))
    zero = solve_postures(task, X, seed=0, polish="none", q_ref=np.zeros(task.n_links))
    np.testing.assert_array_equal(zero["q_v"], base["q_v"])


def test_nominal_posture_in_generate_demos_and_cache_key(tmp_path):
    task = make_task("task2")
    q_ref = np.full(task.n_links, 0.2)
    a = generate_demos(task, 4, 1, n_basis=5, n_times=20, cache_dir=tmp_path, progress=False,
                       polish="none", q_ref=q_ref)
    b = generate_demos(task, 4, 1, n_basis=5, n_times=20, cache_dir=tmp_path, progress=False,
                       polish="none")
    assert a.metadata["cache_key"] != b.metadata["cache_key"]
    assert np.all(np.linalg.norm(a.q_v - q_ref, axis=1) <= np.linalg.norm(b.q_v - q_ref, axis=1) + 1e-9)
    with pytest.raises(ValueError, match="q_ref"):
        solve_postures(task, a.X, q_ref=np.zeros(3))


@pytest.mark.slow
def test_task1_batch_no_lower_cost_from_independent_gauss_newton_starts():
    """Task1, 500 demos (seed 2, where three warm-start passes left 18 demos 0.4-15 % above a
    lower-cost posture): with passes until no demo improves, 64 independent starts of a different
    solver (plain Gauss-Newton on q = J^T mu, ends checked by Newton-KKT) never find a lower cost."""
    task = make_task("task1")
    X = task.sample(500, random_state=2)
    out = solve_postures(task, X, seed=2, polish="none")
    assert out["passes"][-1] == 0
    rng = np.random.default_rng([2, 424242])
    S = rng.standard_normal((64, task.n_links)) * np.resize([0.2, 0.5, 1.0, 2.0], 64)[:, None]
    best = np.full(len(X), np.inf)
    for i in range(0, len(X), 50):
        XX, Q = np.repeat(X[i : i + 50], 64, 0), np.tile(S, (len(X[i : i + 50]), 1))
        for _ in range(60):  # q+ = J^T (J J^T)^-1 (J q - r), capped at 0.5 rad
            r, J = task.residual_and_jacobian(Q, XX)
            mu = np.linalg.solve(J @ np.swapaxes(J, 1, 2), (np.einsum("kmn,kn->km", J, Q) - r)[..., None])[..., 0]
            d = np.einsum("kmn,km->kn", J, mu) - Q
            Q = Q + d * np.minimum(1.0, 0.5 / np.maximum(np.abs(d).max(-1), 1e-300))[:, None]
        res = solve_min_norm(task, XX, Q, max_iter=10)
        n = np.where(res["local_min"], np.linalg.norm(res["q"], axis=1), np.inf)
        best[i : i + 50] = n.reshape(-1, 64).min(axis=1)
    assert np.all(best >= out["norms"] * (1 - 1e-6)), np.flatnonzero(best < out["norms"] * (1 - 1e-6))


@pytest.mark.slow
@pytest.mark.parametrize("name,nominal", [("task1-yee", 0.3), ("spatial-pose", None)])
def test_no_lower_cost_from_many_independent_starts_nominal_and_limits(name, nominal):
    """The nominal-posture problem (min |q - q_ref|) on a redundant sub-task, and the iiwa with its
    joint limits: 256 independent starts per demo (Newton-KKT straight from q_ref + s, no
    Gauss-Newton stage, other seed and wider scales) never end at a feasible local minimum nearer
    q_ref than the generator's demo."""
    from taskmp_drake.demos import via_limits
    from taskmp_drake.subtask_demos import nominal_postures

    task = make_task(name)
    n, K = 60, 256
    X = task.sample(n, random_state=9)
    lim = via_limits(task)
    R = np.zeros((n, task.n_links)) if nominal is None else nominal_postures(n, task.n_links, 9, nominal)
    out = solve_postures(task, X, seed=9, q_ref=R, polish="none")
    assert out["solved"].all()
    S = np.random.default_rng(77).standard_normal((K, task.n_links)) * np.resize([0.2, 0.5, 1.0, 2.0], K)[:, None]
    best = np.full(n, np.inf)
    for i in range(0, n, 20):
        RR = np.repeat(R[i : i + 20], K, 0)
        res = solve_min_norm(task, np.repeat(X[i : i + 20], K, 0), np.tile(S, (len(RR) // K, 1)) + RR, q_ref=RR)
        ok = res["local_min"]
        if lim is not None:
            ok &= np.all((res["q"] >= lim[0]) & (res["q"] <= lim[1]), axis=1)
        d = np.where(ok, np.linalg.norm(res["q"] - RR, axis=1), np.inf)
        best[i : i + 20] = d.reshape(-1, K).min(axis=1)
    assert np.all(best >= out["norms"] * (1 - 1e-6)), np.flatnonzero(best < out["norms"] * (1 - 1e-6))
    if lim is not None:
        assert np.all((out["q_v"] >= lim[0]) & (out["q_v"] <= lim[1]))
