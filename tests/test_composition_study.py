"""Tests of the composition study module (``study/composition.py``): configuration checks, the
selection units and cells (no test seed in a selection cell), the validation choice of gate and
K against hand-made rows, and the "A below f B" claims. The tiny end-to-end run (artefacts, the
selection spy, every summary number rebuilt) is in tests/test_study.py."""

import math

import numpy as np
import pytest

from taskmp_drake import composition as C
from taskmp_drake.study import composition_cell as CC
from taskmp_drake.study import ConfigError, get, make_config
from taskmp_drake.study import composition as SC
from taskmp_drake.study import tables
from taskmp_drake.study.config import StudyConfig
from taskmp_drake.subtask_demos import VARIABILITY


def test_config_presets_and_bad_options():
    full, quick = make_config("composition"), make_config("composition", quick=True)
    assert full.n_factors == [2, 3] and max(full.n_per_primitive) == 500
    assert quick.trials == 1 and quick.n_factors == [2]
    assert set(quick.variability) == {"free-secondary-goal", "hidden-label"}
    # the full preset is what issue 20's Done-when measures (docs/design.md)
    assert set(full.variability) == {"free-secondary-goal", "point-nominal-posture",
                                     "point-deterministic", "hidden-label"} < set(VARIABILITY)
    assert full.spatial_pose and full.trials == 5 and full.n_per_primitive == [500]
    assert SC.combined_tasks(full) == ["task1", "task3", "spatial-pose"]
    assert full.reg_covar is None and quick.reg_covar is None  # chosen on validation
    assert [c.param for c in SC.CHOICES] == ["reg_covar"]
    assert full.tasks == [u["key"] for u in SC.units(full)]
    assert len(full.tasks) == 3 * (2 + 4) * 1 == len(set(full.tasks))
    assert "task3/independent/free-secondary-goal/500" in full.tasks
    again = SC.Config.from_json(full.to_json())
    assert again.fields() == full.fields()
    assert make_config("composition", reg_covar=0.03).reg_covar == 0.03
    for bad, match in ((dict(n_factors=[4]), "n_factors"), (dict(variability=["noisy"]), "variability"),
                       (dict(n_per_primitive=[3, 10], components=[4]), "exceed the smallest"),
                       (dict(n_per_primitive=[3, 10], components=[2], selection_components=[5]),
                        "selection_components"),
                       (dict(trials=51), "trials"), (dict(gates=["knn"]), "unknown option"),
                       (dict(tasks=["task1"]), "no task list")):
        with pytest.raises(ConfigError, match=match):
            make_config("composition", **bad)


def test_cells_cover_the_grid_and_selection_cells_get_no_test_seed(monkeypatch):
    from taskmp_drake import subtask_demos
    from taskmp_drake.study import data

    def refuse(*a, **k):
        raise AssertionError("building a cell list read a demonstration set")

    for mod, name in ((data, "generate_demos"), (subtask_demos, "subtask_demos"),
                      (CC, "subtask_demos"), (CC, "load_demos"), (SC, "prepare_datasets")):
        monkeypatch.setattr(mod, name, refuse)  # the lists are built without any data
    cfg = make_config("composition", quick=True, trials=2)
    n_units = len(cfg.n_factors) * (2 + len(cfg.variability)) * len(cfg.n_per_primitive)
    sel = SC.selection_cells(cfg)
    assert len(sel) == n_units * len(cfg.reg_covar_grid) * len(cfg.selection_components) * 2
    test_seeds = set(cfg.seed_lists()["test"])
    for p in sel:
        assert "test" not in p["seeds"] and "n_test" not in p and p["splits"] == ["validation"]
        flat = [v for v in p["seeds"].values() if isinstance(v, int)] + p["seeds"]["sub"]
        assert not set(flat) & test_seeds
        assert p["methods"] == (["single/best-expert"] if p["mode"] == "single" else ["best-pair"])
    chosen = {"reg_covar": {k: 0.01 for k in cfg.tasks}}
    final = SC.cells(cfg, chosen)
    n_ref = len(SC.reference_units(cfg))
    assert n_ref == len(SC.combined_tasks(cfg))  # one model-free unit per combined task
    assert len(final) == (n_units * len(cfg.components) + n_ref) * 2
    trained = [p for p in final if p["mode"] != "reference"]
    assert all(p["splits"] == list(CC.SPLITS) and p["model"]["reg_covar"] == 0.01 for p in trained)
    assert all(p["conditioning"] == list(C.CONDITIONING) and p["optimality"] for p in final)
    s0, s1 = trained[0]["seeds"], trained[-1]["seeds"]
    flat = lambda s: [s["combined"], *s["sub"], s["gate"], s["model"], s["validation"], s["test"]]  # noqa: E731
    assert len(set(flat(s0))) == len(flat(s0)) and not set(flat(s0)) & set(flat(s1))
    reqs = SC.dataset_requests(cfg)
    assert len(reqs) == len(set(reqs))
    assert ("combined", "task1", 2 * 50, s0["combined"]) in reqs
    assert ("reference", "task1", cfg.n_test, s0["test"]) in reqs
    # the runner prepares the combined and reference sets like every study's, by split
    specs = cfg.dataset_specs()
    assert ("task1", 2 * 50, s0["combined"], "train") in specs
    assert ("task1", cfg.n_validation, s0["validation"], "validation") in specs
    assert ("task1", cfg.n_test, s0["test"], "test") in specs
    assert {(r[1], r[3]) for r in reqs if r[0] != "sub"} == {(sp[0], sp[2]) for sp in specs}
    # the package's seed lists are the trial seeds the cells use
    assert cfg.seed_lists()["test"] == [CC.trial_seeds(cfg.seed, t)["test"] for t in range(2)]


def _rows():
    rows = []
    unit = {"combined": "task1", "mode": "split", "variability": "none", "n_per_primitive": 50}
    # (method, K) -> (validation per trial, test per trial): knn K = 3 wins on validation
    # (median 0.2) but loses on test; discriminative K = 2 ties knn K = 3 on the median
    # (0.2) and comes later, so knn wins the tie; best-pair is never the best non-oracle
    table = {("knn", 2): ([1.0, 1.1], [0.5, 0.5]), ("knn", 3): ([0.1, 0.3], [0.9, 0.8]),
             ("discriminative", 2): ([0.2, 0.2], [0.1, 0.1]),
             ("discriminative", 3): ([0.01, math.nan], [0.1, 0.1]),
             ("best-pair", 2): ([0.001, 0.001], [0.001, 0.001])}
    for (m, K), (val, test) in table.items():
        for split, vals in (("validation", val), ("test", test)):
            for t, v in enumerate(vals):
                rows.append({**unit, "method": m, "n_components": K, "split": split, "mse": v,
                             "trial": t})
    return rows


def test_gate_and_k_chosen_on_validation_only():
    u = {"combined": "task1", "mode": "split", "variability": "none", "n": 50}
    best = SC.select(_rows(), u, SC.non_oracle("split"), [2, 3], 2)
    assert (best["method"], best["n_components"]) == ("knn", 3)  # not the test-best
    assert best["validation_median"] == pytest.approx(0.2)
    # a candidate missing a trial (or with a non-finite one) is not chosen
    assert SC.select(_rows(), u, ["discriminative"], [2, 3], 2)["n_components"] == 2
    assert SC.select(_rows(), u, ["knn"], [2, 3], 3) is None
    assert SC.select(_rows(), {**u, "n": 100}, ["knn"], [2, 3], 2) is None
    assert "best-pair" not in SC.non_oracle("split") and "verified" not in SC.non_oracle("split")
    assert SC.non_oracle("single") == ["single/gating", "single/knn"]
    assert "gaussian+combined" not in SC.non_oracle("independent")


def test_conditioned_methods_are_chosen_by_the_validation_mean_cost_ratio():
    """A conditioned variant's K is chosen by its validation mean cost ratio, not its MSE (which
    sits at the solver's tolerance) nor its median (blind to the tail): K = 3 has the lower MSE
    and the lower median, K = 2 the lower mean."""
    unit = {"combined": "task1", "mode": "split", "variability": "none", "n_per_primitive": 50}
    rows = [{**unit, "method": "knn+cond", "n_components": K, "split": "validation", "trial": t,
             "mse": mse, "cost_ratio_median": med, "cost_ratio_mean": mean}
            for t in range(2) for K, mse, med, mean in ((2, 1e-20, 1.01, 1.02),
                                                        (3, 1e-25, 1.0, 1.2))]
    u = {"combined": "task1", "mode": "split", "variability": "none", "n": 50}
    assert SC.score_column("knn+cond") == "cost_ratio_mean" and SC.score_column("knn") == "mse"
    assert SC.score_column("factor0+cond") == "cost_ratio_mean"
    assert SC.score_column("knn+cond-top3") == "cost_ratio_mean"
    assert SC.select(rows, u, ["knn+cond"], [2, 3], 2)["n_components"] == 2
    assert C.base_method("knn+cond-top3") == "knn"
    assert C.base_method("knn+cond2") == "knn" and C.base_method("knn") == "knn"


def test_claim_with_a_factor_is_judged_on_a_over_f_b():
    rows = [{"m": m, "trial": t, "split": "test", "mse": v}
            for t in range(6) for m, v in (("a", 1.5 * (1 + 0.01 * t)), ("b", 1.0))]
    spec = tables.claims_table("t", [("a < 2 b", {"m": "a", "split": "test"},
                                      {"m": "b", "split": "test"}, 2.0),
                                     ("a < b", {"m": "a", "split": "test"},
                                      {"m": "b", "split": "test"})])
    assert spec["claims"][0]["factor"] == 2.0 and "factor" not in spec["claims"][1]
    within = tables.compare_claim(rows, spec["claims"][0]["a"], spec["claims"][0]["b"], "mse", 2.0)
    plain = tables.compare_claim(rows, spec["claims"][1]["a"], spec["claims"][1]["b"], "mse")
    assert within["verdict"] == "holds" and plain["verdict"] == "fails"
    assert within["ratio"] == pytest.approx(plain["ratio"]) and within["ratio"] == pytest.approx(
        np.exp(np.mean(np.log([1.5 * (1 + 0.01 * t) for t in range(6)]))))
    text = tables.render(spec, rows)
    assert text.count("holds") == 1 and text.count("fails") == 1
    with pytest.raises(ValueError, match="factor"):
        tables.claims_table("t", [("x", {"split": "test"}, {"split": "test"}, -1)])


def test_module_has_the_study_interface():
    mod = get("composition")
    assert mod is SC and issubclass(SC.Config, StudyConfig)
    for name in ("NAME", "CHOICES", "selection_cells", "selection_cell", "cells", "cell", "report"):
        assert hasattr(mod, name), name


def test_cost_claims_compare_at_equal_number_of_candidates():
    """The composition with m candidates is compared with each factor alone with the same m
    (``factor<f>+cond-top3`` beside ``+cond-top3``; the single-candidate rows labelled m = 1)
    and with the one-start local IK; factor-alone methods follow the conditioning asked for."""
    assert C.factor_alone_suffixes(["+cond1", "+cond-top3"]) == ["+cond", "+cond-top3"]
    assert C.factor_alone_suffixes(["+cond2"]) == ["+cond"]
    assert C.factor_alone_methods(2, list(C.CONDITIONING)) == [
        "factor0+cond", "factor0+cond-top3", "factor1+cond", "factor1+cond-top3"]
    assert C.candidates_of("knn+cond-top3") == 3 and C.candidates_of("factor1+cond") == 1
    cfg = make_config("composition", quick=True, variability=["free-secondary-goal"])
    u = [x for x in SC.units(cfg) if x["mode"] == "independent" and x["n"] == 50][0]
    assert set(C.factor_alone_methods(2, cfg.conditioning)) <= set(SC.unit_methods(cfg, u))
    pick = lambda m: {"method": m, "n_components": 2, "validation_median": 1.0}  # noqa: E731
    ref = {"combined": "task1", "mode": "reference", "variability": "none", "n": 0}
    sel = {u["key"]: {"unit": u, "best_conditioned_by": {"+cond": pick("knn+cond"),
                                                         "+cond-top3": pick("knn+cond-top3")},
                      "per_method": {m: pick(m) for m in SC.unit_methods(cfg, u)}},
           "task1/reference": {"unit": ref, "per_method": {"local-ik": pick("local-ik")}}}

    def method_side(comb, mode, var, n, method):
        e = sel[SC.unit_key(comb, mode, var, n) if mode != "reference" else f"{comb}/reference"]
        return {"split": "test", **SC._where(e["unit"], e["per_method"][method])}

    claims = SC._cost_claims(cfg, sel, "task1", "free-secondary-goal", method_side)
    pairs = [(a["method"], b["method"]) for _, a, b in claims]
    assert pairs == [("knn+cond", "factor0+cond"), ("knn+cond", "factor1+cond"),
                     ("knn+cond", "local-ik"), ("knn+cond-top3", "factor0+cond-top3"),
                     ("knn+cond-top3", "factor1+cond-top3"), ("knn+cond-top3", "local-ik")]
    assert all(("m = 3 candidates" in t) == ("top3" in a["method"]) for t, a, _ in claims)
