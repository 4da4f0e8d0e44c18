"""Tests of taskmp_drake.taskmp.TaskMP against independent computations."""

# Independent references: scipy.stats densities, np.linalg closed forms, brute-force loops.

import json
import warnings

import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal as mvn
from sklearn.base import clone
from sklearn.exceptions import ConvergenceWarning, NotFittedError

from taskmp_drake.taskmp import FORMAT_NAME, TaskMP

# ----------------------------------------------------------------------------------------------
# data
# ----------------------------------------------------------------------------------------------
TRUE_K = 3


def true_model():
    """A known mixture of linear experts in dx = 2, dw = 3 with well-separated Gaussian gates."""
    rng = np.random.RandomState(123)
    means = np.array([[-4.0, 0.0], [4.0, 0.0], [0.0, 5.0]])
    gate_covs = np.array([np.eye(2) * 0.5, np.diag([0.7, 0.3]), np.eye(2) * 0.4])
    weights = np.array([0.3, 0.3, 0.4])
    betas = rng.normal(0.0, 1.5, size=(TRUE_K, 3, 3))  # (K, dw, dx+1), bias last
    covs = []
    for _ in range(TRUE_K):
        A = rng.normal(size=(3, 3)) * 0.15
        covs.append(A @ A.T + 0.02 * np.eye(3))
    return weights, means, gate_covs, betas, np.array(covs)


def sample_true(n, seed):
    weights, means, gate_covs, betas, covs = true_model()
    rng = np.random.RandomState(seed)
    k = rng.choice(TRUE_K, size=n, p=weights)
    X = np.empty((n, 2))
    noise = np.empty((n, 3))
    for j in range(TRUE_K):
        idx = np.flatnonzero(k == j)
        X[idx] = rng.multivariate_normal(means[j], gate_covs[j], size=idx.size)
        noise[idx] = rng.multivariate_normal(np.zeros(3), covs[j], size=idx.size)
    Xb = np.hstack([X, np.ones((n, 1))])
    W = np.einsum("ndi,ni->nd", betas[k], Xb) + noise
    return X, W, k


def true_log_p(X, W):
    """log p(w|x) of the true model, with scipy.stats."""
    weights, means, gate_covs, betas, covs = true_model()
    Xb = np.hstack([X, np.ones((len(X), 1))])
    lg = np.column_stack(
        [np.log(weights[j]) + mvn(means[j], gate_covs[j]).logpdf(X) for j in range(TRUE_K)]
    )
    lg -= logsumexp(lg, axis=1, keepdims=True)
    le = np.column_stack(
        [mvn(np.zeros(3), covs[j]).logpdf(W - Xb @ betas[j].T) for j in range(TRUE_K)]
    )
    return logsumexp(lg + le, axis=1), np.argmax(lg, axis=1)


def deterministic_data(n=300, dw=30, seed=0):
    """W a smooth nonlinear function of X spanning only 5 of dw dimensions (like min-norm demos)."""
    rng = np.random.RandomState(seed)
    X = rng.uniform(-1.0, 1.0, size=(n, 3))
    F = np.column_stack(
        [
            np.sin(2 * X[:, 0]),
            np.cos(3 * X[:, 1]) * X[:, 2],
            X[:, 0] * X[:, 1],
            np.tanh(4 * X[:, 2]),
            X[:, 0] ** 2,
        ]
    )
    return X, F @ rng.normal(size=(5, dw))


def brute_objective(model, X, W):
    """The documented per-sample regularised objective, computed independently (scipy, inv)."""
    n = len(X)
    K = model.n_components_
    dx = X.shape[1]
    r, A = model.reg_covar, model.ridge
    Xb = np.hstack([X, np.ones((n, 1))])
    D = np.diag(np.r_[np.ones(dx), 0.0])
    lj = np.empty((n, K))
    ridge_prior = 0.0
    for k in range(K):
        G, S, b = model.gate_covariances_[k], model.expert_covariances_[k], model.betas_[k]
        Pg, Pe = np.linalg.inv(G), np.linalg.inv(S)
        lj[:, k] = (
            np.log(model.weights_[k])
            + mvn(model.gate_means_[k], G).logpdf(X)
            - 0.5 * r * np.trace(Pg)
            + np.array([mvn(b @ xb, S).logpdf(w) for xb, w in zip(Xb, W)])
            - 0.5 * r * np.trace(Pe)
        )
        ridge_prior -= 0.5 * A * np.trace(Pe @ b @ D @ b.T)
    return (logsumexp(lj, axis=1).sum() + ridge_prior) / n


@pytest.fixture(scope="module")
def synthetic():
    X, W, k = sample_true(1500, seed=1)
    Xt, Wt, kt = sample_true(500, seed=2)
    return X, W, Xt, Wt


@pytest.fixture(scope="module")
def fitted(synthetic):
    X, W, _, _ = synthetic
    return TaskMP(n_components=TRUE_K, n_init=3, random_state=0).fit(X, W)


# ----------------------------------------------------------------------------------------------
# EM objective
# ----------------------------------------------------------------------------------------------
def _assert_monotone(history):
    history = np.asarray(history)
    scale = max(1.0, np.max(np.abs(history)))
    steps = np.diff(history)
    assert steps.min() >= -1e-11 * scale, f"objective decreased by {-steps.min():.3e}"


@pytest.mark.parametrize("K", [4, 8])
def test_objective_monotone_synthetic(synthetic, K):
    X, W, _, _ = synthetic
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m = TaskMP(n_components=K, tol=0.0, max_iter=60, random_state=3).fit(X[:600], W[:600])
    h = m.log_likelihood_history_
    assert len(h) == m.n_iter_ + 1 == 61
    assert h[-1] > h[0] + 1e-3  # EM actually moved, so monotonicity is not vacuous
    _assert_monotone(h)


@pytest.mark.parametrize("K", [3, 6])
def test_objective_monotone_rank_deficient(K):
    X, W = deterministic_data()
    assert np.linalg.matrix_rank(W - W.mean(0)) == 5  # W spans 5 of 30 dimensions
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m = TaskMP(n_components=K, tol=0.0, max_iter=60, random_state=1).fit(X, W)
    h = m.log_likelihood_history_
    assert np.all(np.isfinite(h))
    assert h[-1] > h[0]
    _assert_monotone(h)


def test_tracked_objective_is_the_documented_map_objective():
    X, W = deterministic_data(n=120, dw=8, seed=4)
    m = TaskMP(n_components=3, max_iter=15, tol=0.0, random_state=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m.fit(X, W)
    expected = brute_objective(m, X, W)
    assert m.lower_bound_ == pytest.approx(expected, rel=1e-10, abs=1e-9)
    assert m.objective(X, W) == pytest.approx(expected, rel=1e-10, abs=1e-9)


def test_complete_data_q_matches_eq26_brute_force(fitted, synthetic):
    X, W, _, _ = synthetic
    X, W = X[:200], W[:200]
    Xb = np.hstack([X, np.ones((len(X), 1))])
    K = fitted.n_components_
    lg = np.column_stack(
        [
            np.log(fitted.weights_[k])
            + mvn(fitted.gate_means_[k], fitted.gate_covariances_[k]).logpdf(X)
            for k in range(K)
        ]
    )
    log_cond_gate = lg - logsumexp(lg, axis=1, keepdims=True)
    le = np.column_stack(
        [
            mvn(np.zeros(3), fitted.expert_covariances_[k]).logpdf(W - Xb @ fitted.betas_[k].T)
            for k in range(K)
        ]
    )
    gamma = np.exp(log_cond_gate + le - logsumexp(log_cond_gate + le, axis=1, keepdims=True))
    q = np.sum(gamma * (log_cond_gate + le)) / len(X)
    assert fitted.complete_data_q(X, W) == pytest.approx(q, rel=1e-10)
    assert fitted.q_history_[-1] == pytest.approx(fitted.complete_data_q(*synthetic[:2]), rel=1e-10)


# ----------------------------------------------------------------------------------------------
# recovery of a known mixture
# ----------------------------------------------------------------------------------------------
def test_recovers_known_mixture(fitted, synthetic):
    _, _, Xt, Wt = synthetic
    true_lp, true_k = true_log_p(Xt, Wt)
    assert fitted.n_components_ == TRUE_K
    assert abs(fitted.score(Xt, Wt) - true_lp.mean()) < 0.05
    _, _, _, betas, covs = true_model()
    Xtb = np.hstack([Xt, np.ones((len(Xt), 1))])
    true_mean = np.einsum("ndi,ni->nd", betas[true_k], Xtb)
    err = fitted.predict(Xt) - true_mean
    noise_sd = np.sqrt(np.mean([np.trace(c) / 3 for c in covs]))
    assert np.sqrt(np.mean(err**2)) < 0.1 * noise_sd
    # with well separated gates the mixture mean is the best expert's mean almost everywhere
    assert np.median(np.abs(fitted.predict_mixture_mean(Xt) - true_mean)) < 0.1 * noise_sd


def test_sample_matches_model_moments(fitted):
    x = np.array([[4.0, 0.0]])  # deep inside one gate
    S = fitted.sample(np.repeat(x, 4000, axis=0), random_state=0)
    k = fitted.predict_expert(x)[0]
    np.testing.assert_allclose(S.mean(0), fitted.predict(x)[0], atol=0.02)
    np.testing.assert_allclose(np.cov(S.T), fitted.expert_covariances_[k], atol=0.01)
    # deterministic under random_state
    np.testing.assert_array_equal(
        fitted.sample(x, random_state=5), fitted.sample(x, random_state=5)
    )


# ----------------------------------------------------------------------------------------------
# closed forms
# ----------------------------------------------------------------------------------------------
def test_single_component_is_ridge_regression_and_one_gaussian():
    rng = np.random.RandomState(7)
    n, dx, dw = 80, 3, 4
    X = rng.normal(size=(n, dx)) * [1.0, 3.0, 0.2] + [2.0, -1.0, 0.5]
    W = np.sin(X) @ rng.normal(size=(dx, dw)) + 0.1 * rng.normal(size=(n, dw))
    ridge, reg = 0.7, 1e-3
    m = TaskMP(n_components=1, ridge=ridge, reg_covar=reg, random_state=0).fit(X, W)
    Xb = np.hstack([X, np.ones((n, 1))])
    D = np.diag([1.0, 1.0, 1.0, 0.0])  # bias not penalised
    beta = np.linalg.solve(Xb.T @ Xb + ridge * D, Xb.T @ W).T
    np.testing.assert_allclose(m.betas_[0], beta, rtol=1e-10, atol=1e-12)
    # also against lstsq of the augmented system [Xb; sqrt(A) D] beta^T = [W; 0]
    aug = np.vstack([Xb, np.sqrt(ridge) * D[:dx]])
    beta_ls = np.linalg.lstsq(aug, np.vstack([W, np.zeros((dx, dw))]), rcond=None)[0].T
    np.testing.assert_allclose(m.betas_[0], beta_ls, rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(m.gate_means_[0], X.mean(0), rtol=1e-12)
    np.testing.assert_allclose(
        m.gate_covariances_[0], np.cov(X.T, bias=True) + reg * np.eye(dx), rtol=1e-10
    )
    R = W - Xb @ beta.T
    bd = beta[:, :dx]
    expected = (R.T @ R + ridge * bd @ bd.T) / n + reg * np.eye(dw)
    np.testing.assert_allclose(m.expert_covariances_[0], expected, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(m.weights_, [1.0])
    assert m.converged_ and m.n_iter_ == 1  # the second E-step finds the same objective
    np.testing.assert_allclose(m.gating_proba(X), 1.0)


def test_bias_is_not_penalised_translation_equivariance():
    X, W = deterministic_data(n=150, dw=6, seed=2)
    W = W + 0.05 * np.random.RandomState(0).normal(size=W.shape)
    shift = np.linspace(-3, 3, W.shape[1])
    kw = dict(n_components=3, ridge=0.5, random_state=0, max_iter=30)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        a = TaskMP(**kw).fit(X, W)
        b = TaskMP(**kw).fit(X, W + shift)
    np.testing.assert_allclose(b.predict(X), a.predict(X) + shift, atol=1e-7)
    np.testing.assert_allclose(b.betas_[:, :, :-1], a.betas_[:, :, :-1], atol=1e-7)
    np.testing.assert_allclose(b.expert_covariances_, a.expert_covariances_, atol=1e-9)


# ----------------------------------------------------------------------------------------------
# densities and gates against brute force
# ----------------------------------------------------------------------------------------------
def test_log_likelihood_and_gating_brute_force(fitted, synthetic):
    _, _, Xt, Wt = synthetic
    Xt, Wt = Xt[:100], Wt[:100]
    K = fitted.n_components_
    Xb = np.hstack([Xt, np.ones((len(Xt), 1))])
    expected = np.empty(len(Xt))
    gates = np.empty((len(Xt), K))
    for i, (x, xb, w) in enumerate(zip(Xt, Xb, Wt)):
        g = np.array(
            [
                fitted.weights_[k] * mvn(fitted.gate_means_[k], fitted.gate_covariances_[k]).pdf(x)
                for k in range(K)
            ]
        )
        gates[i] = g / g.sum()
        dens = [mvn(fitted.betas_[k] @ xb, fitted.expert_covariances_[k]).pdf(w) for k in range(K)]
        expected[i] = np.log(np.dot(gates[i], dens))
    np.testing.assert_allclose(fitted.log_likelihood(Xt, Wt), expected, rtol=1e-9)
    assert fitted.score(Xt, Wt) == pytest.approx(expected.mean(), rel=1e-9)
    np.testing.assert_allclose(fitted.gating_proba(Xt), gates, rtol=1e-8, atol=1e-300)
    np.testing.assert_allclose(fitted.gating_proba(Xt).sum(1), 1.0, rtol=1e-12)
    np.testing.assert_array_equal(fitted.predict_expert(Xt), np.argmax(gates, axis=1))
    means = fitted.expert_means(Xt)
    assert means.shape == (len(Xt), K, 3)
    np.testing.assert_allclose(means[5, 2], fitted.betas_[2] @ Xb[5], rtol=1e-12)
    np.testing.assert_allclose(
        fitted.predict_mixture_mean(Xt),
        np.einsum("nk,nkd->nd", gates, means),
        rtol=1e-7,
        atol=1e-10,
    )


def test_gating_stays_normalised_far_away(fitted):
    # exp of the unnormalised gate underflows here; log-space normalisation must not
    X = np.array([[1e3, -1e3], [0.0, 400.0]])
    g = fitted.gating_proba(X)
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g.sum(1), 1.0)
    assert np.all(np.isfinite(fitted.log_gating_proba(X)))


# ----------------------------------------------------------------------------------------------
# degenerate data
# ----------------------------------------------------------------------------------------------
def test_duplicates_and_k_near_n_drop_empty_components():
    rng = np.random.RandomState(0)
    base_x = rng.normal(size=(6, 2))
    X = np.repeat(base_x, 4, axis=0)  # 24 points, 6 distinct
    W = np.repeat(rng.normal(size=(6, 5)), 4, axis=0)
    with pytest.warns(UserWarning, match="dropped"):
        m = TaskMP(n_components=10, random_state=0).fit(X, W)
    assert m.n_components_ <= 6
    assert m.weights_.shape == (m.n_components_,)
    assert m.betas_.shape == (m.n_components_, 5, 3)
    assert np.isfinite(m.score(X, W))
    _assert_monotone(m.log_likelihood_history_)


def test_k_equal_n_and_constant_outputs():
    rng = np.random.RandomState(1)
    X = rng.normal(size=(12, 2))
    W = np.column_stack([np.zeros(12), X[:, 0], np.ones(12)])  # constant + collinear columns
    m = TaskMP(n_components=12, random_state=0).fit(X, W)
    assert np.isfinite(m.score(X, W))
    np.testing.assert_allclose(m.predict(X), W, atol=1e-4)
    assert np.all(np.linalg.eigvalsh(m.expert_covariances_) > 0)


def test_zero_reg_covar_on_singular_data_raises_clearly():
    X, W = deterministic_data(n=40, dw=10)
    with pytest.raises(ValueError, match="not positive definite"):
        TaskMP(n_components=2, reg_covar=0.0, random_state=0).fit(X, W)


# ----------------------------------------------------------------------------------------------
# estimator conventions
# ----------------------------------------------------------------------------------------------
def test_determinism_and_restarts(synthetic):
    X, W, _, _ = synthetic
    X, W = X[:400], W[:400]
    kw = dict(n_components=5, max_iter=40, random_state=11)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        a = TaskMP(**kw).fit(X, W)
        b = TaskMP(**kw).fit(X, W)
        c = TaskMP(n_init=4, **kw).fit(X, W)
    keys = ("weights_", "gate_means_", "betas_", "expert_covariances_", "log_likelihood_history_")
    for key in keys:
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
    # n_init=4 draws the same first seed, so its best run is at least as good
    assert c.lower_bound_ >= a.lower_bound_ - 1e-12


def test_convergence_flags_and_warning(synthetic):
    X, W, _, _ = synthetic
    with pytest.warns(ConvergenceWarning):
        m = TaskMP(n_components=4, max_iter=2, tol=0.0, random_state=0).fit(X[:300], W[:300])
    assert not m.converged_ and m.n_iter_ == 2
    m = TaskMP(n_components=3, random_state=0, tol=1e-3).fit(X[:300], W[:300])
    assert m.converged_ and m.n_iter_ < 200
    assert abs(m.log_likelihood_history_[-1] - m.log_likelihood_history_[-2]) < 1e-3


def test_sklearn_params_and_attributes(fitted):
    params = fitted.get_params()
    assert params["n_components"] == TRUE_K and params["n_init"] == 3
    c = clone(fitted).set_params(n_components=2)
    assert c.n_components == 2 and not hasattr(c, "betas_")
    assert fitted.n_features_in_ == 2 and fitted.n_outputs_ == 3
    assert fitted.gate_covariances_.shape == (3, 2, 2)
    assert fitted.expert_covariances_.shape == (3, 3, 3)
    np.testing.assert_allclose(fitted.weights_.sum(), 1.0)


# ----------------------------------------------------------------------------------------------
# save / load
# ----------------------------------------------------------------------------------------------
def test_save_load_round_trip(fitted, synthetic, tmp_path):
    _, _, Xt, Wt = synthetic
    path = tmp_path / "model.taskmp"
    fitted.save(path)
    assert path.exists()  # written exactly where asked
    m = TaskMP.load(path)
    np.testing.assert_array_equal(m.predict(Xt), fitted.predict(Xt))
    np.testing.assert_array_equal(m.log_likelihood(Xt, Wt), fitted.log_likelihood(Xt, Wt))
    np.testing.assert_array_equal(m.gating_proba(Xt), fitted.gating_proba(Xt))
    assert m.get_params() == fitted.get_params()
    assert m.converged_ == fitted.converged_ and m.n_iter_ == fitted.n_iter_
    np.testing.assert_array_equal(m.log_likelihood_history_, fitted.log_likelihood_history_)


def _rewrite_header(src, dst, **changes):
    with np.load(src, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    header = json.loads(str(arrays["header"][()]))
    header.update(changes)
    arrays["header"] = np.array(json.dumps(header))
    with open(dst, "wb") as fh:
        np.savez(fh, **arrays)


def test_load_rejects_other_files(fitted, tmp_path):
    good = tmp_path / "good.npz"
    fitted.save(good)
    bad_version = tmp_path / "v2.npz"
    _rewrite_header(good, bad_version, version=2)
    with pytest.raises(ValueError, match="version 2"):
        TaskMP.load(bad_version)
    other = tmp_path / "other.npz"
    _rewrite_header(good, other, format="taskmp_drake.ProMP")
    with pytest.raises(ValueError, match="expected format"):
        TaskMP.load(other)
    plain = tmp_path / "plain.npz"
    np.savez(plain, a=np.zeros(3))
    with pytest.raises(ValueError, match="no 'header'"):
        TaskMP.load(plain)
    text = tmp_path / "text.npz"
    text.write_text("hello")
    with pytest.raises(ValueError, match="not a readable"):
        TaskMP.load(text)
    single = tmp_path / "single.npy"
    np.save(single, np.zeros(2))
    with pytest.raises(ValueError, match="single array"):
        TaskMP.load(single)
    assert FORMAT_NAME == "taskmp_drake.TaskMP"


# ----------------------------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------------------------
def test_bad_input(fitted):
    X = np.random.RandomState(0).normal(size=(20, 2))
    W = np.random.RandomState(1).normal(size=(20, 3))
    Xn = X.copy()
    Xn[3, 1] = np.nan
    Wi = W.copy()
    Wi[0, 0] = np.inf
    with pytest.raises(ValueError, match="Input X contains NaN"):
        TaskMP(2).fit(Xn, W)
    with pytest.raises(ValueError, match="Input y contains infinity"):
        TaskMP(2).fit(X, Wi)
    with pytest.raises(ValueError, match="inconsistent numbers of samples"):
        TaskMP(2).fit(X, W[:-1])
    with pytest.raises(ValueError, match="n_components must be >= 1"):
        TaskMP(0).fit(X, W)
    with pytest.raises(ValueError, match="n_components must be <= n_samples"):
        TaskMP(21).fit(X, W)
    with pytest.raises(TypeError, match="n_components must be an integer"):
        TaskMP(2.5).fit(X, W)
    with pytest.raises(ValueError, match="ridge"):
        TaskMP(2, ridge=-1.0).fit(X, W)
    with pytest.raises(ValueError, match="reg_covar"):
        TaskMP(2, reg_covar=np.nan).fit(X, W)
    with pytest.raises(ValueError, match="max_iter"):
        TaskMP(2, max_iter=-1).fit(X, W)
    with pytest.raises(ValueError, match="n_init"):
        TaskMP(2, n_init=0).fit(X, W)
    with pytest.raises(ValueError, match="Expected 2D array"):
        TaskMP(2).fit(X[:, 0], W)
    with pytest.raises(NotFittedError):
        TaskMP(2).predict(X)
    with pytest.raises(NotFittedError):
        TaskMP(2).save("never_written.npz")
    with pytest.raises(ValueError, match="X has 3 features, but TaskMP is expecting 2"):
        fitted.predict(np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"has shape \(20, 2\).*3 outputs"):
        fitted.score(X, W[:, :2])
    with pytest.raises(ValueError, match="same number of rows"):
        fitted.log_likelihood(X, W[:5])
    with pytest.raises(ValueError, match="Input X contains NaN"):
        fitted.gating_proba(Xn)
    with pytest.raises(ValueError, match="Expected 2D array"):
        fitted.predict(X[0])


# ----------------------------------------------------------------------------------------------
# real demonstrations (slow: generates or loads cached Task2 demos)
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def task2_demos():
    demos = pytest.importorskip("taskmp_drake.demos")
    evaluation = pytest.importorskip("taskmp_drake.evaluation")
    if not hasattr(demos, "generate_demos") or not hasattr(evaluation, "mse"):
        pytest.skip("taskmp_drake.demos.generate_demos / evaluation.mse not available")
    d = demos.generate_demos("task2", 600, seed=0, n_jobs=1, progress=False)
    return d, evaluation


@pytest.mark.slow
@pytest.mark.parametrize("reg_covar", [1e-6, 1e-2])
def test_objective_monotone_on_task2_demos(task2_demos, reg_covar):
    d, _ = task2_demos
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m = TaskMP(n_components=20, reg_covar=reg_covar, tol=0.0, max_iter=40, random_state=0)
        m.fit(d.X[:500], d.W[:500])
    _assert_monotone(m.log_likelihood_history_)


@pytest.mark.slow
def test_task2_test_cycle_mse_falls_with_k(task2_demos):
    """Sec. 3.5 test cycle on Task2 (500 train / 100 test): the task-space MSE falls with K up to
    50 and reaches the thesis's level (test 2.78e-4 at K = 50), with the studies' model setting."""
    d, evaluation = task2_demos
    X, W, Xt = d.X[:500], d.W[:500], d.X[500:]
    errs = {}
    for K in (1, 5, 20, 50):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            m = TaskMP(n_components=K, reg_covar=3e-2, standardize=True, random_state=0).fit(X, W)
        errs[K] = evaluation.mse(d.task, d.basis, m.predict(Xt), Xt)
    assert errs[1] > errs[5] > errs[20] > errs[50], errs
    assert errs[50] < 0.05 * errs[1], errs
    assert errs[50] <= 2.8e-4, errs


# ----------------------------------------------------------------------------------------------
# scikit-learn conventions beyond the estimator checks (tests/test_sklearn_checks.py)
# ----------------------------------------------------------------------------------------------
def test_one_d_y_is_one_output(synthetic):
    X, W, Xt, _ = synthetic
    a = TaskMP(3, random_state=0).fit(X[:300], W[:300, 0])
    b = TaskMP(3, random_state=0).fit(X[:300], W[:300, :1])
    assert a.n_outputs_ == 1 and a.predict(Xt).shape == (500,) and b.predict(Xt).shape == (500, 1)
    np.testing.assert_allclose(a.predict(Xt), b.predict(Xt)[:, 0], rtol=1e-12)
    np.testing.assert_allclose(a.score(Xt, Wt := Xt[:, 0]), b.score(Xt, Wt[:, None]), rtol=1e-12)


def test_predict_proba_and_score_samples_brute_force(fitted, synthetic):
    _, _, Xt, Wt = synthetic
    np.testing.assert_allclose(fitted.predict_proba(Xt), fitted.gating_proba(Xt))
    np.testing.assert_allclose(fitted.score_samples(Xt, Wt), fitted.log_likelihood(Xt, Wt))
    # without y: log p(x) = log sum_k pi_k N(x | mu_k, G_k), by scipy
    ref = logsumexp(np.column_stack([np.log(w) + mvn(m, c).logpdf(Xt) for w, m, c in zip(
        fitted.weights_, fitted.gate_means_, fitted.gate_covariances_)]), axis=1)
    np.testing.assert_allclose(fitted.score_samples(Xt), ref, rtol=1e-10)


def test_init_params_and_warm_start(synthetic):
    X, W, _, _ = synthetic
    X, W = X[:400], W[:400]
    r = TaskMP(3, init_params="random", random_state=3).fit(X, W)
    r2 = TaskMP(3, init_params="random", random_state=3).fit(X, W)
    np.testing.assert_array_equal(r.betas_, r2.betas_)
    with pytest.raises(ValueError, match="init_params"):
        TaskMP(3, init_params="kmeans++").fit(X, W)
    m = TaskMP(3, tol=1e-8, random_state=0).fit(X, W)
    # refitting from the fitted parameters: already at the optimum, so few iterations and no loss
    m.set_params(warm_start=True)
    before = m.lower_bound_
    m.fit(X, W)
    assert m.n_iter_ <= 3 and m.lower_bound_ >= before - 1e-8
    with pytest.raises(ValueError, match="warm_start"):
        m.set_params(n_components=4).fit(X, W)
    with pytest.raises(ValueError, match="warm_start"):
        m.set_params(n_components=3).fit(X[:, :1], W)


def test_joint_kmeans_init_separates_branches_that_x_alone_mixes():
    # two posture branches over the same x: w = +-(1 + x) v. k-means on x alone splits by x and
    # gives both components points of both branches; on standardised [x, w] each component is
    # one branch from the start (max_iter=0: the initial M-step only)
    rng = np.random.RandomState(0)
    x = rng.uniform(-1, 1, size=(200, 1))
    branch = rng.randint(2, size=200)
    v = rng.normal(size=6)
    W = np.where(branch[:, None] == 1, 1.0, -1.0) * (1 + x) * v + 1e-3 * rng.normal(size=(200, 6))
    kw = dict(n_components=2, max_iter=0, reg_covar=1e-3, standardize=True, random_state=0)
    joint = TaskMP(init_params="kmeans", **kw).fit(x, W)
    only_x = TaskMP(init_params="kmeans_x", **kw).fit(x, W)
    own = np.where(branch[:, None] == 1, 1.0, -1.0) * (1 + x) * v  # the branch's own posture
    err_joint = np.min((joint.expert_means(x) - own[:, None, :]) ** 2, axis=1).sum(1).mean()
    err_x = np.min((only_x.expert_means(x) - own[:, None, :]) ** 2, axis=1).sum(1).mean()
    assert err_joint < 1e-4 < 0.1 < err_x, (err_joint, err_x)
    assert joint.lower_bound_ > only_x.lower_bound_


@pytest.mark.parametrize("standardize", [False, True])
def test_low_rank_projection_is_the_full_fit(standardize):
    X, W = deterministic_data(n=200, dw=30)  # rank 5 of 30 (6 uncentred)
    kw = dict(n_components=4, reg_covar=1e-3, max_iter=30, tol=0.0, random_state=0, standardize=standardize)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        low = TaskMP(low_rank=True, **kw).fit(X, W)
        full = TaskMP(low_rank=False, **kw).fit(X, W)
    assert low.rank_ == 5 and full.rank_ == 30
    for key in ("weights_", "gate_means_", "gate_covariances_", "betas_", "expert_covariances_"):
        np.testing.assert_allclose(getattr(low, key), getattr(full, key), rtol=1e-7, atol=1e-9, err_msg=key)
    np.testing.assert_allclose(low.log_likelihood_history_, full.log_likelihood_history_, rtol=1e-9)
    np.testing.assert_allclose(low.q_history_, full.q_history_, rtol=1e-9)
    if not standardize:  # (with standardize, reg_covar acts in the standardised units)
        np.testing.assert_allclose(low.objective(X, W), low.lower_bound_, rtol=1e-10)
    _assert_monotone(low.log_likelihood_history_)
    with pytest.raises(ValueError, match="low_rank"):
        TaskMP(2, low_rank=2.0).fit(X, W)


# ----------------------------------------------------------------------------------------------
# numerics of hostile input
# ----------------------------------------------------------------------------------------------
def test_complex_input_is_a_type_error(fitted):
    X = np.random.RandomState(0).normal(size=(20, 2))
    W = np.random.RandomState(1).normal(size=(20, 3))
    with pytest.raises(TypeError, match="Complex data not supported: X"):
        TaskMP(2).fit(X + 1e-3j, W)
    with pytest.raises(TypeError, match="Complex data not supported: y"):
        TaskMP(2).fit(X, W.astype(complex))
    with pytest.raises(TypeError, match="Complex"):
        fitted.predict(X.astype(complex))
    with pytest.raises(TypeError, match="Complex"):
        fitted.log_likelihood(X, W * 1j)
    # the package's shared validator (products, gates, ProMPs) refuses complex input the same way
    from taskmp_drake._checks import as_float_array
    from taskmp_drake.gates import as_expert_source

    with pytest.raises(TypeError, match="Complex data not supported: X"):
        as_float_array("X", [1 + 2j, 3])
    with pytest.raises(TypeError, match="Complex"):
        as_expert_source(fitted).expert_means(X.astype(complex))


@pytest.mark.parametrize("standardize", [False, True])
def test_overflowing_scale_is_a_clear_error(standardize):
    rng = np.random.RandomState(0)
    X, W = rng.normal(size=(30, 2)), rng.normal(size=(30, 3))
    with pytest.raises(ValueError, match="overflow"):
        TaskMP(2, standardize=standardize).fit(X * 1e155, W)
    with pytest.raises(ValueError, match="overflow"):
        TaskMP(2, standardize=standardize).fit(X, W * 1e200)
    # large but representable: a finite model with finite predictions
    m = TaskMP(2, standardize=standardize, random_state=0).fit(X * 1e120, W)
    assert np.all(np.isfinite(m.predict(X * 1e120))) and np.isfinite(m.lower_bound_)


def test_fuzzed_non_monotone_cases_are_monotone():
    """Unstandardised x ~ 1e5, duplicated rows, tiny reg_covar: the centred, Jacobi-scaled M-step
    keeps the objective monotone (these cases decreased it by up to 1 nat per sample before)."""
    worst = 0.0
    for seed in (17, 49, 86, 129):
        rng = np.random.RandomState(seed)
        n, dx, dw = rng.randint(10, 60), rng.randint(1, 4), rng.randint(1, 8)
        X = rng.normal(size=(n, dx)) * 10 ** rng.uniform(-3, 5)
        W = rng.normal(size=(n, dw)) * 10 ** rng.uniform(-3, 3)
        idx = rng.randint(0, n, size=n)
        X, W = X[idx] + 5e4, W[idx]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = TaskMP(int(rng.randint(2, 6)), reg_covar=1e-4, tol=0.0, max_iter=50, random_state=seed).fit(X, W)
        _assert_monotone(m.log_likelihood_history_)
        worst = min(worst, float(np.diff(m.log_likelihood_history_).min()))
    assert worst > -1e-9


# ----------------------------------------------------------------------------------------------
# file safety
# ----------------------------------------------------------------------------------------------
def test_save_is_atomic_a_failed_write_keeps_the_old_model(fitted, tmp_path, monkeypatch):
    path = tmp_path / "m.npz"
    fitted.save(path)
    good = path.read_bytes()

    def boom(fh, **arrays):
        fh.write(b"partial garbage")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError, match="disk full"):
        fitted.save(path)
    monkeypatch.undo()
    assert path.read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.npz"]  # no temporary left behind
    TaskMP.load(path)


def _edit_array(src, dst, key, fn):
    with np.load(src, allow_pickle=False) as data:
        arrays = {k: np.array(data[k]) for k in data.files}
    arrays[key] = fn(arrays[key])
    with open(dst, "wb") as fh:
        np.savez(fh, **arrays)


def test_load_rejects_damaged_and_edited_files(fitted, tmp_path):
    good = tmp_path / "good.npz"
    fitted.save(good)
    raw = good.read_bytes()
    # empty file, truncations, bit flips: always ValueError naming the file
    cases = {"empty": b""}
    for frac in (0.1, 0.5, 0.9, 0.999):
        cases[f"trunc{frac}"] = raw[: int(len(raw) * frac)]
    rng = np.random.RandomState(0)
    for i in range(40):
        b = bytearray(raw)
        pos = rng.randint(len(b))
        b[pos] ^= 1 << rng.randint(8)
        cases[f"flip{i}"] = bytes(b)
    loaded = 0
    for name, content in cases.items():
        p = tmp_path / f"{name}.npz"
        p.write_bytes(content)
        try:
            m = TaskMP.load(p)
        except ValueError as exc:
            assert str(p) in str(exc)
        else:  # a flip in an unchecked byte (e.g. a zip timestamp): the model must be intact
            loaded += 1
            np.testing.assert_array_equal(m.betas_, fitted.betas_)
            np.testing.assert_array_equal(m.expert_covariances_, fitted.expert_covariances_)
    assert loaded < len(cases) // 2
    with pytest.raises(ValueError, match="missing.npz"):
        TaskMP.load(tmp_path / "missing.npz")
    edits = {
        "nan": ("betas_", lambda a: np.where(np.arange(a.size).reshape(a.shape) == 0, np.nan, a),
                "NaN or inf"),
        "negative weight": ("weights_", lambda a: a * np.r_[-1.0, np.ones(a.size - 1)], "non-negative"),
        "weights not summing": ("weights_", lambda a: a * 1.1, "sum to one"),
        "asymmetric": ("gate_covariances_", lambda a: a + np.triu(np.ones(a.shape[1:]), 1) * 1e-3,
                       "not symmetric"),
        "not pd": ("expert_covariances_", lambda a: a - 10 * np.eye(a.shape[1]) * np.abs(a).max(),
                   "not positive definite"),
        "complex": ("gate_means_", lambda a: a.astype(complex), "dtype complex"),
        "wrong shape": ("gate_means_", lambda a: a[:, :1], "shape"),
    }
    for name, (key, fn, match) in edits.items():
        p = tmp_path / f"{name}.npz"
        _edit_array(good, p, key, fn)
        with pytest.raises(ValueError, match=match):
            TaskMP.load(p)
    for change, match in [({"n_components": -5}, "n_components"), ({"n_outputs": "3"}, "n_outputs"),
                          ({"params": {"n_components": 3, "bogus": 1}}, "unknown"),
                          ({"params": {"n_components": 3, "reg_covar": -1.0}}, "reg_covar"),
                          ({"lower_bound": None}, "lower_bound")]:
        p = tmp_path / "hdr.npz"
        _rewrite_header(good, p, **change)
        with pytest.raises(ValueError, match=match):
            TaskMP.load(p)


# ----------------------------------------------------------------------------------------------
# bridge to ProMP
# ----------------------------------------------------------------------------------------------
def test_to_promp_expert_and_mixture_by_hand():
    from taskmp_drake.promp import Basis, ProMP

    basis, D = Basis(4), 2
    rng = np.random.RandomState(0)
    X = rng.uniform(-1, 1, size=(200, 2))
    W = np.column_stack([np.sin(3 * X[:, 0]), X[:, 1] ** 2, X[:, 0] * X[:, 1], np.cos(X[:, 1])]) @ rng.normal(size=(4, 8))
    W += 0.01 * rng.normal(size=W.shape)
    m = TaskMP(3, random_state=0).fit(X, W)
    x = np.array([0.3, -0.2])
    pe = m.to_promp(x, basis, D)
    assert isinstance(pe, ProMP)
    np.testing.assert_allclose(pe.mean, m.predict(x[None])[0], rtol=1e-12)
    k = m.predict_expert(x[None])[0]
    np.testing.assert_allclose(pe.cov, m.expert_covariances_[k], rtol=1e-12)
    pm = m.to_promp(x[None], basis, D, mode="mixture")
    g = m.gating_proba(x[None])[0]
    mus = np.array([m.betas_[j] @ np.r_[x, 1.0] for j in range(3)])
    mean = sum(g[j] * mus[j] for j in range(3))
    second = sum(g[j] * (m.expert_covariances_[j] + np.outer(mus[j], mus[j])) for j in range(3))
    np.testing.assert_allclose(pm.mean, mean, rtol=1e-12)
    np.testing.assert_allclose(pm.mean, m.predict_mixture_mean(x[None])[0], rtol=1e-12)
    np.testing.assert_allclose(pm.cov, second - np.outer(mean, mean), rtol=1e-8, atol=1e-12)
    # it conditions like any ProMP: the conditioned mean passes through the via point
    t0, y0 = np.array([0.0]), np.array([[0.5, -0.25]])
    c = pm.condition(t0, y0)
    np.testing.assert_allclose(c.marginal(t0).mean, y0, atol=1e-6)
    assert pm.sample(np.linspace(0, 1, 5), 3, random_state=0).shape == (3, 5, D)
    with pytest.raises(ValueError, match="mode"):
        m.to_promp(x, basis, D, mode="best")
    with pytest.raises(ValueError, match="one task"):
        m.to_promp(np.zeros((2, 2)), basis, D)


@pytest.mark.parametrize("standardize", [True, False])
def test_monotone_guarantee_holds_under_its_stated_condition(standardize):
    """reg_covar >= 1e-10 x the largest variance EM sees: monotone to round-off, even for
    x ~ 1e5 with duplicated rows (where reg_covar = 1e-6 unstandardised is outside the condition)."""
    for seed in range(44, 48):
        rng = np.random.default_rng(seed)
        X = rng.normal(size=(20, 2)) * 1e5
        X = np.r_[X, X, X[:5]]  # duplicated rows
        W = rng.normal(size=(len(X), 3))
        reg = 1e-10 if standardize else 1e-10 * X.var(axis=0).max()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = TaskMP(3, standardize=standardize, reg_covar=reg, random_state=seed, max_iter=50, tol=0).fit(X, W)
        _assert_monotone(m.log_likelihood_history_)


def test_from_parameters_is_the_model_it_is_given(fitted, synthetic, tmp_path):
    _, _, Xt, Wt = synthetic
    m = TaskMP.from_parameters(fitted.weights_, fitted.gate_means_, fitted.gate_covariances_,
                               fitted.betas_, fitted.expert_covariances_, n_components=3)
    np.testing.assert_allclose(m.log_likelihood(Xt, Wt), fitted.log_likelihood(Xt, Wt), rtol=1e-12)
    np.testing.assert_array_equal(m.predict(Xt), fitted.predict(Xt))
    assert m.n_iter_ == 0 and m.log_likelihood_history_.size == 0
    m.save(tmp_path / "p.npz")
    np.testing.assert_array_equal(TaskMP.load(tmp_path / "p.npz").predict(Xt), m.predict(Xt))
    # usable as the start of a fit (warm_start)
    m.set_params(warm_start=True, max_iter=5, tol=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        m.fit(*synthetic[:2])
    assert m.n_iter_ == 5
    with pytest.raises(ValueError, match="sum to one"):
        TaskMP.from_parameters(fitted.weights_ * 2, fitted.gate_means_, fitted.gate_covariances_,
                               fitted.betas_, fitted.expert_covariances_)
    with pytest.raises(ValueError, match="not positive definite"):
        TaskMP.from_parameters(fitted.weights_, fitted.gate_means_, -fitted.gate_covariances_,
                               fitted.betas_, fitted.expert_covariances_)
    with pytest.raises(ValueError, match="shape"):
        TaskMP.from_parameters(fitted.weights_, fitted.gate_means_[:, :1], fitted.gate_covariances_,
                               fitted.betas_, fitted.expert_covariances_)


def test_public_names_keep_importing_from_their_old_modules():
    """The estimator modules were split by concept; every public name stays where users found it."""
    from taskmp_drake import (expert_init, expert_learning, expert_source, gaussian, model_io, product,
                              product_factors, taskmp, taskmp_steps)

    for name in gaussian.__all__:
        assert getattr(taskmp, name) is getattr(gaussian, name), name
    assert set(gaussian.__all__) <= set(taskmp.__all__)
    assert (taskmp.FORMAT_NAME, taskmp.FORMAT_VERSION) == (model_io.FORMAT_NAME, model_io.FORMAT_VERSION)
    assert taskmp.low_rank_tolerance is taskmp_steps.low_rank_tolerance
    assert taskmp.GaussianGatedMixture is expert_source.GaussianGatedMixture
    assert product.check_pairs is expert_source.check_pairs
    assert product.weights_as_target is expert_source.weights_as_target
    assert product.factor_arrays is product_factors.factor_arrays
    assert expert_learning.embed_product is expert_init.embed_product
    for module in (taskmp, product, expert_learning):
        for name in module.__all__:
            assert hasattr(module, name), (module.__name__, name)
