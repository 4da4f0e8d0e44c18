"""Tests of the expert M-step (Sec. 5): objective, gradients, convex vs cvxpy, solvers, acceptance."""

import tracemalloc

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from taskmp_drake import expert_mstep as em
from taskmp_drake.expert_mstep import conic, newton, problem
from taskmp_drake.expert_mstep import (
    ExpertParams,
    cholesky_objective_and_grad,
    cholesky_to_params,
    convex_mstep_cvxpy,
    expert_objective,
    natural_objective_and_grad,
    pair_log_likelihood,
    params_to_cholesky,
    solve_expert_mstep,
    sufficient_statistics,
)

N_POINTS, DX, P, I, J = 200, 2, 4, 2, 2
REG = 1e-3


def make_data(seed=0, n=N_POINTS, p=P, n_i=I, n_j=J, noise=0.05):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, (n, DX))
    W = np.tanh(2.0 * X @ rng.normal(size=(DX, p))) + noise * rng.normal(size=(n, p))
    logits = rng.normal(size=(n, n_i, n_j)) + 3.0 * (X[:, :1, None] > 0)
    gamma = np.exp(logits)
    gamma /= gamma.sum(axis=(1, 2), keepdims=True)
    return X, W, gamma


def random_params(seed=1, p=P, n_i=I, n_j=J):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n_i + n_j, p, p))
    covs = a @ np.swapaxes(a, -1, -2) / p + 0.5 * np.eye(p)
    return ExpertParams(
        rng.normal(size=(n_i, p, DX + 1)), covs[:n_i], rng.normal(size=(n_j, p, DX + 1)), covs[n_i:]
    )


@pytest.fixture(scope="module")
def data():
    X, W, gamma = make_data()
    return X, W, gamma, sufficient_statistics(X, W, gamma)


@pytest.fixture(scope="module")
def convex_solution(data):
    X, W, gamma, stats = data
    params, info = solve_expert_mstep(X, W, gamma, random_params(), solver="convex", reg=REG)
    assert info["accepted"]
    return params, info


def direct_l2(params, X, W, gamma, reg=0.0):
    """Per-point sum of gamma * log N with scipy, plus the regulariser -1/2 reg N_ij tr(P_ij)."""
    betas, covs = params.pair_gaussians()
    xb = np.column_stack([X, np.ones(len(X))])
    total = 0.0
    for i in range(params.n_experts1):
        for j in range(params.n_experts2):
            mean = xb @ betas[i, j].T
            logp = multivariate_normal(mean=np.zeros(W.shape[1]), cov=covs[i, j]).logpdf(W - mean)
            total += np.sum(gamma[:, i, j] * logp)
            prec = np.linalg.inv(covs[i, j])
            total -= 0.5 * reg * gamma[:, i, j].sum() * np.trace(prec)
    return total


# ---------------------------------------------------------------- objective and parametrisations


@pytest.mark.parametrize("reg", [0.0, 0.3])
def test_objective_from_stats_equals_direct_sum(data, reg):
    X, W, gamma, stats = data
    params = random_params()
    assert expert_objective(params, stats, reg) == pytest.approx(direct_l2(params, X, W, gamma, reg), rel=1e-11)


def test_pair_log_likelihood_matches_scipy_and_l2(data):
    X, W, gamma, stats = data
    params = random_params(6)
    logp = pair_log_likelihood(params, X, W)
    betas, covs = params.pair_gaussians()
    xb = np.column_stack([X, np.ones(len(X))])
    ref = multivariate_normal(mean=np.zeros(P), cov=covs[1, 0]).logpdf(W - xb @ betas[1, 0].T)
    np.testing.assert_allclose(logp[:, 1, 0], ref, rtol=1e-11)
    assert np.sum(gamma * logp) == pytest.approx(expert_objective(params, stats), rel=1e-11)


def test_pair_gaussian_is_normalised_product(data):
    """N(w|mu1,S1) N(w|mu2,S2) / N(mu1|mu2,S1+S2) == N(w|mu_ij,S_ij) at random points."""
    params = random_params()
    betas, covs = params.pair_gaussians()
    rng = np.random.default_rng(5)
    xb = np.append(rng.normal(size=DX), 1.0)
    w = rng.normal(size=P)
    m1, m2 = params.betas1[1] @ xb, params.betas2[0] @ xb
    s1, s2 = params.covs1[1], params.covs2[0]
    lhs = (multivariate_normal(m1, s1).logpdf(w) + multivariate_normal(m2, s2).logpdf(w)
           - multivariate_normal(m2, s1 + s2).logpdf(m1))
    rhs = multivariate_normal(betas[1, 0] @ xb, covs[1, 0]).logpdf(w)
    assert lhs == pytest.approx(rhs, rel=1e-10)


def test_natural_and_cholesky_round_trips():
    params = random_params()
    back = ExpertParams.from_natural(*params.to_natural())
    for full in (False, True):
        theta, layout = params_to_cholesky(params, full=full)
        chol = cholesky_to_params(theta, layout)
        for a, b, c in zip(
            (params.betas1, params.covs1, params.betas2, params.covs2),
            (back.betas1, back.covs1, back.betas2, back.covs2),
            (chol.betas1, chol.covs1, chol.betas2, chol.covs2),
        ):
            np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(c, a, rtol=1e-10, atol=1e-12)
        if full:
            assert np.all(theta[layout.lower_indices()] == 0.0)


def test_gauge_shift_leaves_objective_unchanged(data):
    """Documented non-identifiability: (P1 + C, P2 - C, H1 + D, H2 - D) gives the same pairs."""
    stats = data[3]
    params = random_params()
    p1, h1, p2, h2 = params.to_natural()
    rng = np.random.default_rng(3)
    c = 0.05 * np.eye(P)
    d = rng.normal(size=(P, DX + 1))
    shifted = ExpertParams.from_natural(p1 + c, h1 + d, p2 - c, h2 - d)
    assert expert_objective(shifted, stats, REG) == pytest.approx(expert_objective(params, stats, REG), rel=1e-10)
    assert not np.allclose(shifted.betas1, params.betas1)


# ---------------------------------------------------------------- gradients vs finite differences


def _central_fd(f, x, h):
    grad = np.empty_like(x)
    for k in range(len(x)):
        e = np.zeros_like(x)
        e[k] = h
        grad[k] = (f(x + e) - f(x - e)) / (2 * h)
    return grad


@pytest.mark.parametrize("full", [False, True])
@pytest.mark.parametrize("seed", [1, 2])
def test_cholesky_gradient_matches_finite_differences(data, full, seed):
    stats = data[3]
    theta, layout = params_to_cholesky(random_params(seed), full=full)
    theta = theta + 0.05 * np.random.default_rng(seed).normal(size=theta.shape)
    _, grad = cholesky_objective_and_grad(theta, layout, stats, REG)
    fd = _central_fd(lambda t: cholesky_objective_and_grad(t, layout, stats, REG)[0], theta, 1e-6)
    assert np.linalg.norm(grad - fd) / np.linalg.norm(fd) < 1e-6


def test_natural_gradient_matches_finite_differences(data):
    stats = data[3]
    nat = random_params(4).to_natural()
    _, grads = natural_objective_and_grad(*nat, stats, reg=REG)
    rng = np.random.default_rng(0)
    for k in range(4):
        direction = rng.normal(size=nat[k].shape)
        if k in (0, 2):
            direction = problem._sym(direction)
        h = 1e-6

        def f(t):
            moved = list(nat)
            moved[k] = nat[k] + t * direction
            return natural_objective_and_grad(*moved, stats, reg=REG, grad=False)[0]

        fd = (f(h) - f(-h)) / (2 * h)
        assert np.sum(grads[k] * direction) == pytest.approx(fd, rel=1e-6)


# ---------------------------------------------------------------- convex solver


def test_drake_convex_matches_cvxpy(data, convex_solution):
    stats = data[3]
    params, info = convex_solution
    ref_params, ref_value, _ = convex_mstep_cvxpy(stats, reg=REG)
    assert info["l2_after"] == pytest.approx(ref_value, rel=1e-5)
    # same pair densities (the factor split is not identified, the pairs are)
    b_d, s_d = params.pair_gaussians()
    b_c, s_c = ref_params.pair_gaussians()
    np.testing.assert_allclose(b_d, b_c, atol=2e-3 * np.abs(b_c).max())
    np.testing.assert_allclose(s_d, s_c, atol=2e-3 * np.abs(s_c).max())


def test_convex_scs_backend_agrees(data, convex_solution):
    X, W, gamma, stats = data
    _, info = solve_expert_mstep(X, W, gamma, random_params(), solver="convex", reg=REG, backend="scs")
    assert info["accepted"]
    assert info["l2_after"] == pytest.approx(convex_solution[1]["l2_after"], rel=1e-4)


def test_whitening_is_an_exact_change_of_coordinates(data):
    """Whitened objective = raw objective + one constant; forward/backward are inverse maps."""
    stats = data[3]
    white = em._Whitening(stats, REG)
    stats_w = white.stats(stats)
    offsets = []
    for seed in (1, 2, 3):
        nat = random_params(seed).to_natural()
        nat_w = white.forward(nat)
        for a, b in zip(white.backward(nat_w), nat):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
        raw = natural_objective_and_grad(*nat, stats, reg=REG, grad=False)[0]
        whitened = natural_objective_and_grad(*nat_w, stats_w, reg=white.reg, grad=False)[0]
        offsets.append(raw - whitened)
    # the constant is N log|det M| (Jacobian of w -> M (w - B x_b))
    n_tot = stats.n.sum()
    assert offsets[0] == pytest.approx(n_tot * np.log(abs(np.linalg.det(white.m))), rel=1e-9)
    np.testing.assert_allclose(offsets, offsets[0], rtol=1e-9)


def _frame_objective(frame, nat):
    """l2 in the residual form of the conic frame, up to a constant (independent code path)."""
    p1, h1, p2, h2 = nat
    low = frame.low
    total = 0.0
    for (i, j), (n, resid, beta, fac) in zip(frame.pairs, frame.data):
        prec = low.T @ (p1[i] + p2[j]) @ low
        info = low.T @ (h1[i] + h2[j])
        e = (info - prec @ beta) @ fac
        total += 0.5 * n * np.linalg.slogdet(prec)[1] - 0.5 * np.trace(prec @ resid)
        total -= 0.5 * np.trace(e.T @ np.linalg.solve(prec, e))
    return total


def test_conic_frame_is_an_exact_rewrite(data):
    """Residual form + within-pair scaling = natural form + one constant; solution() inverts the scaling."""
    stats = data[3]
    frame = conic._ConicFrame(stats, REG, 1e-3)
    offsets = []
    for seed in (1, 2, 3):
        nat = random_params(seed).to_natural()
        natural = natural_objective_and_grad(*nat, stats, reg=REG, grad=False)[0]
        offsets.append(natural - _frame_objective(frame, nat))
        low = frame.low
        scaled = [np.array([low.T @ m @ low for m in nat[0]]), np.array([low.T @ m for m in nat[1]]),
                  np.array([low.T @ m @ low for m in nat[2]]), np.array([low.T @ m for m in nat[3]])]
        for a, b in zip(frame.solution(*scaled), nat):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(offsets, offsets[0], rtol=1e-9)
    # the bound P >= eps I reads P'' >= eps L^T L in the scaled coordinates
    np.testing.assert_allclose(frame.bound, 1e-3 * frame.low.T @ frame.low)


def piecewise_data(seed=3, n=300, p=4, small=1e-3):
    """Hard responsibilities, each pair's w exactly affine in x up to noise ``small`` in all but one direction.

    Near-deterministic demonstrations in miniature: the pairs' own residuals are decades below the
    between-pair spread. Before the residual form, Clarabel stopped 1.5-2.4 % short of the optimum
    here while reporting success (Drake and cvxpy alike).
    """
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, 2))
    i, j = (X[:, 0] > 0).astype(int), (X[:, 1] > 0).astype(int)
    betas = rng.normal(size=(2, 2, p, 3))
    scales = np.full(p, small)
    scales[0] = 0.3
    W = np.einsum("npd,nd->np", betas[i, j], np.column_stack([X, np.ones(n)])) + rng.normal(size=(n, p)) * scales
    gamma = np.full((n, 2, 2), 1e-6)
    gamma[np.arange(n), i, j] = 1.0
    return X, W, gamma / gamma.sum(axis=(1, 2), keepdims=True)


def test_conic_solvers_agree_on_near_deterministic_data():
    """Newton, Drake (Clarabel) and cvxpy reach one optimum where the natural form made Clarabel stop short."""
    stats = sufficient_statistics(*piecewise_data())
    reg = 1e-10
    _, newton = solve_expert_mstep(None, None, None, random_params(), reg=reg, stats=stats)
    _, drake = solve_expert_mstep(None, None, None, random_params(), reg=reg, stats=stats, backend="clarabel")
    _, cvx_value, status = convex_mstep_cvxpy(stats, reg=reg)
    assert newton["status"] == "newton: optimal" and drake["accepted"] and status == "optimal"
    assert drake["l2_after"] == pytest.approx(newton["l2_after"], rel=1e-8)
    assert cvx_value == pytest.approx(newton["l2_after"], rel=1e-7)


@pytest.mark.parametrize("backend", ["newton", "clarabel", "cvxpy"])
def test_zero_total_weight_is_a_clear_error(backend):
    X, W, gamma = make_data()
    gamma = np.zeros_like(gamma)
    with pytest.raises(ValueError, match="total weight 0"):
        if backend == "cvxpy":
            convex_mstep_cvxpy(sufficient_statistics(X, W, gamma))
        else:
            solve_expert_mstep(X, W, gamma, random_params(), backend=backend)


def test_convex_with_and_without_whitening_agree(data, convex_solution):
    X, W, gamma, stats = data
    _, info = solve_expert_mstep(X, W, gamma, random_params(), reg=REG, whiten=False, stats=stats)
    assert info["l2_after"] == pytest.approx(convex_solution[1]["l2_after"], rel=1e-7)


def test_convex_single_pair_equals_closed_form():
    """I = J = 1: the pair is a weighted linear-Gaussian fit, Sigma = residual cov + reg I."""
    X, W, gamma = make_data(seed=7, n_i=1, n_j=1)
    reg = 0.01
    params, info = solve_expert_mstep(X, W, gamma, random_params(2, n_i=1, n_j=1), reg=reg)
    g = gamma[:, 0, 0]
    xb = np.column_stack([X, np.ones(len(X))])
    beta = np.linalg.solve((xb * g[:, None]).T @ xb, (xb * g[:, None]).T @ W).T
    resid = W - xb @ beta.T
    cov = (resid * g[:, None]).T @ resid / g.sum() + reg * np.eye(P)
    b_pair, s_pair = params.pair_gaussians()
    np.testing.assert_allclose(b_pair[0, 0], beta, atol=1e-5)
    np.testing.assert_allclose(s_pair[0, 0], cov, rtol=1e-4, atol=1e-7)


def test_empty_pair_is_handled(data):
    """A pair with zero responsibility contributes nothing; the solvers still agree."""
    X, W, gamma, _ = data
    gamma = gamma.copy()
    gamma[:, 1, 1] = 0.0
    stats = sufficient_statistics(X, W, gamma)
    params, info = solve_expert_mstep(X, W, gamma, random_params(), reg=REG)
    assert info["accepted"]
    _, ref_value, _ = convex_mstep_cvxpy(stats, reg=REG)
    assert info["l2_after"] == pytest.approx(ref_value, rel=1e-5)


def test_regulariser_bounds_rank_deficient_data():
    """W exactly affine in x (zero residual): the regularised optimum is finite, Sigma_ij >= reg I."""
    rng = np.random.default_rng(11)
    X = rng.uniform(-1, 1, (150, DX))
    W = np.column_stack([X, X @ rng.normal(size=(DX, P - DX))]) + 0.3  # rank-deficient, deterministic
    gamma = np.full((150, I, J), 1.0 / (I * J))
    reg = 1e-4
    params, info = solve_expert_mstep(X, W, gamma, random_params(), reg=reg)
    assert info["accepted"] and np.isfinite(info["l2_after"])
    _, covs = params.pair_gaussians()
    # the optimum with zero residual is Sigma_ij = reg I for every pair (each pair fits exactly),
    # with l2 = N (-p/2 log(2 pi reg) - p/2) in closed form
    np.testing.assert_allclose(covs, np.broadcast_to(reg * np.eye(P), covs.shape), rtol=1e-3, atol=1e-3 * reg)
    exact = 150 * (-0.5 * P * np.log(2 * np.pi * reg) - 0.5 * P)
    assert info["l2_after"] == pytest.approx(exact, rel=1e-9)
    assert all(np.all(np.isfinite(a)) for a in (params.betas1, params.covs1, params.betas2, params.covs2))


# ---------------------------------------------------------------- cholesky-form solvers


def test_cholesky_never_above_convex_and_reaches_it_from_good_start(data, convex_solution):
    X, W, gamma, stats = data
    best = convex_solution[1]["l2_after"]
    opt = convex_solution[0]
    rng = np.random.default_rng(9)
    start = ExpertParams(
        opt.betas1 + 0.01 * rng.normal(size=opt.betas1.shape), opt.covs1 * 1.05,
        opt.betas2 + 0.01 * rng.normal(size=opt.betas2.shape), opt.covs2 * 0.95,
    )
    for solver, opts in (("cholesky", {}), ("lbfgs", {}), ("lbfgs", {"whiten": True}),
                         ("cholesky", {"whiten": True, "full_triangle": True})):
        _, info = solve_expert_mstep(X, W, gamma, start, solver=solver, reg=REG, stats=stats, **opts)
        assert info["accepted"]
        assert info["l2_after"] <= best + 1e-6 * abs(best)
        assert info["l2_after"] == pytest.approx(best, rel=1e-4), (solver, opts)
        # the recorded trace is in the caller's (raw) coordinates and ends near the result
        assert len(info["l2_trace"]) > 0
        assert max(info["l2_trace"]) == pytest.approx(info["l2_after"], rel=1e-6)


def test_cholesky_from_random_start_stays_below_convex(data, convex_solution):
    X, W, gamma, stats = data
    best = convex_solution[1]["l2_after"]
    for solver, opts in (("cholesky", {"max_iter": 150}), ("lbfgs", {"max_iter": 300}),
                         ("lbfgs-fd", {"maxfun": 600})):
        _, info = solve_expert_mstep(X, W, gamma, random_params(3), solver=solver, reg=REG, stats=stats, **opts)
        assert info["l2_after"] <= best + 1e-6 * abs(best)
        assert info["l2_after"] >= info["l2_before"]


def test_ipopt_fallback_solver_improves(data):
    X, W, gamma, stats = data
    start = random_params(2)
    _, info = solve_expert_mstep(X, W, gamma, start, solver="cholesky", nlp="ipopt", max_iter=50, reg=REG)
    assert info["accepted"] and info["l2_after"] > info["l2_before"]


# ---------------------------------------------------------------- step acceptance and bad input


def test_no_step_from_the_optimum_keeps_old_params(data, convex_solution):
    X, W, gamma, stats = data
    opt = convex_solution[0]
    new, info = solve_expert_mstep(X, W, gamma, opt, solver="lbfgs", reg=REG, max_iter=3)
    if not info["accepted"]:
        assert new is opt
    assert info["l2_after"] >= info["l2_before"]


def test_bad_solver_result_keeps_old_params(data, monkeypatch):
    X, W, gamma, stats = data
    start = random_params()
    worse = random_params(8).to_natural()

    def worse_solution(*args, **kwargs):
        return worse, "fake: solved", {"backend": "fake"}

    monkeypatch.setattr(em, "_solve_convex_drake", worse_solution)
    monkeypatch.setattr(em, "_solve_convex_newton", worse_solution)
    new, info = solve_expert_mstep(X, W, gamma, start, reg=REG, regauge=False, whiten=False)
    assert expert_objective(ExpertParams.from_natural(*worse), stats, REG) < info["l2_before"]
    assert new is start and not info["accepted"] and info["reason"] == "l2 did not improve"

    def failed(*args, **kwargs):
        return None, "fake: kSolverSpecificError", {"backend": "fake"}

    monkeypatch.setattr(em, "_solve_convex_drake", failed)
    monkeypatch.setattr(em, "_solve_convex_newton", failed)
    new, info = solve_expert_mstep(X, W, gamma, start, reg=REG)
    assert new is start and not info["accepted"] and "failed" in info["reason"]

    def nan_solution(*args, **kwargs):
        nat = [np.array(a) for a in start.to_natural()]
        nat[1][0, 0, 0] = np.nan
        return tuple(nat), "fake: solved", {"backend": "fake"}

    monkeypatch.setattr(em, "_solve_convex_drake", nan_solution)
    monkeypatch.setattr(em, "_solve_convex_newton", nan_solution)
    new, info = solve_expert_mstep(X, W, gamma, start, reg=REG, regauge=False, whiten=False)
    assert new is start and not info["accepted"]
    assert info["l2_after"] == info["l2_before"]


def test_bad_inputs(data):
    X, W, gamma, stats = data
    params = random_params()
    bad_x = X.copy()
    bad_x[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN or inf"):
        solve_expert_mstep(bad_x, W, gamma, params)
    with pytest.raises(ValueError, match=">= 0"):
        solve_expert_mstep(X, W, -gamma, params)
    with pytest.raises(ValueError, match="same number of rows"):
        solve_expert_mstep(X[:-1], W, gamma, params)
    with pytest.raises(ValueError, match="solver must be one of"):
        solve_expert_mstep(X, W, gamma, params, solver="newton")
    with pytest.raises(ValueError, match="unknown option"):
        solve_expert_mstep(X, W, gamma, params, solver="convex", max_iter=3)
    with pytest.raises(ValueError, match="backend"):
        solve_expert_mstep(X, W, gamma, params, backend="mosek")
    with pytest.raises(ValueError, match="nlp"):
        solve_expert_mstep(X, W, gamma, params, solver="cholesky", nlp="fmincon")
    with pytest.raises(ValueError, match="eps"):
        solve_expert_mstep(X, W, gamma, params, eps=-1.0)
    with pytest.raises(TypeError, match="max_iter"):
        solve_expert_mstep(X, W, gamma, params, solver="lbfgs", max_iter=2.5)
    with pytest.raises(ValueError, match="reg"):
        solve_expert_mstep(X, W, gamma, params, reg=-1.0)
    with pytest.raises(TypeError, match="ExpertParams"):
        solve_expert_mstep(X, W, gamma, params.to_natural())
    with pytest.raises(ValueError, match="stats have shape"):
        solve_expert_mstep(X, W, gamma, random_params(p=P + 1))
    not_pd = np.array(params.covs1)
    not_pd[0] = -np.eye(P)
    with pytest.raises(ValueError, match="positive definite"):
        ExpertParams(params.betas1, not_pd, params.betas2, params.covs2)
    asym = np.array(params.covs2)
    asym[1, 0, 1] += 0.5
    with pytest.raises(ValueError, match="symmetric"):
        ExpertParams(params.betas1, params.covs1, params.betas2, asym)
    with pytest.raises(ValueError, match="betas2"):
        ExpertParams(params.betas1, params.covs1, params.betas2[:, :-1], params.covs2)


def test_results_deterministic(data):
    X, W, gamma, stats = data
    a = solve_expert_mstep(X, W, gamma, random_params(), solver="lbfgs", reg=REG, max_iter=50)[0]
    b = solve_expert_mstep(X, W, gamma, random_params(), solver="lbfgs", reg=REG, max_iter=50)[0]
    np.testing.assert_array_equal(a.covs1, b.covs1)
    np.testing.assert_array_equal(a.betas2, b.betas2)


# ---------------------------------------------------------------- Newton barrier solver


def test_newton_is_the_default_and_reports_optimal(convex_solution):
    _, info = convex_solution
    assert info["status"] == "newton: optimal" and info["details"]["iterations"] > 0


def test_newton_matches_drake_clarabel(data, convex_solution):
    X, W, gamma, stats = data
    _, info = solve_expert_mstep(X, W, gamma, random_params(), solver="convex", reg=REG, backend="clarabel")
    assert info["accepted"]
    assert convex_solution[1]["l2_after"] == pytest.approx(info["l2_after"], rel=1e-6)


def test_newton_curvature_matches_finite_differences():
    """The pair curvature (Gram form) is minus the Hessian of one pair's l2, by central differences."""
    X, W, gamma = make_data(3, n=60, p=3)
    stats = sufficient_statistics(X, W, gamma)
    p, d = 3, DX + 1
    layout = newton._NewtonLayout(I, J, p, d, np.ones(I + J, dtype=bool))
    nat = random_params(2, p=3).to_natural()
    prec = nat[0][:, None] + nat[2][None, :]
    info = nat[1][:, None] + nat[3][None, :]
    curv = newton._pair_curvature(prec, info, stats, layout)
    i, j = 1, 0
    one = em.ExpertStats(n=stats.n[i:i + 1, j:j + 1], s_ww=stats.s_ww[i:i + 1, j:j + 1],
                         s_wx=stats.s_wx[i:i + 1, j:j + 1], s_xx=stats.s_xx[i:i + 1, j:j + 1])

    def f(u):
        pm = np.zeros((p, p))
        pm[layout.iu] = u[: layout.n_p]
        pm = pm + np.triu(pm, 1).T
        return natural_objective_and_grad(pm[None], u[layout.n_p:].reshape(1, p, d), np.zeros((1, p, p)),
                                          np.zeros((1, p, d)), one, reg=REG, grad=False)[0]

    u0 = np.concatenate([prec[i, j][layout.iu], info[i, j].ravel()])
    h, eye = 1e-4, np.eye(len(u0))
    hess = np.array([[(f(u0 + h * a + h * b) - f(u0 + h * a - h * b) - f(u0 - h * a + h * b)
                       + f(u0 - h * a - h * b)) / (4 * h * h) for b in eye] for a in eye])
    np.testing.assert_allclose(curv[i, j], -hess, atol=1e-4 * np.abs(hess).max())
    assert np.linalg.eigvalsh(curv[i, j]).min() > -1e-10 * np.abs(curv[i, j]).max()  # PSD


def test_newton_beats_random_local_search():
    """No random feasible perturbation of the Newton optimum has a higher objective (brute force)."""
    X, W, gamma = make_data(5, n=80, p=2)
    stats = sufficient_statistics(X, W, gamma)
    params, info = solve_expert_mstep(X, W, gamma, random_params(4, p=2), solver="convex", reg=REG)
    best = info["l2_after"]
    rng = np.random.default_rng(0)
    nat = params.to_natural()
    for scale in (1e-2, 1e-3):
        for _ in range(40):
            trial = [a + scale * rng.normal(size=a.shape) * (1 + np.abs(a)) for a in nat]
            trial[0], trial[2] = problem._sym(trial[0]), problem._sym(trial[2])
            try:
                value = expert_objective(ExpertParams.from_natural(*trial), stats, REG)
            except ValueError:
                continue
            assert value <= best + 1e-9 * abs(best)


# ---------------------------------------------------------------- memory


def test_full_dimension_cholesky_is_refused_up_front_with_the_memory():
    X, W, gamma = make_data(0, n=30, p=200)
    start = random_params(1, p=200)
    with pytest.raises(ValueError, match=r"memory.*GiB.*pca='rank'"):
        solve_expert_mstep(X, W, gamma, start, solver="cholesky", reg=REG)
    with pytest.raises(ValueError, match="memory"):
        solve_expert_mstep(X, W, gamma, start, solver="convex", reg=REG)
    # the estimate is four dense n_var x n_var matrices (the AutoDiff gradient, two temporaries of
    # the cost, SNOPT's quasi-Newton matrix) of ~82k variables
    n_var = 4 * (200 * 3 + 200 * 201 // 2 + 1)
    assert em.mstep_memory("cholesky", 2, 2, 200, 3) == 32 * n_var**2


def test_lbfgs_mstep_memory_is_order_p_squared_per_pair():
    """The analytic-gradient path never builds anything quadratic in the number of variables."""
    p = 60
    X, W, gamma = make_data(0, n=100, p=p)
    stats = sufficient_statistics(X, W, gamma)
    start = random_params(1, p=p)
    tracemalloc.start()
    solve_expert_mstep(None, None, None, start, solver="lbfgs", reg=REG, stats=stats, max_iter=5)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    n_var = 4 * (p * 3 + p * (p + 1) // 2 + 1)
    # O(I J p^2) working arrays: far below one n_var x n_var matrix (8 n_var^2 bytes)
    assert peak < 200 * (I * J + I + J) * p * p * 8 < 8 * n_var**2


def test_warm_start_reaches_the_same_optimum_in_fewer_newton_steps(data, convex_solution):
    X, W, gamma, stats = data
    params, cold = convex_solution
    gamma2 = gamma * np.exp(0.1 * np.random.default_rng(0).normal(size=gamma.shape))
    gamma2 /= gamma2.sum(axis=(1, 2), keepdims=True)
    _, c = solve_expert_mstep(X, W, gamma2, params, solver="convex", reg=REG)
    _, w = solve_expert_mstep(X, W, gamma2, params, solver="convex", reg=REG, warm_start=True)
    assert w["status"] == c["status"] == "newton: optimal"
    assert w["l2_after"] == pytest.approx(c["l2_after"], rel=1e-9)
    assert w["details"]["iterations"] < c["details"]["iterations"]


# ------------------------------------------------------------- starts the expert-learning study gives

BOUNDARY_START = __import__("pathlib").Path(__file__).parent / "data" / "mstep_boundary_start.npz"


def _boundary_case():
    """The naive product of Task1 (500 points, reg_covar 1e-4, PCA 10, 3 x 3 pairs) and its pair
    statistics: factors at the precision bound in the directions the other set models, 1e4 above
    it in others. Newton started there jammed against the bound (iteration limit, 60 nats short)."""
    d = np.load(BOUNDARY_START)
    start = ExpertParams(d["betas1"], d["covs1"], d["betas2"], d["covs2"])
    return start, em.ExpertStats(n=d["n"], s_ww=d["s_ww"], s_wx=d["s_wx"], s_xx=d["s_xx"])


def test_newton_from_the_studys_boundary_start_reaches_the_cvxpy_optimum():
    start, stats = _boundary_case()
    params, info = solve_expert_mstep(None, None, None, start, stats=stats, reg=1e-6)
    assert info["status"] == "newton: optimal" and info["accepted"]
    _, l2_cvxpy, _ = convex_mstep_cvxpy(stats, reg=1e-6)
    assert abs(info["l2_after"] - l2_cvxpy) <= 1e-6 * abs(l2_cvxpy)
    # the returned split is still the one closest to the start (same pairs, gauge from the start)
    assert info["l2_after"] == pytest.approx(expert_objective(params, stats, 1e-6), rel=1e-12)


def test_newton_started_at_the_boundary_start_itself_jams():
    """Why the solve starts at the central point: the start as given stops short."""
    start, stats = _boundary_case()
    white = em._Whitening(stats, 1e-6)
    nat, status, _ = em._solve_convex_newton(white.stats(stats), white.reg, em.MIN_PRECISION,
                                             white.forward(start.to_natural()), max_newton=60)
    central, _ = solve_expert_mstep(None, None, None, start, stats=stats, reg=1e-6)
    jammed = ExpertParams.from_natural(*white.backward(nat))
    assert status != "newton: optimal"
    assert expert_objective(jammed, stats, 1e-6) < expert_objective(central, stats, 1e-6) - 1.0
