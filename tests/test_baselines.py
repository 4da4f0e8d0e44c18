"""Baselines from outside the thesis (issue 21): the Gauss-Newton step against an independent
least-squares solve, the weight-space posture shift, every registered baseline on a small set,
and the single study's verified gate getting the chosen prior (issue 26)."""

import numpy as np
import pytest

from taskmp_drake import gates as G
from taskmp_drake.baselines import (BASELINES, _WeightCoordinates, fit_baseline,
                                    gauss_newton_steps, posture_shift_weights, via_postures)
from taskmp_drake.demos import generate_demos
from taskmp_drake.evaluation import task_errors
from taskmp_drake.promp import Basis
from taskmp_drake.study import single
from taskmp_drake.study.context import gate_config
from taskmp_drake.tasks import make_task


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    d = tmp_path_factory.mktemp("demos")
    kw = dict(progress=False, polish="verify", cache_dir=d)
    return {s: generate_demos("task2", n, seed, **kw)
            for s, n, seed in (("train", 60, 11), ("validation", 20, 12), ("test", 20, 13))}


def test_gauss_newton_step_is_the_min_norm_least_squares_step():
    task = make_task("task1")
    rng = np.random.RandomState(0)
    q = rng.uniform(-1, 1, (5, task.n_links))
    X = task.sample(5, 1)
    r, J = task.residual_and_jacobian(q, X)
    want = np.stack([q[n] - np.linalg.lstsq(J[n], r[n], rcond=None)[0] for n in range(5)])
    np.testing.assert_allclose(gauss_newton_steps(task, q, X, 1), want, atol=1e-10)
    np.testing.assert_array_equal(gauss_newton_steps(task, q, X, 0), q)
    with pytest.raises(ValueError, match="n_steps"):
        gauss_newton_steps(task, q, X, -1)


def test_gauss_newton_converges_quadratically_near_a_solution(sets):
    tr = sets["train"]
    q0 = tr.q_v[:10] + 1e-3 * np.random.RandomState(1).randn(10, tr.q_v.shape[1])
    res = [np.abs(tr.task.residual(gauss_newton_steps(tr.task, q0, tr.X[:10], k), tr.X[:10])).max()
           for k in range(3)]
    assert res[1] < 1e-2 * res[0] and res[2] < 1e-2 * res[1]  # quadratic: each step squares


def test_posture_shift_moves_the_via_posture_exactly():
    b = Basis(10)
    e = posture_shift_weights(b, 0.5)
    assert abs(b.features(np.array([0.5]))[0] @ e - 1.0) < 1e-14


def test_weight_coordinates_round_trip(sets):
    W = sets["train"].W
    c = _WeightCoordinates().fit(W)
    assert c.basis.shape[0] <= sets["train"].q_v.shape[1]
    np.testing.assert_allclose(c.back(c.forward(W)), W, atol=1e-12)


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_every_baseline_predicts_weights(sets, name):
    tr, va, te = sets["train"], sets["validation"], sets["test"]
    ctx = {"task": tr.task, "basis": tr.basis, "random_state": 11, "solver_seed": 13}
    est, seconds = fit_baseline(name, ctx, tr.X, tr.W, va.X, va.W)
    W = est.predict(te.X)
    assert W.shape == te.W.shape and np.all(np.isfinite(W)) and seconds >= 0
    mse = np.mean(np.sum(task_errors(te.task, te.basis, W, te.X), axis=1))
    assert mse < np.mean(np.sum((te.X - te.X.mean(0)) ** 2, axis=1))  # better than the mean
    if name == "online":  # the solver with the test set's seed reproduces the test demos
        np.testing.assert_allclose(W, te.W, atol=1e-8)
    if name.startswith("nearest"):  # the via posture moved by GN steps from the nearest demo
        assert mse < 1e-3


def test_nearest_with_zero_steps_is_the_nearest_demo(sets):
    from taskmp_drake.baselines import NearestIKBaseline

    tr = sets["train"]
    est = NearestIKBaseline({"task": tr.task, "basis": tr.basis, "random_state": 0}, 0).fit(tr.X, tr.W)
    np.testing.assert_allclose(est.predict(tr.X[:5]), tr.W[:5], atol=1e-12)
    np.testing.assert_allclose(via_postures(tr.task, tr.basis, tr.W[:5]), tr.q_v[:5], atol=1e-12)


def test_unknown_baseline():
    with pytest.raises(ValueError, match="unknown baseline"):
        fit_baseline("svr", {}, np.zeros((2, 1)), np.zeros((2, 1)), None, None)


def test_single_study_verified_gate_gets_the_chosen_prior(sets):
    """Issue 26: the verified gate's Gaussian gate is built with the cell's reg_covar,
    standardised, not GaussianGate's defaults (1e-6, unstandardised)."""
    tr = sets["train"]
    p = {"criterion": "constraint", "model_seed": 1, "knn_neighbors": 3, "n_candidates": 3,
         "model": {"reg_covar": 3e-2, "standardize": True}}
    gate = G.GATES["verified"].build(gate_config(p), tr.task, tr.basis, len(tr.X))
    inner = gate.gate
    assert isinstance(inner, G.GaussianGate) and inner.reg_covar == 3e-2 and inner.standardize is True


@pytest.mark.parametrize("study", ["single", "combination"])
def test_quick_and_full_runs_have_a_cell_for_every_baseline_and_the_floor(study):
    from taskmp_drake.study import get, make_config

    for quick in (True, False):
        cfg = make_config(study, quick=quick)
        # issue 21: the single study's quick run has a row for every baseline; the combination's
        # quick run leaves out the MLP (its fit is most of a smoke run's baseline time)
        drop = quick and study == "combination"
        assert cfg.baseline_methods == [b for b in BASELINES if not drop or b != "mlp"]
        chosen = {"reg_covar": {t: 1e-2 for t in cfg.tasks},
                  "knn_neighbors": {t: 3 for t in cfg.tasks}}
        cells = [c for c in get(study).cells(cfg, chosen) if "baseline" in c]
        for task in cfg.tasks:
            for t in range(cfg.trials):
                names = [c["baseline"] for c in cells if c["task"] == task and c["trial"] == t]
                assert sorted(names) == sorted(["demo-weights", *cfg.baseline_methods])


def test_selected_k_rows_pick_each_trials_validation_minimum():
    from taskmp_drake.study.baselines import selected_k_rows

    val = {0: {1: 3.0, 2: 1.0, 3: 2.0}, 1: {1: 0.5, 2: 1.0, 3: 0.5}}
    rows = [{"task": "t", "method": "gating", "trial": tr, "n_components": k, "split": s,
             "mse": val[tr][k] if s == "validation" else 10 * k + tr}
            for tr in val for k in (1, 2, 3) for s in ("validation", "test")]
    out = selected_k_rows(rows, {"gating"})
    test = {r["trial"]: r for r in out if r["split"] == "test"}
    assert test[0]["n_components"] == 2 and test[1]["n_components"] == 1  # ties: the smaller K
    assert {r["method"] for r in out} == {"gating@val-K"} and len(out) == 4


def test_jump_mask_against_brute_force():
    from taskmp_drake.study.baselines import jump_mask

    rng = np.random.RandomState(3)
    Xtr, Xte = rng.randn(40, 2) * [1.0, 5.0], rng.randn(15, 2) * [1.0, 5.0]
    f = lambda X: np.where(X[:, :1] > 0, 1.0, -1.0) * np.ones((1, 3))  # noqa: E731  a jump at 0
    qtr, qte = f(Xtr), f(Xte)
    m = jump_mask(Xtr, qtr, Xte, qte, threshold=1.0, n_neighbours=5)
    Z = lambda X: (X - Xtr.mean(0)) / Xtr.std(0)  # noqa: E731
    for i in range(len(Xte)):
        d = np.linalg.norm(Z(Xtr) - Z(Xte[i:i + 1]), axis=1)
        near = np.argsort(d)[:5]
        assert m[i] == any(np.linalg.norm(qtr[j] - qte[i]) > 1.0 for j in near)
    assert m.any() and not m.all()


def test_with_ik_moves_a_prediction_towards_its_task(sets):
    from taskmp_drake.baselines import with_ik

    tr, te = sets["train"], sets["test"]
    W0 = np.repeat(tr.W[:1], len(te.X), axis=0)  # one posture for every query
    err = lambda W: np.mean(np.sum(task_errors(te.task, te.basis, W, te.X), axis=1))  # noqa
    W2 = with_ik(lambda X: W0, te.task, te.basis, 2)(te.X)
    assert err(W2) < 1e-2 * err(W0)
    np.testing.assert_allclose(with_ik(lambda X: te.W, te.task, te.basis, 1)(te.X), te.W,
                               atol=1e-9)  # a solution stays put
    assert single.split_ik("gating+ik2") == ("gating", 2) and single.split_ik("knn") == ("knn", 0)


def test_a_baseline_cell_of_the_same_inputs_is_computed_once_per_process(sets, monkeypatch):
    """The single and combination studies share Task1's baseline cells: the second study's cell
    (other study fields, same inputs) returns the first's rows without fitting again, while a
    cell with another seed fits anew; the reused rows are equal copies, not the same objects."""
    from taskmp_drake.study import baselines as SB

    fits = []

    def counting(*args, **kwargs):
        fits.append(args[0])
        return fit_baseline(*args, **kwargs)

    monkeypatch.setattr(SB, "fit_baseline", counting)
    monkeypatch.setattr(SB, "_COMPUTED", {})
    monkeypatch.setattr(SB, "cell_data", lambda p, splits, run: (sets, sets["train"].X,
                                                                 sets["train"].W))
    p = {"study": "single", "baseline": "knn-regression", "trial": 0, "model_seed": 11,
         "test_seed": 13, "demos": {"n_basis": 10, "n_times": 100}, "task": "task2"}
    first = SB.cell(p)
    again = SB.cell({**p, "study": "combination", "n_used": len(sets["train"].X)})
    assert fits == ["knn-regression"]
    assert len(again) == len(first) and again is not first and again[0] is not first[0]
    for a, b in zip(again, first):
        assert {k: v for k, v in a.items() if k != "artefacts"} == \
            {k: v for k, v in b.items() if k != "artefacts"}
        for k, v in b.get("artefacts", {}).items():
            assert a["artefacts"][k] is not v
            np.testing.assert_array_equal(a["artefacts"][k], v)
    SB.cell({**p, "model_seed": 12})
    assert fits == ["knn-regression"] * 2


def test_baseline_context_defaults_are_the_demonstration_defaults():
    import inspect

    from taskmp_drake.baselines import BaselineContext
    from taskmp_drake.demos import generate_demos

    sig = inspect.signature(generate_demos).parameters
    ctx = BaselineContext(task=None, basis=None, random_state=0)
    assert (ctx.n_times, ctx.ridge, ctx.weight_fit) == (
        sig["n_times"].default, sig["ridge"].default, sig["weight_fit"].default)
    with pytest.raises(TypeError, match="random_state"):
        BaselineContext(task=None, basis=None)  # no hidden seed
    with pytest.raises(TypeError, match="BaselineContext or a dict"):
        BaselineContext.of(["task"])
