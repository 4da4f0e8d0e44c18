"""Gates over products and single TaskMPs, on synthetic problems with known answers."""

import warnings

import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from taskmp_drake.gates import (
    DiscriminativeGate,
    GaussianGate,
    KNNGate,
    OracleGate,
    ProductOfGatingsGate,
    TaskMPExperts,
    VerifiedGate,
    as_expert_source,
    best_pairs,
    chosen_errors,
    decision_surface,
    pair_errors,
)
from taskmp_drake.product import ProductTaskMP


class FakeTaskMP:
    """A hand-built fitted TaskMP-like factor with a Gaussian gate."""

    def __init__(self, betas, covs, gate_means, gate_var=1.0):
        self.betas_ = np.asarray(betas, float)
        self.expert_covariances_ = np.asarray(covs, float)
        self.gate_means_ = np.asarray(gate_means, float)
        K, _, dxb = self.betas_.shape
        self.gate_covariances_ = np.tile(gate_var * np.eye(dxb - 1), (K, 1, 1))
        self.weights_ = np.full(K, 1.0 / K)

    def log_gating_proba(self, X):
        X = np.asarray(X, float)
        lj = np.stack([multivariate_normal(m, c).logpdf(X).reshape(len(X))
                       for m, c in zip(self.gate_means_, self.gate_covariances_)], axis=1)
        lj += np.log(self.weights_)
        return lj - logsumexp(lj, axis=1, keepdims=True)


def constructed_product():
    """Two 1-D factors with constant experts 0 and 2 (unit variance) and gates at -1 / +1.

    Pair means (mu_1i + mu_2j) / 2 are 0, 1, 1, 2 for pairs (0,0), (0,1), (1,0), (1,1). The task
    asks w = 2 where x1 > x2 and w = 0 elsewhere: the best pair is (1,1) = 3 or (0,0) = 0 along
    a *diagonal* boundary, which no product of two 1-D gatings (a rectangular tiling) can draw.
    """
    betas = np.array([[[0.0, 0.0]], [[0.0, 2.0]]])  # (K=2, dw=1, dx+1=2)
    covs = np.ones((2, 1, 1))
    f = FakeTaskMP(betas, covs, gate_means=[[-1.0], [1.0]])
    return ProductTaskMP([f, FakeTaskMP(betas, covs, gate_means=[[-1.0], [1.0]])]).fit()


def diagonal_errors(Wp, X):
    target = np.where(X[:, 0] > X[:, 1], 2.0, 0.0)  # (n,)
    return (Wp[..., 0] - target[:, None]) ** 2  # (n, P)


def test_product_of_gatings_picks_wrong_pairs_where_it_must():
    prod = constructed_product()
    gate = ProductOfGatingsGate().fit(prod)
    X = np.array([[0.5, -0.5], [-0.5, -1.5], [1.5, 0.5], [-1.0, 1.0], [2.0, 3.0]])
    choice = gate.choose(X)
    # separable rule: pair = 2 [x1 > 0] + [x2 > 0]
    np.testing.assert_array_equal(choice, 2 * (X[:, 0] > 0) + (X[:, 1] > 0))
    E = pair_errors(prod, X, error_fn=diagonal_errors)
    oracle = OracleGate(error_fn=diagonal_errors).fit(prod).choose(X)
    np.testing.assert_array_equal(oracle, [3, 3, 3, 0, 0])
    np.testing.assert_allclose(chosen_errors(E, oracle), 0.0, atol=1e-12)
    # right only at (1.5, 0.5), where the rectangle it picks happens to contain the best pair
    np.testing.assert_allclose(chosen_errors(E, choice), [1.0, 4.0, 0.0, 1.0, 4.0], atol=1e-12)
    # on a grid: in the quadrant x1 > 0 > x2 every pair it takes misses by 1 (pair (1,0))
    g = np.linspace(-3, 3, 31)
    img = decision_surface(gate, g, g)
    GX, GY = np.meshgrid(g, g)
    np.testing.assert_array_equal(img, 2 * (GX > 0) + (GY > 0))
    assert np.all(img[(GX > 0) & (GY < 0)] == 2)


def test_learned_gates_fix_the_constructed_case():
    prod = constructed_product()
    rng = np.random.default_rng(0)
    Xtr = rng.uniform(-3, 3, size=(400, 2))
    Xte = rng.uniform(-3, 3, size=(200, 2))
    Etr = pair_errors(prod, Xtr, error_fn=diagonal_errors)
    Ete = pair_errors(prod, Xte, error_fn=diagonal_errors)
    base = chosen_errors(Ete, ProductOfGatingsGate().fit(prod).choose(Xte)).mean()
    for gate in [KNNGate(1), KNNGate(5), DiscriminativeGate("classifier", degree=1),
                 DiscriminativeGate("classifier", degree=2, temperature=0.5),
                 DiscriminativeGate("regression", regressor="knn"),
                 DiscriminativeGate("regression", regressor="rbf", gamma=2.0)]:
        gate.fit(prod, Xtr, errors=Etr)
        err = chosen_errors(Ete, gate.choose(Xte)).mean()
        assert err < 0.2 * base, (gate, err, base)
    # oracle surface is the diagonal
    g = np.linspace(-3, 3, 13) + 0.01
    img = decision_surface(OracleGate(error_fn=diagonal_errors).fit(prod), g, g - 0.02)
    GX, GY = np.meshgrid(g, g - 0.02)
    np.testing.assert_array_equal(img, np.where(GX > GY, 3, 0))


def smooth_product(seed=1, K=(3, 3), dw=3):
    rng = np.random.default_rng(seed)
    factors = []
    for k in K:
        betas = rng.normal(size=(k, dw, 2))
        A = rng.normal(size=(k, dw, dw))
        covs = 0.05 * (A @ np.swapaxes(A, 1, 2) / dw + 0.5 * np.eye(dw))
        factors.append(FakeTaskMP(betas, covs, gate_means=rng.uniform(-1, 1, size=(k, 1)), gate_var=0.3))
    return ProductTaskMP(factors).fit(), rng


def nonlinear_errors(Wp, X):
    target = np.stack([np.sin(2 * X[:, 0]), np.cos(X[:, 1]), X[:, 0] * X[:, 1]], axis=1)  # (n, 3)
    return (Wp - target[:, None, :]) ** 2  # (n, P, 3)


def sample_from_pairs(prod, X, pairs, rng):
    means = prod.pair_means(X, pairs)
    covs = prod.covariances_[pairs]
    z = rng.normal(size=means.shape)
    return means + np.einsum("nij,nj->ni", np.linalg.cholesky(covs), z)


@pytest.mark.parametrize("init", ["uniform", "gating", "kmeans"])
@pytest.mark.parametrize("reg_covar", [1e-6, 1e-1])
def test_gaussian_gate_em_never_decreases(init, reg_covar):
    prod, rng = smooth_product()
    X = rng.uniform(-1, 1, size=(300, 2))
    true = 3 * (X[:, 0] > 0) + (X[:, 1] > 0.3) + (X[:, 1] > -0.3)  # pairs 0..5
    W = sample_from_pairs(prod, X, true, rng)
    gate = GaussianGate(init=init, reg_covar=reg_covar, tol=0.0, max_iter=60, random_state=0)
    gate.fit(prod, X, W)
    h = gate.log_likelihood_history_
    assert h.shape == (61,)
    assert np.all(np.diff(h) >= -1e-10 * np.abs(h[:-1]).max()), np.diff(h).min()
    assert h[-1] > h[0]
    np.testing.assert_allclose(gate.pair_proba(X).sum(1), 1.0)
    assert np.isclose(gate.weights_.sum(), 1.0)


def test_gaussian_gate_standardize_is_the_fit_on_standardised_x_mapped_back():
    # reg_covar relative to x's per-column variance: the same as fitting on x' = (x - m) / s
    # with the absolute reg_covar and mapping the Gaussians back (x scaled very unevenly here)
    prod, rng = smooth_product()
    X = rng.uniform(-1, 1, size=(200, 2))
    W = sample_from_pairs(prod, X, 3 * (X[:, 0] > 0) + (X[:, 1] > 0), rng)
    m, s = X.mean(0), X.std(0)
    kw = dict(reg_covar=0.05, tol=0.0, max_iter=15, random_state=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        std = GaussianGate(standardize=True, **kw).fit(prod, X, W)
        # the source sees the same x either way: a wrapper feeding it original units
        ref = GaussianGate(**kw)
        ref.source_ = prod
        ref.n_experts_ = prod.n_experts
        ref._reg = 0.05
        res = ref._run_em(((X - m) / s, prod.expert_log_prob(X, W)), 0, n_init=1)
        plain = GaussianGate(reg_covar=0.05, tol=0.0, max_iter=15).fit(prod, X, W)
    np.testing.assert_allclose(std.means_, res.params[1] * s + m, rtol=1e-10)
    np.testing.assert_allclose(std.covariances_, res.params[2] * np.outer(s, s)[None], rtol=1e-10)
    np.testing.assert_allclose(std.log_likelihood_history_, np.asarray(res.history) - np.log(s).sum(),
                               rtol=1e-12)
    assert not np.allclose(std.covariances_, plain.covariances_)  # the prior's meaning differs
    assert np.all(np.diff(std.log_likelihood_history_) >= -1e-10)


def test_gaussian_gate_recovers_a_gate_that_generated_the_data():
    # data drawn from a Gaussian gating over the pairs: the re-learned gate should choose the true pair
    prod, rng = smooth_product(seed=2, K=(2, 2))
    centres = np.array([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]])
    true = rng.integers(0, 4, size=400)
    X = centres[true] + 0.25 * rng.normal(size=(400, 2))
    W = sample_from_pairs(prod, X, true, rng)
    gate = GaussianGate(max_iter=100).fit(prod, X, W)
    assert gate.converged_
    assert np.mean(gate.choose(X) == true) > 0.97
    np.testing.assert_allclose(gate.means_, centres, atol=0.1)
    np.testing.assert_allclose(gate.weights_, np.bincount(true) / 400, atol=0.02)
    # the M-step by hand from the final responsibilities reproduces the parameters
    lj = (np.log(gate.weights_) + np.stack([multivariate_normal(m, c).logpdf(X) for m, c in
                                            zip(gate.means_, gate.covariances_)], 1)
          + prod.expert_log_prob(X, W))
    r = np.exp(lj - logsumexp(lj, 1, keepdims=True))
    Nt = r.sum(0)
    np.testing.assert_allclose(gate.means_, r.T @ X / Nt[:, None], atol=1e-4)


@pytest.mark.parametrize("reg_covar", [0.0, 1e-1])
def test_gaussian_gate_m_step_is_the_closed_form_map_maximiser(reg_covar):
    # max_iter=0: one M-step from the "uniform" responsibilities softmax_t log N(w_n | t, x_n),
    # then one E-step. Eq. 45-46 with reg_covar on the diagonal, written out independently here.
    prod, rng = smooth_product()
    X = rng.uniform(-1, 1, size=(300, 2))
    true = 3 * (X[:, 0] > 0) + (X[:, 1] > 0.3) + (X[:, 1] > -0.3)
    W = sample_from_pairs(prod, X, true, rng)
    gate = GaussianGate(init="uniform", reg_covar=reg_covar, max_iter=0).fit(prod, X, W)
    L = np.array([[multivariate_normal(prod.expert_means(X[[n]])[0, t], prod.covariances_[t]).logpdf(W[n])
                   for t in range(prod.n_experts)] for n in range(len(X))])  # (N, P) by scipy
    r = np.exp(L - logsumexp(L, axis=1, keepdims=True))
    N, P = r.shape
    c = reg_covar
    Nt = r.sum(0)
    mu = r.T @ X / Nt[:, None]
    S = np.stack([(r[:, t, None] * (X - mu[t])).T @ (X - mu[t]) for t in range(P)])
    G = S / Nt[:, None, None] + c * np.eye(2)  # reg_covar on the diagonal, as in TaskMP/sklearn
    np.testing.assert_allclose(gate.weights_, Nt / N, rtol=1e-10)
    np.testing.assert_allclose(gate.means_, mu, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(gate.covariances_, G, rtol=1e-9, atol=1e-12)
    # the tracked objective: (1/N) sum_n log sum_t pi_t N(x_n|t) exp(-c/2 tr G_t^-1) N(w_n|t,x_n)
    jit = np.array([-0.5 * c * np.trace(np.linalg.inv(g)) for g in G])
    lg = np.log(Nt / N) + np.stack([multivariate_normal(mu[t], G[t]).logpdf(X) for t in range(P)], 1)
    lj = lg + jit + L
    obj = logsumexp(lj, axis=1).sum() / N
    np.testing.assert_allclose(gate.log_likelihood_history_, [obj], rtol=1e-10)
    # the gate p(t|x) alone: pi_t N(x|t), normalised over t (no jitter term in predictions)
    np.testing.assert_allclose(gate.pair_proba(X), np.exp(lg - logsumexp(lg, axis=1, keepdims=True)),
                               rtol=1e-8, atol=1e-12)

    def q(w, m, g):  # the M-step's objective at fixed responsibilities r
        ll = np.stack([multivariate_normal(m[t], g[t]).logpdf(X) - 0.5 * c * np.trace(np.linalg.inv(g[t]))
                       for t in range(P)], 1)
        return np.sum(r * (np.log(w) + ll))

    best = q(gate.weights_, gate.means_, gate.covariances_)
    for _ in range(10):  # any nearby parameters are worse
        A = np.eye(2) + 1e-3 * rng.normal(size=(P, 2, 2))  # G -> A G A^T stays positive definite
        dw = gate.weights_ * np.exp(1e-3 * rng.normal(size=P))
        dm = 1e-3 * np.einsum("pij,pj->pi", np.linalg.cholesky(gate.covariances_), rng.normal(size=(P, 2)))
        assert q(dw / dw.sum(), gate.means_ + dm, A @ gate.covariances_ @ np.swapaxes(A, 1, 2)) < best


def test_knn_k1_reproduces_oracle_labels_and_oracle_is_best_per_point():
    prod, rng = smooth_product()
    Xtr = rng.uniform(-1, 1, size=(250, 2))
    Xte = rng.uniform(-1, 1, size=(120, 2))
    labels, Etr = best_pairs(prod, X=Xtr, error_fn=nonlinear_errors, return_errors=True)
    np.testing.assert_array_equal(labels, np.argmin(Etr, axis=1))
    knn = KNNGate(1).fit(prod, Xtr, errors=Etr)
    np.testing.assert_array_equal(knn.choose(Xtr), labels)
    np.testing.assert_array_equal(KNNGate(1).fit_labels(prod, Xtr, labels).choose(Xtr), labels)
    # brute-force table: pair_errors equals the error of the means computed one pair at a time
    means = prod.expert_means(Xte)
    ref = np.stack([nonlinear_errors(means[:, [k]], Xte)[:, 0].sum(-1) for k in range(9)], 1)
    Ete = pair_errors(prod, Xte, error_fn=nonlinear_errors)
    np.testing.assert_allclose(Ete, ref, rtol=1e-12)
    W = sample_from_pairs(prod, Xtr, labels, rng)
    oracle = chosen_errors(Ete, OracleGate(error_fn=nonlinear_errors).fit(prod).choose(Xte))
    np.testing.assert_allclose(oracle, Ete.min(1))
    for gate in [ProductOfGatingsGate().fit(prod), GaussianGate().fit(prod, Xtr, W), knn,
                 KNNGate(5).fit(prod, Xtr, errors=Etr),
                 DiscriminativeGate("classifier").fit(prod, Xtr, errors=Etr),
                 DiscriminativeGate("regression").fit(prod, Xtr, errors=Etr)]:
        e = chosen_errors(Ete, gate.choose(Xte))
        assert np.all(oracle <= e + 1e-15), type(gate).__name__


def test_gates_on_a_single_taskmp():
    from taskmp_drake.taskmp import TaskMP

    rng = np.random.default_rng(3)
    X = rng.uniform(-2, 2, size=(200, 1))
    W = np.column_stack([np.abs(X[:, 0]), np.sin(X[:, 0]), np.where(X[:, 0] > 0.5, 1.0, -1.0)])
    W += 0.01 * rng.normal(size=W.shape)
    tmp = TaskMP(n_components=5, random_state=0, max_iter=50).fit(X, W)
    src = as_expert_source(tmp)
    assert isinstance(src, TaskMPExperts) and src.n_experts == tmp.n_components_
    np.testing.assert_allclose(src.expert_means(X[:5]), tmp.expert_means(X[:5]))
    # expert log densities against scipy
    lp = src.expert_log_prob(X[:4], W[:4])
    for k in range(src.n_experts):
        ref = [multivariate_normal(tmp.betas_[k] @ np.r_[x, 1], tmp.expert_covariances_[k]).logpdf(w)
               for x, w in zip(X[:4], W[:4])]
        np.testing.assert_allclose(lp[:, k], ref, rtol=1e-9)

    def err(Wp, Xq):
        target = np.column_stack([np.abs(Xq[:, 0]), np.sin(Xq[:, 0]), np.where(Xq[:, 0] > 0.5, 1.0, -1.0)])
        return (Wp - target[:, None, :]) ** 2

    E = pair_errors(tmp, X, error_fn=err)
    own = ProductOfGatingsGate().fit(tmp)
    np.testing.assert_array_equal(own.choose(X), tmp.predict_expert(X))
    oracle = E.min(1)
    for gate in [own, GaussianGate(init="gating").fit(tmp, X, W), KNNGate(1).fit(tmp, X, errors=E),
                 DiscriminativeGate().fit(tmp, X, errors=E)]:
        assert gate.pair_proba(X).shape == (200, src.n_experts)
        assert np.all(oracle <= chosen_errors(E, gate.choose(X)) + 1e-15)
    np.testing.assert_array_equal(KNNGate(1).fit(tmp, X, errors=E).choose(X), np.argmin(E, 1))


def test_bad_input():
    prod, rng = smooth_product()
    X = rng.uniform(-1, 1, size=(20, 2))
    with pytest.raises(ValueError, match="not fitted"):
        KNNGate().choose(X)
    with pytest.raises(ValueError, match="needs errors"):
        KNNGate().fit(prod, X)
    with pytest.raises(ValueError, match="needs X"):
        GaussianGate().fit(prod, X)
    with pytest.raises(ValueError, match=r"errors must have shape \(n, 9\)"):
        KNNGate().fit(prod, X, errors=np.zeros((20, 4)))
    gate = ProductOfGatingsGate().fit(prod)
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        gate.choose(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="task and basis"):
        OracleGate().fit(prod)
    with pytest.raises(ValueError, match="criterion"):
        OracleGate(task=object(), basis=object(), criterion="y").fit(prod)
    with pytest.raises(ValueError, match="criterion"):
        pair_errors(prod, X, task=object(), basis=object(), criterion="bogus")
    with pytest.raises(TypeError, match="expert source"):
        ProductOfGatingsGate().fit(object())
    with pytest.raises(ValueError, match="init"):
        GaussianGate(init="random").fit(prod, X, np.zeros((20, 3)))
    with pytest.raises(ValueError, match="method"):
        DiscriminativeGate(method="svm").fit(prod, X, errors=np.ones((20, 9)))
    with pytest.raises(ValueError, match="error_fn must return"):
        pair_errors(prod, X, error_fn=lambda Wp, Xq: np.zeros((len(Xq), 2)))
    with pytest.raises(ValueError, match="2-D task"):
        decision_surface(KNNGate(1).fit(*_one_d()), [0.0], [0.0])
    # a NaN error must not become the "best" pair (np.argmin returns the first NaN)
    E = np.ones((20, 9))
    E[3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        KNNGate().fit(prod, X, errors=E)
    with pytest.raises(ValueError, match="NaN"):
        best_pairs(prod, X=X, error_fn=lambda Wp, Xq: np.where(Wp[..., 0] > 0, np.nan, 1.0))
    # a single TaskMP's own gating is checked like the product's
    f = FakeTaskMP(np.zeros((2, 1, 2)), np.ones((2, 1, 1)), gate_means=[[-1.0], [1.0]])
    f.weights_ = np.array([np.nan, 1.0])
    with pytest.raises(ValueError, match="NaN"):
        ProductOfGatingsGate().fit(TaskMPExperts(f)).choose(np.zeros((2, 1)))
    with pytest.raises(ValueError, match="pairs must lie"):
        TaskMPExperts(f).pair_means(np.zeros((2, 1)), np.array([0, 2]))


def _one_d():
    betas = np.array([[[1.0, 0.0]], [[-1.0, 0.0]]])
    f = FakeTaskMP(betas, np.ones((2, 1, 1)), gate_means=[[-1.0], [1.0]])
    src = ProductTaskMP([f]).fit()
    X = np.array([[-1.0], [1.0]])
    return src, X, None, np.array([[0.0, 1.0], [1.0, 0.0]])


def test_verified_gate_between_its_gate_and_the_oracle():
    prod, rng = smooth_product()
    Xtr = rng.uniform(-1, 1, size=(200, 2))
    Xte = rng.uniform(-1, 1, size=(100, 2))
    Etr = pair_errors(prod, Xtr, error_fn=nonlinear_errors)
    Ete = pair_errors(prod, Xte, error_fn=nonlinear_errors)
    inner = DiscriminativeGate("regression").fit(prod, Xtr, errors=Etr)
    e_inner = chosen_errors(Ete, inner.choose(Xte))
    prev = None
    for m in (1, 3, 9):
        v = VerifiedGate(DiscriminativeGate("regression"), m, error_fn=nonlinear_errors).fit(prod, Xtr, errors=Etr)
        cand = v.candidates(Xte)
        assert cand.shape == (100, m)
        e = chosen_errors(Ete, v.choose(Xte))
        # exactly the best of its candidates
        np.testing.assert_allclose(e, np.take_along_axis(Ete, cand, 1).min(1))
        assert np.all(e <= e_inner + 1e-15) and np.all(e >= Ete.min(1) - 1e-15)
        if prev is not None:
            assert np.all(e <= prev + 1e-15)
        prev = e
    np.testing.assert_allclose(prev, Ete.min(1))  # m = P: the oracle
    v1 = VerifiedGate(DiscriminativeGate("regression"), 1, error_fn=nonlinear_errors).fit(prod, Xtr, errors=Etr)
    np.testing.assert_array_equal(v1.choose(Xte), inner.choose(Xte))
    # candidate means equal the full table's rows
    cand = v.candidates(Xte[:5])
    np.testing.assert_allclose(prod.pair_means(Xte[:5], cand),
                               np.take_along_axis(prod.expert_means(Xte[:5]), cand[:, :, None], 1), rtol=1e-12)


def _task1_split(n_train, n_test, K, seed=0):
    from taskmp_drake.demos import generate_demos

    ds = generate_demos("task1", n_train + n_test, seed=seed, progress=False)
    task, basis = ds.task, ds.basis
    Xtr, Wtr, Xte = ds.X[:n_train], ds.W[:n_train], ds.X[n_train:]
    prod = ProductTaskMP.fit_split(Xtr, Wtr, [K, K], random_state=seed)
    Etr = pair_errors(prod, Xtr, task, basis, "constraint")
    Ete = pair_errors(prod, Xte, task, basis, "constraint")
    gates = {
        "oracle": OracleGate(task, basis).fit(prod),
        "knn": KNNGate(1).fit(prod, Xtr, errors=Etr),
        "gaussian": GaussianGate().fit(prod, Xtr, Wtr),
        "product": ProductOfGatingsGate().fit(prod),
    }
    mse = {k: chosen_errors(Ete, g.choose(Xte)).mean() for k, g in gates.items()}
    return mse, Ete, prod, task, basis, Xte


def test_task1_split_oracle_knn_gaussian_order():
    mse, Ete, prod, task, basis, Xte = _task1_split(200, 50, 3)
    assert mse["oracle"] <= mse["knn"] <= mse["gaussian"], mse
    assert mse["oracle"] < mse["product"], mse
    # the oracle's table is the test cycle: a chosen pair's error equals evaluation.mse of its mean
    from taskmp_drake import evaluation

    ch = OracleGate(task, basis, criterion="task").fit(prod).choose(Xte)
    Et = pair_errors(prod, Xte, task, basis, "task")
    ref = evaluation.mse(task, basis, prod.pair_means(Xte, ch), Xte)
    np.testing.assert_allclose(chosen_errors(Et, ch).mean(), ref, rtol=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("K", range(2, 10))
def test_task1_split_order_full_size(K):
    mse, *_ = _task1_split(500, 100, K)
    assert mse["oracle"] <= mse["knn"] <= mse["gaussian"], mse


# ---------------------------------------------------------------------------- extension


NEW_GATE_MODULE = '''
"""A gate added in one file: the class and one registration call."""
import numpy as np

from taskmp_drake.gate_registry import GATES, GateEntry
from taskmp_drake.gates import Gate


class LastPairGate(Gate):
    """Always the last pair (a test gate)."""

    def __init__(self, source=None, verbose=0):
        self.source = source
        self.verbose = verbose

    def _fit(self, X, W, errors):
        pass

    def log_pair_proba(self, X):
        X = self._check_X(X)
        out = np.full((X.shape[0], self.n_experts_), -np.inf)
        out[:, -1] = 0.0
        return out


GATES.register("test-last-pair", GateEntry(lambda config, task, basis, n_train: LastPairGate(),
                                           colour="tab:brown", label="the last pair"))
'''


def test_a_gate_added_in_one_file_runs_through_the_studies_code_path(tmp_path, monkeypatch):
    import importlib

    from taskmp_drake.gate_registry import GATES, GateConfig
    from taskmp_drake.gates import fit_gate
    from taskmp_drake.study import evaluate as E, make_config

    (tmp_path / "my_test_gate.py").write_text(NEW_GATE_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        importlib.import_module("my_test_gate")
        assert "test-last-pair" in GATES
        prod, rng = smooth_product()
        X = rng.uniform(-1, 1, size=(40, 2))
        W = sample_from_pairs(prod, X, rng.integers(0, prod.n_experts, 40), rng)
        # the studies' path: typed options -> build -> fit -> predict
        gate, entry = fit_gate("test-last-pair", prod, X, W, GateConfig(criterion="constraint"),
                               None, None, {})
        assert entry.fk_per_query(prod.n_experts, GateConfig(criterion="task")) == 0
        np.testing.assert_array_equal(gate.choose(X), np.full(40, prod.n_experts - 1))
        np.testing.assert_allclose(E.gate_predict(prod, gate)(X),
                                   prod.pair_means(X, np.full(40, prod.n_experts - 1)))
        # the combination study's configuration offers it at once
        assert make_config("combination", quick=True, gates=["test-last-pair"]).gates == \
            ["test-last-pair"]
    finally:
        GATES.pop("test-last-pair", None)
        sys_modules = __import__("sys").modules
        sys_modules.pop("my_test_gate", None)


def test_gate_registry_refuses_a_second_gate_of_a_name_and_names_the_known_ones():
    from taskmp_drake.gate_registry import GATES, GateEntry

    with pytest.raises(ValueError, match="registered already"):
        GATES.register("knn", GateEntry(lambda *a: None))
    with pytest.raises(ValueError, match="unknown gate 'nope'.*best-pair"):
        GATES.get("nope")


def test_a_gate_needing_an_option_not_given_refuses_to_build():
    """No silent default: the Gaussian gate needs the prior, the KNN gate its neighbours."""
    from taskmp_drake.gate_registry import GATES, GateConfig

    with pytest.raises(ValueError, match="needs GateConfig.reg_covar"):
        GATES["gaussian"].build(GateConfig(criterion="task"), None, None, 10)
    with pytest.raises(ValueError, match="needs GateConfig.knn_neighbors"):
        GATES["knn"].build(GateConfig(criterion="task", reg_covar=1e-2), None, None, 10)
    gate = GATES["verified"].build(GateConfig(criterion="task", reg_covar=3e-2, standardize=True,
                                              n_candidates=2), None, None, 10)
    assert (gate.n_candidates, gate.gate.reg_covar, gate.gate.standardize) == (2, 3e-2, True)
    with pytest.raises(TypeError, match="GateConfig"):
        GATES["knn"].build({"knn_neighbors": 3}, None, None, 10)
    with pytest.raises(TypeError, match="GateConfig"):
        GATES["verified"].fk_per_query(4, {"n_candidates": 3})
    assert not hasattr(GATES["gaussian"], "make") and not hasattr(GateConfig, "from_context")
