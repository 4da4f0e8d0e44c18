"""Tests of the composition study (``study/composition.py`` on ``composition_study``): configuration
checks, cells, selection on validation, paired bootstrap intervals, and (slow) a tiny end-to-end
run with every artefact."""

import csv

import numpy as np
import pytest

from taskmp_drake import composition_study as CS
from taskmp_drake.study import ConfigError, make_config, run_study
from taskmp_drake.subtask_demos import VARIABILITY


def test_config_presets_and_bad_options():
    full, quick = make_config("composition"), make_config("composition", quick=True)
    assert full.n_factors == [2, 3] and max(full.n_per_primitive) == 500 and full.trials == 5
    assert quick.trials == 1 and set(quick.variability) == set(VARIABILITY)
    assert full.reg_covar == 0.03
    with pytest.raises(ConfigError, match="n_factors"):
        make_config("composition", n_factors=[4])
    with pytest.raises(ConfigError, match="variability"):
        make_config("composition", variability=["noisy"])
    with pytest.raises(ConfigError, match="exceed the smallest"):
        make_config("composition", n_per_primitive=[3, 10], components=[4])
    with pytest.raises(ConfigError, match="fixed covariance prior"):
        make_config("composition", reg_covar=None)
    with pytest.raises(ConfigError, match="unknown option"):
        make_config("composition", gates=["knn"])


def test_cells_cover_the_grid_with_distinct_seeds():
    cfg = make_config("composition", quick=True, trials=2).study_dict()
    cells = CS.make_cells(cfg)
    variants = 2 + len(cfg["variability"])  # single, split, one independent per variability
    assert len(cells) == 2 * len(cfg["n_factors"]) * variants * len(cfg["sizes"]) * len(cfg["components"])
    s0, s1 = cells[0]["seeds"], cells[-1]["seeds"]
    flat = lambda s: [s["combined"], *s["sub"], s["gate"], s["model"], s["validation"], s["test"]]  # noqa: E731
    assert len(set(flat(s0))) == len(flat(s0)) and not set(flat(s0)) & set(flat(s1))
    reqs = CS.dataset_requests(cfg)
    assert len(reqs) == len(set(reqs))
    assert ("combined", "task3", 3 * 50, s0["combined"]) in reqs


def _rows():
    rng = np.random.default_rng(0)
    rows = []
    for K, val, test in ((2, 1.0, 0.5), (3, 0.2, 0.9)):  # K = 3 wins on validation, loses on test
        for split, v in (("validation", val), ("test", test)):
            for trial in range(2):
                r = {"mode": "split", "n_factors": 2, "variability": "none", "n_per_primitive": 50,
                     "method": "knn", "n_components": K, "split": split, "mse": v, "trial": trial}
                if split == "test":
                    r["artefacts"] = {"test_errors": rng.exponential(v, size=20)}
                rows.append(r)
    return rows


def test_selection_uses_validation_only():
    best = CS.select(_rows(), "split", 2, "none", 50, ["knn"])
    assert best["n_components"] == 3 and best["test_mse"] == 0.9
    assert best["test_errors"].shape == (40,)
    assert CS.select(_rows(), "split", 2, "none", 100, ["knn"]) is None


def test_paired_ratio_interval_contains_truth_and_is_paired():
    rng = np.random.default_rng(1)
    b = rng.exponential(1.0, size=400)
    r, lo, hi = CS._paired_ratio(2.0 * b, b)  # exactly 2 at every point: a degenerate interval
    assert r == pytest.approx(2.0) and lo == pytest.approx(2.0) and hi == pytest.approx(2.0)
    a = rng.exponential(2.0, size=400)
    r, lo, hi = CS._paired_ratio(a, b)
    assert lo < r < hi and lo < 2.0 < hi * 1.3


@pytest.mark.slow
def test_tiny_run_writes_every_artefact(tmp_path):
    cfg = make_config("composition", quick=True, n_per_primitive=[12], components=[2], n_gate=20,
                      n_validation=8, n_test=10, cache_dir=tmp_path / "cache")
    res = run_study(cfg, out=tmp_path / "out", progress=False, n_jobs=1)
    files = set(res["files"])
    assert {"config.json", "cells.jsonl", "results.csv", "composition_error_vs_demos.png",
            "run.rrd", "run.mcap", "summary.md"} <= files
    with open(res["run_dir"] / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert {"mode", "n_factors", "variability", "method", "split", "mse"} <= set(rows[0])
    assert {r["mode"] for r in rows} == {"single", "split", "independent"}
    assert {r["n_factors"] for r in rows} == {"2", "3"}
    assert "Claims" in (res["run_dir"] / "summary.md").read_text()
    again = run_study(cfg, out=tmp_path / "out", progress=False, n_jobs=1)  # resumes
    assert again["n_computed"] == 0 and len(again["rows"]) == len(res["rows"])
