"""Tests of taskmp_drake.composition: the independent path reads no combined demonstration, products
of three (K^3 tuples) against an explicit per-tuple computation, every mode runs, selection-style
cells read no test task.

Demonstrations dominate the cost: every test reads the sets of trial 0 (seeds
``trial_seeds(0, 0)``, N = 8 per primitive, free-secondary-goal sub-task sets) from one session cache,
the same sets as the composition study's tiny run in tests/test_study.py."""

import numpy as np
import pytest

from taskmp_drake.study import composition_cell as C
from taskmp_drake.evaluation import constraint_errors

MODEL = {"ridge": 1e-6, "reg_covar": 3e-2, "standardize": True, "tol": 1e-4, "max_iter": 30, "n_init": 1}


class CombinedRefused(AssertionError):
    pass


N = 8
VARIABILITY = "free-secondary-goal"


@pytest.fixture(scope="module")
def loader(composition_cache):
    return C.make_loader(cache_dir=composition_cache)


def _cell(mode, M, variability=VARIABILITY, methods=None, n=N, K=2):
    return dict(mode=mode, n_factors=M, variability=variability, n=n, n_max=N, n_components=K,
                methods=methods or C.METHODS.get(mode, ()), model=MODEL, criterion="constraint", n_gate=12,
                n_validation=6, n_test=7, seeds=C.trial_seeds(0, 0), trial=0)


def _refuse_combined_generation(monkeypatch, combined):
    """Every demonstration generator the loader can reach (``generate_demos`` as imported by
    ``study.data`` and by ``subtask_demos``) raises when asked for the combined task, whatever
    the cache holds: the guard sits on the call, not on the loader's ``kind``."""
    from taskmp_drake import demos, subtask_demos
    from taskmp_drake.study import data

    real = demos.generate_demos

    def guarded(task, *args, **kwargs):
        name = task if isinstance(task, str) else task.name
        if name == combined:
            raise CombinedRefused(f"combined demonstrations of {name} were generated or read")
        return real(task, *args, **kwargs)

    monkeypatch.setattr(data, "generate_demos", guarded)
    monkeypatch.setattr(subtask_demos, "generate_demos", guarded)


@pytest.mark.parametrize("M", [2, pytest.param(3, marks=pytest.mark.slow)])
def test_independent_path_never_reads_combined_demonstrations(loader, M, monkeypatch):
    _refuse_combined_generation(monkeypatch, C.COMBINED[M])
    methods = [m for m in C.METHODS["independent"] if m != "gaussian+combined"]
    rows = C.composition_cell(_cell("independent", M, methods=methods), loader)
    assert {r["method"] for r in rows} == set(methods)
    assert {r["split"] for r in rows} == {"train", "validation", "test"}
    assert all(not r["uses_combined_demos"] and np.isfinite(r["mse"]) for r in rows)
    assert rows[0]["n_tuples"] == 2**M and rows[0]["n_total_demos"] == M * N
    # the oracle is a lower bound of every gate under its own criterion (constraint) -- on the
    # test split the chosen tuples' task MSE is reported, so compare the constraint MSE
    test = {r["method"]: r["constraint_mse"] for r in rows if r["split"] == "test"}
    assert all(test["best-pair"] <= v + 1e-12 for v in test.values())
    # the guard can fail: the Gaussian gate and the hidden-label reference read combined demos
    with pytest.raises(CombinedRefused):
        C.composition_cell(_cell("independent", M, methods=["gaussian+combined"]), loader)
    with pytest.raises(CombinedRefused):
        C.composition_cell(_cell("independent", M, variability="hidden-label",
                                 methods=["product-of-gatings"]), loader)


@pytest.mark.slow
def test_three_factor_tuple_errors_match_explicit_products(loader):
    from taskmp_drake.gates import pair_errors
    from taskmp_drake.product import ProductTaskMP
    from taskmp_drake.tasks import make_task

    seeds = C.trial_seeds(0, 0)["sub"]  # the sets of the M = 3 independent test
    sets = [loader("sub", "task3", m, VARIABILITY, N, seeds[m]) for m in range(3)]
    prod = ProductTaskMP.fit_independent(*[(d.X, d.W) for d in sets], n_components=[2, 3, 2],
                                         random_state=0, **MODEL)
    assert prod.n_experts == 12 and prod.pair_tuples_.shape == (12, 3)
    task, basis = make_task("task3"), sets[0].basis
    X = task.sample(7, 3)
    E = pair_errors(prod, X, task, basis)  # batched over 7 x 12
    for t, (i, j, k) in enumerate(prod.pair_tuples_):
        prec, info = 0, 0
        for f, e, col in zip(prod.factors_, (i, j, k), range(3)):
            cov = f.expert_covariances_[e]
            mu = f.betas_[e] @ np.column_stack([X[:, col], np.ones(7)]).T  # (dw, 7)
            prec = prec + np.linalg.inv(cov)
            info = info + np.linalg.solve(cov, mu)
        mean = np.linalg.solve(prec, info).T  # (7, dw)
        np.testing.assert_allclose(E[:, t], constraint_errors(task, basis, mean, X).sum(1),
                                   rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("mode", [pytest.param("single", marks=pytest.mark.slow), "split"])
def test_single_and_split_run_on_combined_demonstrations(loader, mode):
    rows = C.composition_cell(_cell(mode, 2, n=6), loader)  # a prefix of the N-per-primitive set
    assert {r["method"] for r in rows} == set(C.METHODS[mode])
    assert all(r["uses_combined_demos"] and r["variability"] == "none" for r in rows)
    total = {"single": 12, "split": 6}[mode]
    assert rows[0]["n_total_demos"] == total
    # train = the 2 x 6 demonstrations (single) / the 12 gate tasks (split)
    assert all(r["n_points"] == {"train": 12, "validation": 6, "test": 7}[r["split"]] for r in rows)


def test_validation_only_cell_samples_no_test_task(loader, monkeypatch):
    """A cell asked for the validation split alone (the study's selection cells) needs no test
    seed, samples no test task and no gate task, and returns validation rows only."""
    from taskmp_drake.tasks import Task

    p = _cell("split", 2, methods=["best-pair"])
    test_seed, gate_seed = p["seeds"]["test"], p["seeds"]["gate"]
    p["seeds"] = {k: v for k, v in p["seeds"].items() if k != "test"}
    p["splits"] = ["validation"]
    del p["n_test"]
    sampled = []
    real = Task.sample

    def spy(self, n, random_state=None):
        sampled.append(random_state)
        return real(self, n, random_state)

    monkeypatch.setattr(Task, "sample", spy)
    rows = C.composition_cell(p, loader)
    assert [(r["method"], r["split"]) for r in rows] == [("best-pair", "validation")]
    assert sampled == [p["seeds"]["validation"]] and test_seed not in sampled \
        and gate_seed not in sampled
    with pytest.raises(ValueError, match="splits"):
        C.composition_cell({**p, "splits": ["holdout"]}, loader)


def test_bad_cells(loader):
    with pytest.raises(ValueError, match="mode"):
        C.composition_cell(_cell("joint", 2), loader)
    with pytest.raises(ValueError, match="n_factors"):
        C.composition_cell(_cell("split", 4), loader)
    with pytest.raises(ValueError, match="kind"):
        loader("both", "task1", 3, 0)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["split", "independent"])
def test_spatial_pose_cell_position_times_orientation(loader, mode):
    """The combined task can be named: spatial-pose splits into its 3-D position and orientation
    factors (fit_split on the sub-tasks' columns, fit_independent on their own demos)."""
    p = _cell(mode, 2, variability="deterministic")
    p["combined"] = "spatial-pose"
    p["methods"] = ["product-of-gatings", "best-pair"]
    rows = C.composition_cell(p, loader)
    assert {r["method"] for r in rows} == {"product-of-gatings", "best-pair"}
    assert all(np.isfinite(r["mse"]) for r in rows)
    assert rows[0]["n_tuples"] == 4


def test_factor_alone_top_m_matches_an_explicit_loop(loader):
    """``factor<m>+cond-top3`` (equal budget beside the composition's ``+cond-top3``): for every
    test point the factor's gating's 3 most probable experts (ranked here by a plain loop) are
    conditioned on the combined task (one batch of every point's candidates, as the composition's
    are), and a loop keeps the cheapest that meets the task (else the smallest residual); FK per
    query = every candidate's conditioning + one check each. The cell's rows must equal it."""
    from taskmp_drake import conditioning as CD
    from taskmp_drake.composition import CONDITIONING, CONVERGED_STEPS
    from taskmp_drake.demos import via_limits
    from taskmp_drake.gates import as_expert_source
    from taskmp_drake.optimality import trajectory_cost
    from taskmp_drake.product import ProductTaskMP
    from taskmp_drake.study.evaluate import optimality_rows
    from taskmp_drake.tasks import make_task

    K, s = 3, C.trial_seeds(0, 0)
    p = {**_cell("independent", 2, methods=["product-of-gatings"], K=K),
         "conditioning": ["+cond", "+cond-top3"], "factor_alone": True, "optimality": True,
         "splits": ["validation", "test"],
         # reference sets of their own: tests/test_study.py's tiny run must still generate (and
         # so sample) its test tasks from the shared session cache
         "n_validation": 5, "n_test": 9}
    rows = C.composition_cell(p, loader)
    names = {r["method"] for r in rows}
    assert {"factor0+cond", "factor1+cond", "factor0+cond-top3", "factor1+cond-top3"} <= names
    task = make_task("task1")
    ref = loader("reference", "task1", p["n_test"], s["test"])
    subsets = [loader("sub", "task1", m, VARIABILITY, N, s["sub"][m]) for m in range(2)]
    product = ProductTaskMP.fit_independent(*[(d.X, d.W) for d in subsets], n_components=[K] * 2,
                                            random_state=s["model"], **MODEL)
    basis, limits, X = ref.basis, via_limits(task), ref.X
    m_top = CONDITIONING["+cond-top3"][1]
    for m, f in enumerate(product.factors_):
        cols, src = product.columns_[m], as_expert_source(f)
        logp = f.log_gating_proba(X[:, cols])
        ranked = [sorted(range(K), key=lambda k: (-logp[i, k], k))[:m_top] for i in range(len(X))]
        idx = np.array([k for r in ranked for k in r])
        Xr = np.repeat(X, m_top, axis=0)
        Wc, info = CD.condition(task, basis, src.pair_means(Xr[:, cols], idx),
                                f.expert_covariances_, Xr, cov_index=idx,
                                steps=CONVERGED_STEPS, limits=limits)
        W, fk = [], []
        for i in range(len(X)):
            best, fk_i = None, 0
            for j in range(m_top):
                w = Wc[i * m_top + j]
                fk_i += int(info["fk_evaluations"][i * m_top + j]) + 1
                q = w @ CD.via_map(task, basis).T
                resid = float(np.abs(task.residual(q[None], X[i:i + 1])).max())
                cost = float(trajectory_cost(basis, w[None], task.n_links)[0])
                ok = resid <= CD.FEASIBLE_TOL
                key = (not ok, cost if ok else resid)
                if best is None or key < best[0]:  # ties: the earlier candidate
                    best = (key, w)
            W.append(best[1])
            fk.append(fk_i)
        want = optimality_rows("loop", task, basis, lambda X: (np.array(W), np.array(fk, float)),
                               {"test": X}, {"test": ref}, {})[0]
        got = next(r for r in rows if r["method"] == f"factor{m}+cond-top3" and r["split"] == "test")
        assert got["fk_per_query"] == want["fk_per_query"]
        for col in ("solved", "cost_ratio_median", "cost_ratio_p95", "cost_ratio_mean",
                    "branch_ok", "mse"):
            np.testing.assert_allclose(got[col], want[col], rtol=1e-9, atol=1e-15, err_msg=col)
