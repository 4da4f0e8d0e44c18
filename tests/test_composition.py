"""Tests of taskmp_drake.composition: the independent path reads no combined demonstration, products
of three (K^3 tuples) against an explicit per-tuple computation, every mode runs."""

import numpy as np
import pytest

from taskmp_drake import composition as C
from taskmp_drake.evaluation import constraint_errors

MODEL = {"ridge": 1e-6, "reg_covar": 3e-2, "standardize": True, "tol": 1e-4, "max_iter": 30, "n_init": 1}


class CombinedRefused(AssertionError):
    pass


@pytest.fixture(scope="module")
def loader(tmp_path_factory):
    return C.make_loader(cache_dir=tmp_path_factory.mktemp("composition_cache"))


def _guarded(load):
    """A loader that serves sub-task sets only; any request for combined demonstrations raises."""
    def guarded(kind, *args):
        if kind != "sub":
            raise CombinedRefused(f"the independent path asked for {kind} demonstrations {args}")
        return load(kind, *args)
    return guarded


def _cell(mode, M, variability="nominal-posture", methods=None, n=16, K=2):
    return dict(mode=mode, n_factors=M, variability=variability, n=n, n_max=n, n_components=K,
                methods=methods or C.METHODS.get(mode, ()), model=MODEL, criterion="constraint", n_gate=30,
                n_validation=10, n_test=12, seeds=C.trial_seeds(0, 0), trial=0)


@pytest.mark.parametrize("M", [2, 3])
def test_independent_path_never_reads_combined_demonstrations(loader, M):
    methods = [m for m in C.METHODS["independent"] if m != "gaussian+combined"]
    rows = C.composition_cell(_cell("independent", M, methods=methods), _guarded(loader))
    assert {r["method"] for r in rows} == set(methods)
    assert {r["split"] for r in rows} == {"train", "validation", "test"}
    assert all(not r["uses_combined_demos"] and np.isfinite(r["mse"]) for r in rows)
    assert rows[0]["n_tuples"] == 2**M and rows[0]["n_total_demos"] == M * 16
    # the oracle is a lower bound of every gate under its own criterion (constraint) -- on the
    # test split the chosen tuples' task MSE is reported, so compare the constraint MSE
    test = {r["method"]: r["constraint_mse"] for r in rows if r["split"] == "test"}
    assert all(test["best-pair"] <= v + 1e-12 for v in test.values())
    # the Gaussian gate needs combined demonstrations: asking for it must reach the guard
    with pytest.raises(CombinedRefused):
        C.composition_cell(_cell("independent", M, methods=["gaussian+combined"]), _guarded(loader))


def test_three_factor_tuple_errors_match_explicit_products(loader):
    from taskmp_drake.gates import pair_errors
    from taskmp_drake.product import ProductTaskMP
    from taskmp_drake.tasks import make_task

    sets = [loader("sub", "task3", m, "nominal-posture", 16, 10 + m) for m in range(3)]
    prod = ProductTaskMP.fit_independent(*[(d.X, d.W) for d in sets], n_components=[2, 3, 2],
                                         random_state=0, **MODEL)
    assert prod.n_experts == 12 and prod.pair_tuples_.shape == (12, 3)
    task, basis = make_task("task3"), sets[0].basis
    X = task.sample(7, 3)
    E = pair_errors(prod, X, task, basis)  # batched over 7 x 12
    for t, (i, j, k) in enumerate(prod.pair_tuples_):
        prec, info = 0, 0
        for f, e, col in zip(prod.factors, (i, j, k), range(3)):
            cov = f.expert_covariances_[e]
            mu = f.betas_[e] @ np.column_stack([X[:, col], np.ones(7)]).T  # (dw, 7)
            prec = prec + np.linalg.inv(cov)
            info = info + np.linalg.solve(cov, mu)
        mean = np.linalg.solve(prec, info).T  # (7, dw)
        np.testing.assert_allclose(E[:, t], constraint_errors(task, basis, mean, X).sum(1),
                                   rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("mode", ["single", "split"])
def test_single_and_split_run_on_combined_demonstrations(loader, mode):
    rows = C.composition_cell(_cell(mode, 2, n=12), loader)
    assert {r["method"] for r in rows} == set(C.METHODS[mode])
    assert all(r["uses_combined_demos"] and r["variability"] == "none" for r in rows)
    total = {"single": 24, "split": 12}[mode]
    assert rows[0]["n_total_demos"] == total


def test_bad_cells(loader):
    with pytest.raises(ValueError, match="mode"):
        C.composition_cell(_cell("joint", 2), loader)
    with pytest.raises(ValueError, match="n_factors"):
        C.composition_cell(_cell("split", 4), loader)
    with pytest.raises(ValueError, match="kind"):
        loader("both", "task1", 3, 0)


@pytest.mark.parametrize("mode", ["split", "independent"])
def test_spatial_pose_cell_position_times_orientation(loader, mode):
    """The combined task can be named: spatial-pose splits into its 3-D position and orientation
    factors (fit_split on the sub-tasks' columns, fit_independent on their own demos)."""
    p = _cell(mode, 2, variability="deterministic", n=12)
    p["combined"] = "spatial-pose"
    p["methods"] = ["product-of-gatings", "best-pair"]
    rows = C.composition_cell(p, loader)
    assert {r["method"] for r in rows} == {"product-of-gatings", "best-pair"}
    assert all(np.isfinite(r["mse"]) for r in rows)
    assert rows[0]["n_tuples"] == 4
