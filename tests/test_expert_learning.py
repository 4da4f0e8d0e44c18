"""ProductOfMixtures (Sec. 5): EM of the jointly learned product, on small synthetic problems.

Every check compares against an independent computation (scipy densities, the naive product,
brute-force objectives) or an invariant (monotone objective, oracle <= any gate).
"""

import warnings

import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from sklearn.exceptions import ConvergenceWarning

import taskmp_drake
from taskmp_drake import expert_learning, expert_mstep
from taskmp_drake.em import EMMixture
from taskmp_drake.expert_learning import ProductOfMixtures, embed_product
from taskmp_drake.gates import GaussianGate, KNNGate, OracleGate, best_pairs
from taskmp_drake.product import ProductTaskMP

N, P_DIM = 200, 5


def target(X, A):
    """Noise-free weights of the synthetic task: one part per task column, (n, p)."""
    return np.outer(np.abs(X[:, 0]), A[0]) + np.outer(np.sign(X[:, 1]) * X[:, 1] ** 2, A[1])


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(2, P_DIM))
    X = rng.uniform(-1, 1, (N, 2))
    W = target(X, A) + 0.05 * rng.normal(size=(N, P_DIM))
    return X, W, A


def fit(X, W, **kw):
    kw = {"n_components": (2, 2), "random_state": 0, "max_iter": 4, "pca": None} | kw
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ConvergenceWarning at small max_iter
        return ProductOfMixtures(**kw).fit(X, W)


@pytest.fixture(scope="module")
def convex_model(problem):
    X, W, _ = problem
    return fit(X, W, solver="convex", max_iter=4)


def brute_objective(model, X, W):
    """The tracked objective L recomputed with scipy densities from the public parameters."""
    n, P = len(X), model.n_experts
    Xb = np.hstack([X, np.ones((n, 1))])
    lj = np.full((n, P), -np.inf)
    for k in range(P):
        if model.weights_[k] == 0:
            continue
        mu = Xb @ model.pair_betas_[k].T
        prec = np.linalg.inv(model.pair_covariances_[k])
        lw = np.array([multivariate_normal(m, model.pair_covariances_[k]).logpdf(w) for m, w in zip(mu, W)])
        lj[:, k] = (np.log(model.weights_[k])
                    + multivariate_normal(model.gate_means_[k], model.gate_covariances_[k]).logpdf(X)
                    + lw - 0.5 * model.reg * np.trace(prec))
    c = model.wishart_scale * n / P
    prior = -0.5 * c * sum(np.trace(np.linalg.inv(model.gate_covariances_[k]))
                           for k in range(P) if model.weights_[k] > 0)
    return (logsumexp(lj, axis=1).sum() + prior) / n


# ------------------------------------------------------------------------------ model basics
def test_exported_from_package():
    assert taskmp_drake.ProductOfMixtures is ProductOfMixtures


def test_pair_density_is_the_normalised_product(convex_model, problem):
    X, W, _ = problem
    m = convex_model
    Xs, Ws = X[:7], W[:7]
    e = m.experts_
    got = m.expert_log_prob(Xs, Ws)
    Xb = np.hstack([Xs, np.ones((7, 1))])
    I, J = m.n_components_
    for i in range(I):
        for j in range(J):
            mu1, mu2 = Xb @ e.betas1[i].T, Xb @ e.betas2[j].T
            want = np.array([
                multivariate_normal(a, e.covs1[i]).logpdf(w) + multivariate_normal(b, e.covs2[j]).logpdf(w)
                - multivariate_normal(b, e.covs1[i] + e.covs2[j]).logpdf(a)
                for a, b, w in zip(mu1, mu2, Ws)
            ])
            np.testing.assert_allclose(got[:, i * J + j], want, rtol=1e-7, atol=1e-7)  # brute force cancels


def test_log_likelihood_and_score_against_scipy(convex_model, problem):
    X, W, _ = problem
    m = convex_model
    Xs, Ws = X[:9], W[:9]
    log_gate = np.log(m.weights_)[None, :] + np.stack(
        [multivariate_normal(mu, c).logpdf(Xs) for mu, c in zip(m.gate_means_, m.gate_covariances_)], axis=1)
    log_gate -= logsumexp(log_gate, axis=1, keepdims=True)
    np.testing.assert_allclose(m.log_gating_proba(Xs), log_gate, atol=1e-10)
    Xb = np.hstack([Xs, np.ones((9, 1))])
    dens = np.stack([
        [multivariate_normal(Xb[n] @ m.pair_betas_[k].T, m.pair_covariances_[k]).logpdf(Ws[n])
         for k in range(m.n_experts)] for n in range(9)])
    want = logsumexp(log_gate + dens, axis=1)
    np.testing.assert_allclose(m.log_likelihood(Xs, Ws), want, rtol=1e-10)
    assert m.score(Xs, Ws) == pytest.approx(want.mean(), rel=1e-10)
    # own-gating prediction = mean of the argmax pair
    k = np.argmax(log_gate, axis=1)
    np.testing.assert_allclose(m.predict(Xs), np.einsum("npz,nz->np", m.pair_betas_[k], Xb), atol=1e-12)


# ------------------------------------------------------------------------------ initialisation
def test_embedding_is_exact(problem):
    X, W, _ = problem
    prod = ProductTaskMP.fit_split(X, W, n_components=[2, 3], split=[[0], [1]], random_state=1)
    e = embed_product(prod)
    assert e.betas1.shape == (2, P_DIM, 3) and e.betas2.shape == (3, P_DIM, 3)
    Xb = np.hstack([X, np.ones((N, 1))])
    for m, betas in enumerate((e.betas1, e.betas2)):
        sub = np.hstack([X[:, prod.columns_[m]], np.ones((N, 1))])
        np.testing.assert_allclose(
            np.einsum("kpz,nz->nkp", betas, Xb),
            np.einsum("kpz,nz->nkp", prod.factors_[m].betas_, sub), atol=1e-12)
        other = 1 - m
        assert np.all(betas[:, :, other] == 0.0)


def test_initial_model_equals_naive_product_with_its_gate(problem):
    X, W, _ = problem
    m = fit(X, W, max_iter=0)
    prod, gate = m.init_product_, m.init_gate_
    assert isinstance(prod, ProductTaskMP) and isinstance(gate, GaussianGate)
    np.testing.assert_allclose(m.expert_means(X), prod.expert_means(X), atol=1e-10)
    np.testing.assert_allclose(m.expert_log_prob(X, W), prod.expert_log_prob(X, W), atol=1e-8)
    np.testing.assert_allclose(m.log_gating_proba(X), gate.log_pair_proba(X), atol=1e-9)
    np.testing.assert_array_equal(m.predict_pair(X), gate.choose(X))
    # without the expert regulariser and the gate priors (the gate's jitter prior and our Wishart one
    # differ) the initial objective is the re-learned gate's own one
    m_noreg = fit(X, W, max_iter=0, reg=0.0, wishart_scale=0.0, gate_kwargs={"reg_covar": 0.0})
    assert m_noreg.log_likelihood_history_[0] == pytest.approx(m_noreg.init_gate_.lower_bound_, rel=1e-10)
    assert m.log_likelihood_history_[0] < m_noreg.log_likelihood_history_[0]  # -reg/2 tr P < 0
    assert m.n_iter_ == 0 and len(m.mstep_history_) == 0
    # passing the same product + gate as init gives the same model
    m2 = ProductOfMixtures((2, 2), max_iter=0, pca=None).fit(X, W, init=(prod, gate))
    np.testing.assert_allclose(m2.expert_means(X), m.expert_means(X), atol=1e-12)


def test_initialization_copy_matches_max_iter_zero(convex_model, problem):
    X, W, _ = problem
    init = convex_model.initialization()
    m0 = fit(X, W, max_iter=0)
    np.testing.assert_allclose(init.expert_means(X), m0.expert_means(X), atol=1e-10)
    np.testing.assert_allclose(init.log_gating_proba(X), m0.log_gating_proba(X), atol=1e-10)
    assert init is not convex_model
    assert not np.allclose(convex_model.expert_means(X), init.expert_means(X))


def test_beta_dependence_of_split_initialisation(convex_model):
    dep = convex_model.initialization().beta_dependence()
    np.testing.assert_allclose(dep["share"][0], [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(dep["share"][1], [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(dep["info_share"][0], [1.0, 0.0], atol=1e-12)
    assert dep["beta"][0].shape == (2, 2)
    learned = convex_model.beta_dependence()
    for s in range(2):
        assert learned["share"][s].sum() == pytest.approx(1.0)


# ------------------------------------------------------------------------------ EM
def test_objective_never_decreases_and_matches_brute_force(convex_model, problem):
    X, W, _ = problem
    m = convex_model
    h = m.log_likelihood_history_
    assert len(h) == m.n_iter_ + 1 >= 3
    assert np.all(np.diff(h) >= -1e-9 * np.abs(h[1:]))
    assert h[-1] > h[0] + 1e-3  # learning did something
    assert m.lower_bound_ == pytest.approx(brute_objective(m, X, W), rel=1e-9)
    for rec in m.mstep_history_:
        assert rec["l2_after"] >= rec["l2_before"]
        assert rec["accepted"] in (True, False)
    assert m.iteration_times_.shape == (m.n_iter_,) and np.all(m.iteration_times_ > 0)
    # the mean conditional log-likelihood history ends at score() on the training data
    assert m.conditional_log_likelihood_history_[-1] == pytest.approx(m.score(X, W), rel=1e-10)


def test_objective_never_decreases_with_a_truncated_local_solver(problem):
    # generalised EM: a few L-BFGS-B iterations per M-step (accepted only if l2 rises) is still monotone
    X, W, _ = problem
    m = fit(X, W, solver="lbfgs", max_iter=3, mstep_options={"max_iter": 20})
    h = m.log_likelihood_history_
    assert np.all(np.diff(h) >= -1e-9 * np.abs(h[1:])) and h[-1] > h[0]
    assert all(r["l2_after"] >= r["l2_before"] for r in m.mstep_history_)
    assert m.lower_bound_ == pytest.approx(brute_objective(m, X, W), rel=1e-9)


@pytest.fixture(scope="module")
def convex_one(problem):
    X, W, _ = problem
    return fit(X, W, solver="convex", max_iter=1)


def test_cholesky_solver_runs_em_and_convex_is_at_least_as_good(problem, convex_one):
    X, W, _ = problem
    mc = convex_one
    mh = fit(X, W, solver="cholesky", max_iter=1)
    rc, rh = mc.mstep_history_[0], mh.mstep_history_[0]
    # same start, same gamma: same l2 before the step
    assert rc["l2_before"] == pytest.approx(rh["l2_before"], rel=1e-12)
    assert rh["accepted"] and rc["accepted"]
    # convex is the global optimum at this gamma; cholesky is a local solver from a good start
    assert rc["l2_after"] >= rh["l2_after"] - 1e-6 * abs(rc["l2_after"])
    assert rh["l2_after"] == pytest.approx(rc["l2_after"], rel=1e-2)
    assert len(rh["l2_trace"]) > 0
    assert mh.log_likelihood_history_[1] >= mh.log_likelihood_history_[0]


def test_deterministic_under_seed(convex_one, convex_model):
    # a separate 1-iteration fit reproduces the first iteration of the 4-iteration fit exactly
    np.testing.assert_array_equal(convex_one.log_likelihood_history_, convex_model.log_likelihood_history_[:2])
    assert convex_one.mstep_history_[0]["l2_after"] == convex_model.mstep_history_[0]["l2_after"]


# ------------------------------------------------------------------------------ PCA
def test_pca_rank_round_trip_is_lossless():
    rng = np.random.default_rng(3)
    n, dw, r = 150, 12, 4
    X = rng.uniform(-1, 1, (n, 2))
    basis = np.linalg.qr(rng.normal(size=(dw, r)))[0]  # (dw, r) orthonormal
    coeff = np.column_stack([np.abs(X[:, 0]), X[:, 1] ** 2, X[:, 0] * X[:, 1], np.sin(3 * X[:, 1])])
    offset = rng.normal(size=dw)
    W = coeff @ basis.T + offset  # rank-r affine data in dw dimensions
    m = fit(X, W, pca="rank", max_iter=1)
    assert m.n_dims_ == r and m.pca_components_.shape == (dw, r)
    assert m.pca_reconstruction_error_ < 1e-12
    # every prediction and pair mean lies in the data's affine subspace
    means = m.expert_means(X[:20])  # (20, P, dw)
    assert means.shape == (20, 4, dw)
    resid = (means - offset) - (means - offset) @ basis @ basis.T
    assert np.max(np.abs(resid)) < 1e-9
    np.testing.assert_allclose(m.predict(X[:20]), m.pair_means(X[:20], m.predict_pair(X[:20])))
    # pca=int with the same count is the same model
    m_int = fit(X, W, pca=r, max_iter=1)
    np.testing.assert_allclose(m_int.expert_means(X[:20]), means, atol=1e-8)
    # fewer components lose exactly the discarded singular values' share
    m2 = fit(X, W, pca=2, max_iter=0)
    s = m2.pca_singular_values_
    assert m2.pca_reconstruction_error_ == pytest.approx(np.sqrt((s[2:] ** 2).sum() / (s**2).sum()), rel=1e-9)


# ------------------------------------------------------------------------------ gates
def test_gates_from_gates_module_work_on_the_model(convex_model, problem):
    X, W, A = problem
    m = convex_model

    def error_fn(Wp, Xc):  # squared distance to the noise-free weights, (n, P)
        return np.sum((Wp - target(Xc, A)[:, None, :]) ** 2, axis=-1)

    labels, E = best_pairs(m, X=X, error_fn=error_fn, return_errors=True)
    np.testing.assert_allclose(E, error_fn(m.expert_means(X), X))
    gauss = GaussianGate().fit(m, X, W)
    knn = KNNGate().fit(m, X, errors=E)
    oracle = OracleGate(error_fn=error_fn).fit(m, X)
    rows = np.arange(N)
    e_oracle = E[rows, m.predict_pair(X, oracle)]
    np.testing.assert_allclose(e_oracle, E.min(axis=1))
    for gate in (gauss, knn, None):
        pred = m.predict(X, gate)
        e = np.sum((pred - target(X, A)) ** 2, axis=1)
        assert np.all(e >= e_oracle - 1e-12)
    np.testing.assert_array_equal(m.predict_pair(X, knn), labels)  # 1-NN on its training points
    assert m.pair_means(X[:5], np.zeros((5, 3), dtype=int)).shape == (5, 3, P_DIM)


# ------------------------------------------------------------------------------ bad input
def test_bad_inputs_raise_clear_errors(problem):
    X, W, _ = problem
    Xn = X.copy()
    Xn[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ProductOfMixtures().fit(Xn, W)
    Wn = W.copy()
    Wn[0, 0] = np.inf
    with pytest.raises(ValueError, match="infinity|NaN or inf"):
        ProductOfMixtures().fit(X, Wn)
    with pytest.raises(ValueError, match="same number of rows|inconsistent numbers of samples"):
        ProductOfMixtures().fit(X, W[:-1])
    with pytest.raises(ValueError, match="solver"):
        ProductOfMixtures(solver="fmincon").fit(X, W)
    with pytest.raises(ValueError, match="n_components"):
        ProductOfMixtures(n_components=(2, 2, 2)).fit(X, W)
    with pytest.raises(TypeError, match="n_components"):
        ProductOfMixtures(n_components=2.5).fit(X, W)
    with pytest.raises(ValueError, match="pca"):
        ProductOfMixtures(pca="full").fit(X, W)
    with pytest.raises(ValueError, match="pca"):
        ProductOfMixtures(pca=0).fit(X, W)
    with pytest.raises(ValueError, match="dx >= 2"):
        ProductOfMixtures().fit(X[:, :1], W)
    with pytest.raises(TypeError, match="ProductTaskMP"):
        ProductOfMixtures().fit(X, W, init="naive")


def test_non_pd_start_raises(problem):
    X, W, _ = problem
    prod = ProductTaskMP.fit_split(X, W, n_components=[2, 2], split=[[0], [1]], random_state=0)
    bad = prod.factors_[0].expert_covariances_.copy()
    bad[1] = -np.eye(P_DIM)
    prod.factors_[0].expert_covariances_ = bad
    with pytest.raises(ValueError, match="positive definite"):
        ProductOfMixtures((2, 2), max_iter=1, pca=None).fit(X, W, init=prod)


def test_solver_failure_keeps_previous_experts(problem, monkeypatch):
    X, W, _ = problem
    start = fit(X, W, max_iter=0)

    def nan_solution(stats, reg, eps, **kw):  # a "successful" solve that returns garbage
        n_i, n_j, p, d = stats.shape
        nanp = np.full((n_i, p, p), np.nan)
        return (nanp, np.zeros((n_i, p, d)), np.full((n_j, p, p), np.nan), np.zeros((n_j, p, d))), "fake", {}

    def reported_failure(stats, reg, eps, **kw):  # the solver says it failed
        return None, "clarabel: kFailed (fake)", {}

    for fake in (reported_failure, nan_solution):
        monkeypatch.setattr(expert_mstep, "_solve_convex_drake", fake)
        monkeypatch.setattr(expert_mstep, "_solve_convex_newton", fake)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = fit(X, W, max_iter=2)
        assert not any(r["accepted"] for r in m.mstep_history_)
        np.testing.assert_array_equal(m.experts_.betas1, start.experts_.betas1)
        np.testing.assert_array_equal(m.experts_.covs2, start.experts_.covs2)
        assert np.all(np.isfinite(m.pair_betas_)) and np.all(np.isfinite(m.gate_covariances_))
        assert np.all(np.diff(m.log_likelihood_history_) >= -1e-12)

    def raising(*a, **k):
        raise RuntimeError("no SDP solver available")

    monkeypatch.setattr(expert_learning, "solve_expert_mstep", raising)
    with pytest.warns(RuntimeWarning, match="keeping the previous experts"):
        m = ProductOfMixtures((2, 2), max_iter=1, random_state=0, pca=None).fit(X, W)
    assert m.mstep_history_[0]["accepted"] is False
    np.testing.assert_array_equal(m.experts_.betas2, start.experts_.betas2)


def test_methods_check_their_inputs(convex_model, problem):
    X, W, _ = problem
    m = convex_model
    with pytest.raises(ValueError, match="expecting 2 features"):
        m.predict(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        m.predict(np.full((2, 2), np.nan))
    with pytest.raises(ValueError, match="pairs must lie"):
        m.pair_means(X[:2], np.array([0, 9]))
    with pytest.raises(ValueError, match="W must have shape"):
        m.log_likelihood(X[:2], W[:2, :3])
    with pytest.raises(TypeError, match="choose"):
        m.predict(X[:2], gate=object())
    from sklearn.exceptions import NotFittedError

    with pytest.raises(NotFittedError):
        ProductOfMixtures().predict(X)


# ------------------------------------------------------------------------------ Task1 (slow)
@pytest.mark.slow
def test_task1_learned_best_pair_not_worse_than_initialisation():
    from taskmp_drake.demos import generate_demos
    from taskmp_drake.gates import pair_errors

    ds = generate_demos("task1", 600, seed=0, progress=False)
    Xtr, Wtr, Xte = ds.X[:500], ds.W[:500], ds.X[500:]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = ProductOfMixtures((3, 3), solver="convex", max_iter=3, pca=10, random_state=0).fit(Xtr, Wtr)
    h = model.log_likelihood_history_
    assert np.all(np.diff(h) >= -1e-9 * np.abs(h[1:]))
    oracle = {}
    for name, m in (("init", model.initialization()), ("learned", model)):
        E = pair_errors(m, Xte, ds.task, ds.basis, criterion="task")
        oracle[name] = E.min(axis=1).mean()
    assert oracle["learned"] <= oracle["init"] + 0.02, oracle


# ------------------------------------------------------------------ shared EM driver, priors, memory
def test_em_runs_on_the_shared_driver(problem):
    X, W, _ = problem
    assert issubclass(ProductOfMixtures, EMMixture)
    with pytest.warns(ConvergenceWarning):
        m = ProductOfMixtures((2, 2), max_iter=1, tol=0.0, pca=None, random_state=0).fit(X, y=W)
    assert len(m.log_likelihood_history_) == 2 == len(m.q_history_) == len(m.conditional_log_likelihood_history_)
    assert len(m.mstep_history_) == 1 and m.iteration_times_.shape == (1,)
    assert not m.converged_ and m.n_iter_ == 1


def test_wishart_scale_is_the_gate_prior_and_reg_covar_is_not(problem):
    X, W, _ = problem
    a = fit(X, W, max_iter=1, wishart_scale=1e-6, reg_covar=1e-6)
    b = fit(X, W, max_iter=1, wishart_scale=1e-1, reg_covar=1e-6)
    n, P = len(X), a.n_experts
    assert b._c == pytest.approx(1e-1 * n / P)
    # same initialisation (reg_covar), different gate prior after the first gate M-step
    np.testing.assert_array_equal(a.initial_gate_params_[2], b.initial_gate_params_[2])
    assert not np.allclose(a.gate_covariances_, b.gate_covariances_)
    assert b.log_likelihood_history_[-1] == pytest.approx(brute_objective(b, X, W), rel=1e-9)


def test_full_dimension_refused_before_fitting():
    rng = np.random.default_rng(0)
    X, W = rng.normal(size=(40, 2)), rng.normal(size=(40, 200))
    with pytest.raises(ValueError, match="memory"):
        ProductOfMixtures((2, 2), solver="cholesky", pca=None, low_rank=False, max_iter=1).fit(X, W)


# ------------------------------------------------------------------------------ span fit
@pytest.fixture(scope="module")
def span_problem():
    """Deterministic weights of rank 2 (centred) in 6 dimensions, with an offset off the span."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(2, 6))
    X = rng.uniform(-1, 1, (60, 2))
    return X, target(X, A) + rng.normal(size=6)


def test_span_fit_equals_the_unprojected_fit(span_problem):
    X, W = span_problem
    kw = {"solver": "convex", "max_iter": 3, "reg": 1e-3, "reg_covar": 2e-3, "pca": None}
    span = fit(X, W, **kw)
    full = fit(X, W, low_rank=False, **kw)
    assert span.n_dims_ == 2 and span.null_variance_ == 1e-3 and span.pca_reconstruction_error_ < 1e-12
    assert full.n_dims_ == 6 and full.null_variance_ is None
    np.testing.assert_allclose(span.log_likelihood_history_, full.log_likelihood_history_, rtol=1e-6)
    np.testing.assert_allclose(span.conditional_log_likelihood_history_,
                               full.conditional_log_likelihood_history_, rtol=1e-6)
    np.testing.assert_allclose(span.weights_, full.weights_, atol=1e-6)
    for a, b in zip(span.full_pair_gaussians(), full.full_pair_gaussians()):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6 * np.abs(b).max())
    np.testing.assert_allclose(span.log_likelihood(X, W), full.log_likelihood(X, W), rtol=1e-5)
    np.testing.assert_allclose(span.predict(X), full.predict(X), atol=1e-6)
    # the mapped-back factors are a valid split of the same pairs
    betas, covs = ExpertParams_pairs(span.full_experts())
    np.testing.assert_allclose(betas, span.full_pair_gaussians()[0], atol=1e-9)
    np.testing.assert_allclose(covs, span.full_pair_gaussians()[1], atol=1e-12)


def ExpertParams_pairs(params):
    b, c = params.pair_gaussians()
    return b.reshape(-1, *b.shape[2:]), c.reshape(-1, *c.shape[2:])


def test_span_fit_full_space_density_against_scipy(span_problem):
    X, W = span_problem
    m = fit(X, W, solver="convex", max_iter=1, reg=1e-3, reg_covar=2e-3)
    betas, covs = m.full_pair_gaussians()
    Xb = np.hstack([X[:5], np.ones((5, 1))])
    Wq = W[:5] + 1e-2 * np.random.default_rng(0).normal(size=(5, W.shape[1]))  # off the span too
    want = np.array([[multivariate_normal(Xb[n] @ betas[k].T, covs[k]).logpdf(Wq[n])
                      for k in range(m.n_experts)] for n in range(5)])
    np.testing.assert_allclose(m.expert_log_prob(X[:5], Wq), want, rtol=1e-9)
    with pytest.raises(ValueError, match="pca"):
        fit(X, W, solver="convex", max_iter=0, pca=2).full_experts()
