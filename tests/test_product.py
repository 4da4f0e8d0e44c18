"""ProductTaskMP against the thesis's formulas written literally and against numeric products."""

import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from taskmp_drake.product import ProductTaskMP


class FakeTaskMP:
    """A hand-built fitted TaskMP-like factor (betas_, expert_covariances_, a Gaussian gate)."""

    def __init__(self, betas, covs, gate_means=None, gate_covs=None, weights=None, basis=None):
        self.betas_ = np.asarray(betas, float)
        self.expert_covariances_ = np.asarray(covs, float)
        K, dw, dxb = self.betas_.shape
        dx = dxb - 1
        self.gate_means_ = np.zeros((K, dx)) if gate_means is None else np.asarray(gate_means, float)
        self.gate_covariances_ = np.tile(np.eye(dx), (K, 1, 1)) if gate_covs is None else np.asarray(gate_covs)
        self.weights_ = np.full(K, 1.0 / K) if weights is None else np.asarray(weights, float)
        if basis is not None:
            self.basis_ = basis

    def log_gating_proba(self, X):
        X = np.asarray(X, float)
        lj = np.log(self.weights_)[None] + np.stack(
            [multivariate_normal(m, c).logpdf(X).reshape(len(X)) for m, c in zip(self.gate_means_, self.gate_covariances_)],
            axis=1,
        )
        return lj - logsumexp(lj, axis=1, keepdims=True)

    def expert_means(self, X):
        Xb = np.hstack([np.asarray(X, float), np.ones((len(X), 1))])
        return np.einsum("kdi,ni->nkd", self.betas_, Xb)


def random_spd(rng, K, d, scale=1.0):
    A = rng.normal(size=(K, d, d))
    return scale * (A @ np.swapaxes(A, 1, 2) / d + 0.3 * np.eye(d))


def random_factor(rng, K, dw, dx, scale=1.0):
    betas = rng.normal(size=(K, dw, dx + 1))
    return FakeTaskMP(betas, random_spd(rng, K, dw, scale), gate_means=rng.normal(size=(K, dx)))


@pytest.fixture
def pair():
    rng = np.random.default_rng(0)
    f1 = random_factor(rng, 3, 4, 1)
    f2 = random_factor(rng, 2, 4, 2)
    return ProductTaskMP([f1, f2]).fit(), f1, f2, rng


def test_against_eq_39_41_literally(pair):
    prod, f1, f2, rng = pair
    X = rng.normal(size=(5, 3))
    out = prod.expert_products(X)
    assert out.means.shape == (5, 6, 4) and out.covariances.shape == (6, 4, 4)
    assert out.log_normalizers.shape == (5, 6)
    for n in range(5):
        x1b = np.r_[X[n, :1], 1.0]
        x2b = np.r_[X[n, 1:], 1.0]
        for i in range(3):
            for j in range(2):
                S1, S2 = f1.expert_covariances_[i], f2.expert_covariances_[j]
                mu1, mu2 = f1.betas_[i] @ x1b, f2.betas_[j] @ x2b
                S_inv = np.linalg.inv(S1 + S2)  # literal Eq. 39-41 (reference only)
                mu_new = S2 @ S_inv @ mu1 + S1 @ S_inv @ mu2
                Sig_new = S1 @ S_inv @ S2
                logZ = multivariate_normal(mu2, S1 + S2).logpdf(mu1)
                k = i * 2 + j
                assert tuple(prod.pair_tuples_[k]) == (i, j)
                np.testing.assert_allclose(out.means[n, k], mu_new, rtol=1e-9, atol=1e-10)
                np.testing.assert_allclose(out.covariances[k], Sig_new, rtol=1e-9, atol=1e-12)
                np.testing.assert_allclose(out.log_normalizers[n, k], logZ, rtol=1e-10, atol=1e-10)


def test_information_form_of_the_issue(pair):
    # Sigma_ij = (S1^-1 + S2^-1)^-1, mu_ij = Sigma_ij (S1^-1 beta_1i x1b + S2^-1 beta_2j x2b)
    prod, f1, f2, rng = pair
    X = rng.normal(size=(3, 3))
    means = prod.expert_means(X)
    for n, (i, j) in [(0, (2, 1)), (1, (0, 0)), (2, (1, 1))]:
        P1 = np.linalg.inv(f1.expert_covariances_[i])
        P2 = np.linalg.inv(f2.expert_covariances_[j])
        mu = np.linalg.solve(P1 + P2, P1 @ f1.betas_[i] @ np.r_[X[n, 0], 1] + P2 @ f2.betas_[j] @ np.r_[X[n, 1:], 1])
        np.testing.assert_allclose(means[n, i * 2 + j], mu, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(prod.precisions_[i * 2 + j], P1 + P2, rtol=1e-9)
    # pair_means picks the same rows
    pairs = np.array([5, 0, 3])
    np.testing.assert_allclose(prod.pair_means(X, pairs), means[np.arange(3), pairs], rtol=1e-12)


@pytest.mark.parametrize("M", [2, 3])
def test_numeric_product_on_a_1d_grid(M):
    rng = np.random.default_rng(1)
    factors = [random_factor(rng, 2, 1, 1, scale=0.5) for _ in range(M)]
    prod = ProductTaskMP(factors).fit()
    x = rng.normal(size=(1, M))
    out = prod.expert_products(x)
    grid = np.linspace(-15, 15, 60001)
    h = grid[1] - grid[0]
    for k, tup in enumerate(prod.pair_tuples_):
        dens = np.ones_like(grid)
        for m, i in enumerate(tup):
            mu = factors[m].betas_[i] @ np.r_[x[0, m], 1.0]
            dens *= multivariate_normal(mu, factors[m].expert_covariances_[i]).pdf(grid[:, None])
        Z = dens.sum() * h
        np.testing.assert_allclose(np.log(Z), out.log_normalizers[0, k], rtol=1e-7, atol=1e-7)
        prod_pdf = multivariate_normal(out.means[0, k], out.covariances[k]).pdf(grid[:, None])
        np.testing.assert_allclose(dens / Z, prod_pdf, rtol=1e-6, atol=1e-9)


def test_numeric_product_on_a_2d_grid():
    rng = np.random.default_rng(2)
    f1, f2 = random_factor(rng, 2, 2, 1, 0.5), random_factor(rng, 2, 2, 1, 0.5)
    prod = ProductTaskMP([f1, f2]).fit()
    x = np.array([[0.3, -0.7]])
    out = prod.expert_products(x)
    g = np.linspace(-9, 9, 901)
    h = g[1] - g[0]
    G = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    for i in range(2):
        for j in range(2):
            d1 = multivariate_normal(f1.betas_[i] @ [0.3, 1], f1.expert_covariances_[i]).pdf(G)
            d2 = multivariate_normal(f2.betas_[j] @ [-0.7, 1], f2.expert_covariances_[j]).pdf(G)
            dens = d1 * d2
            Z = dens.sum() * h * h
            k = i * 2 + j
            np.testing.assert_allclose(np.log(Z), out.log_normalizers[0, k], rtol=1e-6, atol=1e-6)
            pdf = multivariate_normal(out.means[0, k], out.covariances[k]).pdf(G)
            np.testing.assert_allclose(dens / Z, pdf, rtol=1e-5, atol=1e-8 * pdf.max())


def test_expert_log_prob_and_gated_likelihood(pair):
    prod, f1, f2, rng = pair
    X = rng.normal(size=(7, 3))
    W = rng.normal(size=(7, 4))
    lp = prod.expert_log_prob(X, W)
    out = prod.expert_products(X)
    for n in range(7):
        for k in range(6):
            ref = multivariate_normal(out.means[n, k], out.covariances[k]).logpdf(W[n])
            assert abs(lp[n, k] - ref) < 1e-9 * max(1, abs(ref))
    # Eq. 44 literally: N1 N2 / Z equals the product density
    for n, (i, j) in [(0, (1, 0)), (4, (2, 1))]:
        l1 = multivariate_normal(f1.betas_[i] @ np.r_[X[n, 0], 1], f1.expert_covariances_[i]).logpdf(W[n])
        l2 = multivariate_normal(f2.betas_[j] @ np.r_[X[n, 1:], 1], f2.expert_covariances_[j]).logpdf(W[n])
        np.testing.assert_allclose(l1 + l2 - out.log_normalizers[n, i * 2 + j], lp[n, i * 2 + j], rtol=1e-10)

    class FixedGate:
        def __init__(self, g):
            self.g = g

        def pair_proba(self, X):
            return self.g

        def choose(self, X):
            return np.argmax(self.g, axis=1)

    g = rng.dirichlet(np.ones(6), size=7)
    ll = prod.log_likelihood(X, W, FixedGate(g))
    ref = np.log(np.sum(g * np.exp(lp), axis=1))
    np.testing.assert_allclose(ll, ref, rtol=1e-10)
    np.testing.assert_allclose(prod.score(X, W, FixedGate(g)), ref.mean())
    np.testing.assert_allclose(prod.predict(X, FixedGate(g)), out.means[np.arange(7), g.argmax(1)], rtol=1e-12)


def test_product_of_gatings_is_normalised_product(pair):
    prod, f1, f2, rng = pair
    X = rng.normal(size=(4, 3))
    lg = prod.log_gating_proba(X)
    g1 = np.exp(f1.log_gating_proba(X[:, :1]))
    g2 = np.exp(f2.log_gating_proba(X[:, 1:]))
    ref = (g1[:, :, None] * g2[:, None, :]).reshape(4, 6)
    np.testing.assert_allclose(np.exp(lg), ref / ref.sum(1, keepdims=True), rtol=1e-10)


def test_single_factor_product_is_the_factor():
    rng = np.random.default_rng(3)
    f = random_factor(rng, 4, 3, 2)
    prod = ProductTaskMP([f]).fit()
    X = rng.normal(size=(5, 2))
    np.testing.assert_allclose(prod.expert_means(X), f.expert_means(X), rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(prod.log_normalizers(X), 0.0, atol=1e-9)
    np.testing.assert_allclose(prod.covariances_, f.expert_covariances_, rtol=1e-9)


def test_split_columns_are_honoured():
    rng = np.random.default_rng(4)
    f1, f2 = random_factor(rng, 2, 3, 1), random_factor(rng, 2, 3, 1)
    X = rng.normal(size=(4, 2))
    a = ProductTaskMP([f1, f2]).fit()
    b = ProductTaskMP([f2, f1], split=[[1], [0]]).fit()
    # pair (i of f1, j of f2) in a == pair (j of f2, i of f1) in b
    ma, mb = a.expert_means(X), b.expert_means(X)
    for i in range(2):
        for j in range(2):
            np.testing.assert_allclose(ma[:, i * 2 + j], mb[:, j * 2 + i], rtol=1e-10)
    np.testing.assert_allclose(a.log_normalizers(X), b.log_normalizers(X)[:, [0, 2, 1, 3]], rtol=1e-10)


def test_fit_split_and_fit_independent_with_real_taskmp():
    from taskmp_drake.taskmp import TaskMP

    rng = np.random.default_rng(5)
    X = rng.uniform(-1, 1, size=(120, 2))
    W = np.column_stack([np.sin(2 * X[:, 0]), np.abs(X[:, 1]), X[:, 0] * X[:, 1]])
    W = W + 0.01 * rng.normal(size=W.shape)
    prod = ProductTaskMP.fit_split(X, W, n_components=[2, 3], random_state=0, max_iter=30)
    assert prod.n_components_ == (2, 3) and prod.n_experts == 6
    assert [c.tolist() for c in prod.columns_] == [[0], [1]]
    assert prod.factors_[0].n_features_in_ == 1 and prod.factors_[1].n_features_in_ == 1
    # factor 1 is a TaskMP on column 1 only: same fit as a direct call with its derived seed
    seed1 = np.random.RandomState(0).randint(np.iinfo(np.int32).max, size=2)[1]
    direct = TaskMP(n_components=3, random_state=int(seed1), max_iter=30).fit(X[:, [1]], W)
    np.testing.assert_allclose(prod.factors_[1].betas_, direct.betas_)
    again = ProductTaskMP.fit_split(X, W, n_components=[2, 3], random_state=0, max_iter=30)
    np.testing.assert_array_equal(again.expert_means(X), prod.expert_means(X))
    # the estimator form: parameters in the constructor, fit(X, y); fit_split is a wrapper of it
    est = ProductTaskMP(n_components=[2, 3], random_state=0, taskmp_params=dict(max_iter=30))
    assert est.fit(X, W) is est
    np.testing.assert_array_equal(est.expert_means(X), prod.expert_means(X))
    np.testing.assert_array_equal(est.expert_log_prob(X, W), prod.expert_log_prob(X, W))
    with pytest.raises(ValueError, match="taskmp_params"):
        ProductTaskMP(taskmp_params=dict(n_components=2)).fit(X, W)

    ind = ProductTaskMP.fit_independent((X[:60, 0], W[:60]), (X[60:, 1:], W[60:]),
                                        n_components=2, random_state=1, max_iter=30)
    assert ind.n_features_in_ == 2 and ind.n_experts == 4
    assert ind.factors_[0].n_features_in_ == 1
    assert ind.expert_means(X).shape == (120, 4, 3)


def test_bad_input():
    rng = np.random.default_rng(6)
    f1 = random_factor(rng, 2, 3, 1)
    with pytest.raises(ValueError, match="same weight dimension"):
        ProductTaskMP([f1, random_factor(rng, 2, 4, 1)]).fit()

    class Unfitted:
        pass

    with pytest.raises(ValueError, match="not fitted"):
        ProductTaskMP([f1, Unfitted()]).fit()
    from taskmp_drake.taskmp import TaskMP

    with pytest.raises(ValueError, match="not fitted"):
        ProductTaskMP([f1, TaskMP(n_components=2)]).fit()
    b1 = FakeTaskMP(f1.betas_, f1.expert_covariances_, basis="Basis(n_basis=10)")
    b2 = FakeTaskMP(f1.betas_, f1.expert_covariances_, basis="Basis(n_basis=12)")
    with pytest.raises(ValueError, match="different bases"):
        ProductTaskMP([b1, b2]).fit()
    prod = ProductTaskMP([f1, random_factor(rng, 2, 3, 1)]).fit()
    with pytest.raises(ValueError, match="expecting 2 features"):
        prod.expert_means(np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        prod.expert_log_prob(np.zeros((3, 2)), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="selects 2 column"):
        ProductTaskMP([f1, f1], split=[[0, 1], [2]]).fit()
    with pytest.raises(ValueError, match="one column selector per factor"):
        ProductTaskMP([f1, f1], split=[[0]]).fit()
    with pytest.raises(ValueError, match="pairs must lie"):
        prod.pair_means(np.zeros((2, 2)), np.array([0, 4]))
    bad = FakeTaskMP(f1.betas_, -f1.expert_covariances_)
    with pytest.raises(ValueError, match="not positive definite"):
        ProductTaskMP([f1, bad]).fit()


def test_basis_check_uses_exact_equality_of_promp_bases():
    from taskmp_drake.promp import Basis, Phase

    rng = np.random.default_rng(7)
    f1 = random_factor(rng, 2, 3, 1)
    same = [FakeTaskMP(f1.betas_, f1.expert_covariances_, basis=Basis(10, width=0.0061728)) for _ in range(2)]
    ProductTaskMP(same).fit()  # equal (distinct objects) bases are accepted
    # widths that agree to the 4 digits of Basis.__repr__ are still different weight spaces
    near = FakeTaskMP(f1.betas_, f1.expert_covariances_, basis=Basis(10, width=0.0061731))
    assert repr(near.basis_) == repr(same[0].basis_)
    with pytest.raises(ValueError, match="different bases"):
        ProductTaskMP([same[0], near]).fit()
    slow = FakeTaskMP(f1.betas_, f1.expert_covariances_, basis=Basis(10, width=0.0061728, phase=Phase(2.0)))
    with pytest.raises(ValueError, match="different bases"):
        ProductTaskMP([same[0], slow]).fit()


def test_invalid_gate_values_are_rejected(pair):
    prod, f1, f2, rng = pair
    X, W = rng.normal(size=(3, 3)), rng.normal(size=(3, 4))

    class NaNGate:
        def log_pair_proba(self, X):
            out = np.log(np.full((len(X), 6), 1 / 6))
            out[1, 2] = np.nan
            return out

    with pytest.raises(ValueError, match="NaN"):
        prod.log_likelihood(X, W, NaNGate())

    class BadFactor(FakeTaskMP):
        def log_gating_proba(self, X):
            return np.full((len(X), 2), np.nan)

    bad = ProductTaskMP([f1, BadFactor(f2.betas_, f2.expert_covariances_, gate_means=f2.gate_means_)]).fit()
    with pytest.raises(ValueError, match="NaN"):
        bad.log_gating_proba(X)


@pytest.mark.parametrize("standardize", [False, True])
def test_product_in_the_common_span_equals_the_full_product(standardize):
    """Factors fitted in the span of the same demonstrations (TaskMP's low_rank): the pair
    Gaussians are computed in p dimensions and lifted exactly; every output equals the product of
    the same factors without the span structure, also for weights off the span."""
    rng = np.random.default_rng(3)
    X = rng.uniform(-1, 1, size=(150, 2))
    F = np.column_stack([np.sin(2 * X[:, 0]), X[:, 1] ** 2, X[:, 0] * X[:, 1], np.cos(X[:, 1])])
    W = F @ rng.normal(size=(4, 12)) + 3.0  # rank 4 (+ offset) in dw = 12
    kw = dict(reg_covar=1e-2, max_iter=30, tol=1e-2, standardize=standardize)
    prod = ProductTaskMP(n_components=[2, 3], random_state=0, taskmp_params=kw).fit(X, W)
    assert prod._span is not None and prod.factors_[0].rank_ == 4
    bases = [f.weight_basis_ for f in prod.factors_]
    for f in prod.factors_:  # the same fitted factors, their span structure hidden
        f.weight_basis_ = None
    full = ProductTaskMP(prod.factors_, split=[[0], [1]]).fit()
    for f, V in zip(prod.factors_, bases):
        f.weight_basis_ = V
    assert full._span is None
    Xt = rng.uniform(-1, 1, size=(40, 2))
    Wt = rng.normal(size=(40, 12)) + 3.0  # off the span
    np.testing.assert_allclose(prod.expert_means(Xt), full.expert_means(Xt), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(prod.expert_log_prob(Xt, Wt), full.expert_log_prob(Xt, Wt), rtol=1e-9)
    np.testing.assert_allclose(prod.expert_log_prob(X, W), full.expert_log_prob(X, W), rtol=1e-9)
    np.testing.assert_allclose(prod.log_normalizers(Xt), full.log_normalizers(Xt), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(prod.covariances_, full.covariances_, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(prod.precisions_, full.precisions_, rtol=1e-8, atol=1e-8)


def test_span_structure_survives_save_and_load(tmp_path):
    from taskmp_drake.taskmp import TaskMP

    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, size=(100, 2))
    W = np.column_stack([np.sin(2 * X[:, 0]), X[:, 1] ** 2, X[:, 0]]) @ rng.normal(size=(3, 9)) + 1.0
    m = TaskMP(2, reg_covar=1e-2, standardize=True, random_state=0).fit(X, W)
    assert m.rank_ == 3
    m.save(tmp_path / "m.npz")
    back = TaskMP.load(tmp_path / "m.npz")
    assert back.rank_ == 3 and back.null_variance_ == m.null_variance_
    np.testing.assert_array_equal(back.weight_basis_, m.weight_basis_)
    # an edited basis (no longer orthonormal) is refused
    with np.load(tmp_path / "m.npz", allow_pickle=False) as data:
        arrays = {k: np.array(data[k]) for k in data.files}
    arrays["weight_basis_"] = arrays["weight_basis_"] * 1.01
    with open(tmp_path / "bad.npz", "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(ValueError, match="orthonormal"):
        TaskMP.load(tmp_path / "bad.npz")


def test_pair_experts_base_serves_the_product(pair):
    """ProductTaskMP's means, prediction and gated likelihood come from the shared PairExperts base."""
    from taskmp_drake.expert_learning import ProductOfMixtures
    from taskmp_drake.expert_source import PairExperts

    prod, f1, f2, rng = pair
    assert isinstance(prod, PairExperts) and issubclass(ProductOfMixtures, PairExperts)
    X = rng.normal(size=(5, 3))
    means = prod.expert_means(X)  # (n, P, dw), by the tuple's factors written out
    for n in range(5):
        for k, (i, j) in enumerate(prod.pair_tuples_):
            P = np.linalg.inv(f1.expert_covariances_[i]) + np.linalg.inv(f2.expert_covariances_[j])
            h = (np.linalg.solve(f1.expert_covariances_[i], f1.betas_[i] @ np.r_[X[n, 0], 1])
                 + np.linalg.solve(f2.expert_covariances_[j], f2.betas_[j] @ np.r_[X[n, 1:], 1]))
            np.testing.assert_allclose(means[n, k], np.linalg.solve(P, h), rtol=1e-9, atol=1e-12)
    pairs = rng.integers(0, prod.n_experts, size=(5, 2))
    np.testing.assert_array_equal(prod.pair_means(X, pairs), means[np.arange(5)[:, None], pairs])
    best = np.argmax(prod.log_gating_proba(X), axis=1)
    np.testing.assert_array_equal(prod.predict_pair(X), best)
    np.testing.assert_array_equal(prod.predict(X), means[np.arange(5), best])
    W = rng.normal(size=(5, 4))
    ref = logsumexp(prod.log_gating_proba(X) + prod.expert_log_prob(X, W), axis=1)
    np.testing.assert_array_equal(prod.log_likelihood(X, W), ref)
    assert prod.score(X, W) == float(np.mean(ref))
    with pytest.raises(TypeError, match="choose"):
        prod.predict(X, gate=object())
