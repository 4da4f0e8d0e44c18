"""The blending study: configuration, seeds (no test seed in a selection cell), a tiny end-to-end
run whose every summary number is rebuilt from results.csv."""

import pytest

from taskmp_drake.study import ConfigError, make_config
from taskmp_drake.study import blending as SB
from taskmp_drake.study.runner import run

from test_study import rebuild_and_compare  # noqa: E402  (tests/ is on sys.path under pytest)

TINY = dict(components=[2], trials=2, n_train=20, n_validation=8, n_test=8, n_activation=6,
            activation_iterations=15, reg_covar_grid=[0.03], selection_components=[2])


def test_config_units_and_bad_options():
    full, quick = make_config("blending"), make_config("blending", quick=True)
    assert full.sequential_tasks == ["seq-task2", "seq-task1"] and full.trials == 10
    assert full.tasks == ["seq-task2/primitives", "seq-task2/sequential", "seq-task1/primitives",
                          "seq-task1/sequential"]
    assert quick.tasks == ["seq-task2/primitives", "seq-task2/sequential"]
    for bad, match in ((dict(sequential_tasks=["task2"]), "sequential_tasks"),
                       (dict(tasks=["task1"]), "sequential-tasks"),
                       (dict(n_train=2, components=[2], selection_components=[3]),
                        "selection_components")):
        with pytest.raises(ConfigError, match=match):
            make_config("blending", **bad)


def test_seeds_disjoint_and_selection_without_test_seed(monkeypatch):
    monkeypatch.setattr(SB, "prepare_datasets", lambda cfg, cache_dir=None: 0.0)
    cfg = make_config("blending", quick=True, trials=3)
    seeds = []
    for t in range(cfg.trials):
        s = SB.trial_seeds(cfg, t)
        seeds += [s["train_seed"], s["validation_seed"], s["test_seed"], s["activation"],
                  *s["sub_train"], *s["sub_validation"]]
    assert len(seeds) == len(set(seeds))
    test = set(cfg.seed_lists()["test"])
    for p in SB.selection_cells(cfg):
        assert "test_seed" not in p["seeds"] and "n_test" not in p
        flat = [v for v in p["seeds"].values() if isinstance(v, int)]
        flat += p["seeds"]["sub_train"] + p["seeds"]["sub_validation"]
        assert not set(flat) & test
    chosen = {"reg_covar": {u: 0.01 for u in cfg.tasks}}
    assert len(SB.cells(cfg, chosen)) == len(cfg.components) * cfg.trials


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    cache = tmp_path_factory.mktemp("cache")
    cfg = make_config("blending", quick=True, **TINY)
    return run(cfg, out=out, n_jobs=1, progress=False, cache_dir=cache)


def test_tiny_run_writes_every_artefact_and_rebuilds(tiny_run):
    files = set(tiny_run["files"])
    for f in ("results.csv", "summary.md", "tables.json", "run.rrd", "run.mcap",
              "activations_seq-task2.png", "motion_seq-task2.png", "selection.md"):
        assert f in files, f
    rows = [r for r in tiny_run["rows"] if r["split"] == "test"]
    assert {r["method"] for r in rows} == set(SB.METHODS)
    assert all(r["mse"] == pytest.approx(r["mse_t1"] + r["mse_t2"]) for r in rows)
    assert all(r["cost_ratio"] > 0 for r in rows)
    learned = [r for r in tiny_run["rows"] if r["method"] == "learned"]
    assert all(r["activation_objective"] <= r["activation_start_objective"] * (1 + 1e-12)
               for r in learned)
    assert rebuild_and_compare(tiny_run["run_dir"]) > 10
