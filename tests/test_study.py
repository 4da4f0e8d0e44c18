"""Studies: every artefact of a tiny run, table shape and values, logs read back, resume, kill, bad input."""

import csv
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from taskmp_drake import study as S
from taskmp_drake.arms import planar_fk
from taskmp_drake.runlog import mcap_topic_counts, read_mcap_messages, rrd_entity_row_counts

REPO = Path(__file__).resolve().parent.parent
TINY = dict(trials=1, n_train=40, n_test=20, components=[1, 2])


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("demo-cache")


def tiny(study, cache_dir, **kw):
    extra = dict(TINY)
    if study == "combination":
        extra.update(sizes=[20, 40], size_components=1, surface_components=2, surface_grid=9)
    if study == "expert-learning":
        extra.update(em_iter=2, loglik_components=2, pca=4)
    extra.update(kw)
    return S.make_config(study, cache_dir=cache_dir, **extra)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def without_timings(rows):
    return [{k: v for k, v in r.items() if k not in S.TIMING_COLUMNS} for r in rows]


@pytest.fixture(scope="module")
def single_run(tmp_path_factory, cache_dir):
    out = tmp_path_factory.mktemp("out")
    cfg = tiny("single", cache_dir)
    res = S.run_study(cfg, out=out, n_jobs=1, progress=False)
    return cfg, res


# ---------------------------------------------------------------------------- single


def test_single_writes_every_artefact(single_run):
    cfg, res = single_run
    run_dir = res["run_dir"]
    for name in ("results.csv", "config.json", "cells.jsonl", "run.rrd", "run.mcap", "summary.md",
                 "fig13_14_task1_error_vs_components.png", "fig13_14_task2_error_vs_components.png",
                 "arm_task1.png", "arm_task2.png"):
        assert (run_dir / name).is_file() and (run_dir / name).stat().st_size > 0, name
    assert run_dir.parent.name == "single" and run_dir.name == S.default_run_id(cfg)
    assert json.loads((run_dir / "config.json").read_text()) == cfg
    summary = (run_dir / "summary.md").read_text()
    assert "2.78e-4" in summary or "0.000278" in summary  # the thesis's Task2 number beside ours
    assert res["n_computed"] == res["n_cells"] == 2 * 2 * 1


def test_single_table_one_row_per_task_method_components_trial_split(single_run):
    cfg, res = single_run
    rows = read_csv(res["run_dir"] / "results.csv")
    keys = [(r["task"], r["method"], r["n_components"], r["trial"], r["split"]) for r in rows]
    expected = {(t, m, str(k), "0", s) for t in cfg["tasks"] for m in cfg["methods"]
                for k in cfg["components"] for s in ("train", "test")}
    assert len(keys) == len(set(keys)) == len(expected)
    assert set(keys) == expected
    for r in rows:  # the exact configuration and seeds travel with every row
        assert int(r["train_seed"]) == S.seeds(cfg, 0)["train_seed"]
        assert int(r["test_seed"]) == S.seeds(cfg, 0)["test_seed"]
        assert json.loads(r["model"]) == cfg["model"]
        assert r["config_hash"] == S.config_hash(cfg)[:12]
        assert np.isfinite(float(r["mse"])) and float(r["mse"]) >= 0
        assert int(r["n_points"]) == (cfg["n_train"] if r["split"] == "train" else cfg["n_test"])
    # the oracle is the best single expert by the constraint error on the points it is asked
    by = {(r["task"], r["method"], r["n_components"], r["split"]): float(r["constraint_mse"]) for r in rows}
    for t in cfg["tasks"]:
        for k in cfg["components"]:
            for s in ("train", "test"):
                best = by[(t, "best-expert", str(k), s)]
                assert best <= by[(t, "gating", str(k), s)] + 1e-12
                assert best <= by[(t, "knn", str(k), s)] + 1e-12
        # with one component every method picks the same expert
        assert by[(t, "gating", "1", "test")] == pytest.approx(by[(t, "best-expert", "1", "test")])


def test_single_mse_matches_an_independent_test_cycle(single_run, cache_dir):
    """Refit one cell's TaskMP and compute the task error with plain numpy FK (not tasks/evaluation)."""
    from taskmp_drake.demos import generate_demos
    from taskmp_drake.taskmp import TaskMP

    cfg, res = single_run
    rows = read_csv(res["run_dir"] / "results.csv")
    s = S.seeds(cfg, 0)
    train = generate_demos("task1", cfg["n_train"], s["train_seed"], cache_dir=cache_dir, progress=False)
    test = generate_demos("task1", cfg["n_test"], s["test_seed"], cache_dir=cache_dir, progress=False)
    model = TaskMP(n_components=2, random_state=s["model_seed"], **cfg["model"]).fit(train.X, train.W)
    W = model.predict(test.X)
    B = train.metadata["basis"]["n_basis"]
    phi = train.basis.features(np.array([0.5]))[0]  # (B,)
    q_v = W.reshape(len(W), 20, B) @ phi  # (n, 20)
    pts, _ = planar_fk(q_v)  # (n, 21, 2)
    err = (pts[:, 11, 1] - test.X[:, 0]) ** 2 + (pts[:, 20, 1] - test.X[:, 1]) ** 2
    row = next(r for r in rows if r["task"] == "task1" and r["method"] == "gating"
               and r["n_components"] == "2" and r["split"] == "test")
    assert float(row["mse"]) == pytest.approx(err.mean(), rel=1e-9)
    cons = err + (pts[:, 11, 0] - 8.0) ** 2 + (pts[:, 20, 0] - 8.0) ** 2
    assert float(row["constraint_mse"]) == pytest.approx(cons.mean(), rel=1e-9)


def test_single_logs_read_back(single_run):
    from taskmp_drake.runlog import verify_rrd

    cfg, res = single_run
    run_dir = res["run_dir"]
    ok, text = verify_rrd(run_dir / "run.rrd")
    assert ok, text
    counts = rrd_entity_row_counts(run_dir / "run.rrd", kind="temporal")
    nK = len(cfg["components"])
    for t in cfg["tasks"]:
        for m in cfg["methods"]:
            for s in ("train", "test"):
                assert counts[f"/curves/{t}/{m}_{s}"] == nK
        arms = [e for e in counts if e.startswith(f"/arm/{t}/gating/") and e.endswith("/achieved")]
        assert len(arms) == 3  # three test points, desired vs achieved over the time line
        for e in arms:
            assert counts[e] == 50 and counts[e.replace("achieved", "desired")] == 50
        err = [e for e in counts if e.startswith(f"/errors/{t}/") and e.endswith("squared_error")]
        assert len(err) == 1 and counts[err[0]] == cfg["n_test"]
        for k in cfg["components"]:
            assert counts[f"/training/{t}/K{k}/loglik"] >= 1
    topics = mcap_topic_counts(run_dir / "run.mcap")
    n_rows = len(read_csv(run_dir / "results.csv"))
    assert topics["/results"] == n_rows
    assert topics["/training/loglik"] == res["n_cells"]  # one curve per fitted model
    assert topics["/config"] == 1
    for t in cfg["tasks"]:
        assert topics[f"/joints/{t}/desired"] == topics[f"/joints/{t}/achieved"] == 3
    msgs = read_mcap_messages(run_dir / "run.mcap", topics=[f"/joints/task1/achieved"])
    q = np.asarray(msgs[0]["data"]["positions"])
    assert q.shape == (50, 20)
    # the MCAP result messages carry the same numbers as the table
    table = {(r["task"], r["method"], int(r["n_components"]), r["split"]): float(r["mse"])
             for r in read_csv(run_dir / "results.csv")}
    for m in read_mcap_messages(run_dir / "run.mcap", topics=["/results"]):
        d = m["data"]
        assert d["mse"] == pytest.approx(table[(d["task"], d["method"], d["n_components"], d["split"])])


def test_rerun_skips_finished_cells(single_run):
    cfg, res = single_run
    before = (res["run_dir"] / "results.csv").read_text()
    lines = (res["run_dir"] / "cells.jsonl").read_text().count("\n")
    again = S.run_study(cfg, out=res["run_dir"].parent.parent, n_jobs=1, progress=False)
    assert again["run_dir"] == res["run_dir"]
    assert again["n_computed"] == 0
    assert (res["run_dir"] / "cells.jsonl").read_text().count("\n") == lines  # nothing repeated
    assert (res["run_dir"] / "results.csv").read_text() == before
    # the regenerated MCAP still holds every row (earlier cells are re-logged first)
    n_rows = len(read_csv(res["run_dir"] / "results.csv"))
    assert mcap_topic_counts(res["run_dir"] / "run.mcap")["/results"] == n_rows


def test_aggregate_and_curve_against_numpy():
    rows = [{"method": "a", "n_components": k, "trial": t, "mse": float(k * 10 + t)}
            for k in (1, 2) for t in range(3)] + [{"method": "b", "n_components": 1, "trial": 0, "mse": None}]
    agg = S.aggregate(rows, ("method", "n_components"))
    assert set(agg) == {("a", 1), ("a", 2)}
    assert agg[("a", 2)]["mean"] == pytest.approx(np.mean([20, 21, 22]))
    assert agg[("a", 2)]["std"] == pytest.approx(np.std([20, 21, 22]))
    c = S.curve(rows, "n_components", "a", method="a")
    np.testing.assert_allclose(c["x"], [1, 2])
    np.testing.assert_allclose(c["mean"], [11, 21])


# ---------------------------------------------------------------------------- bad input


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_bad_inputs_fail_before_any_work(tmp_path, capsys):
    from taskmp_drake import study_cli
    from taskmp_drake.cli import main

    cache = tmp_path / "cache"
    with pytest.raises(SystemExit) as e:
        main(["study", "no-such-study"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["study", "single", "--no-such-option"])
    assert e.value.code == 2
    with pytest.raises(ValueError, match="exceed the 40 training points"):
        S.make_config("single", n_train=40, components=[1, 50])
    with pytest.raises(ValueError, match="need 8 <= n_train"):
        S.make_config("combination", n_train=6, components=[4], sizes=[6])
    with pytest.raises(ValueError, match="unknown option"):
        S.make_config("single", gates=["knn"])
    with pytest.raises(ValueError, match="unknown study"):
        S.make_config("singles")
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    base = ["study", "single", "--n-train", "40", "--n-test", "20", "--components", "1",
            "--trials", "1", "--cache-dir", str(cache), "--no-progress"]
    t0 = time.perf_counter()
    assert main(base + ["--out", str(blocker / "sub")]) == 2
    assert "cannot create the output folder" in capsys.readouterr().err
    assert main(base + ["--components", "1", "41", "--out", str(tmp_path / "o")]) == 2
    assert "exceed the 40 training points" in capsys.readouterr().err
    assert main(base + ["--out", str(tmp_path / "o"), "--scheduler",
                        f"tcp://127.0.0.1:{_free_port()}", "--connect-timeout", "0.5"]) == 2
    assert "cannot reach the Dask scheduler" in capsys.readouterr().err
    assert main(base + ["--out", str(tmp_path / "o"), "--scheduler", "not-an-address"]) == 2
    assert main(base + ["--out", str(tmp_path / "o"), "--pca", "5"]) == 2
    assert "expert-learning study only" in capsys.readouterr().err
    assert main(["study", "expert-learning", "--pca", "abc", "--out", str(tmp_path / "o")]) == 2
    assert "--pca must be" in capsys.readouterr().err
    assert time.perf_counter() - t0 < 30
    assert not cache.exists() or not any(cache.iterdir())  # no demonstration was generated
    assert not (tmp_path / "o" / "single").exists()  # no run folder was started
    # a run folder of another configuration is refused
    cfg = S.make_config("single", **TINY, cache_dir=cache)
    run_dir = S.prepare_run_dir(cfg, tmp_path / "o", "fixed")
    other = S.make_config("single", **{**TINY, "trials": 2}, cache_dir=cache)
    with pytest.raises(ValueError, match="different configuration"):
        S.prepare_run_dir(other, tmp_path / "o", "fixed")
    assert run_dir.is_dir()
    assert study_cli.NAMES[-1] == "all"


# ---------------------------------------------------------------------------- kill and resume


def test_kill_mid_run_then_resume_equals_uninterrupted(tmp_path, cache_dir):
    comps = [1, 2, 3, 4, 5, 6]
    cfg = S.make_config("single", trials=1, n_train=40, n_test=20, components=comps,
                        tasks=["task2"], cache_dir=cache_dir)
    ref = S.run_study(cfg, out=tmp_path / "ref", n_jobs=1, progress=False)  # also fills the cache
    # Task2 only (the CLI has no --tasks): the same configuration through a two-line script.
    script = (
        "import sys; from taskmp_drake import study as S;"
        f"cfg = S.make_config('single', trials=1, n_train=40, n_test=20, components={comps},"
        f" tasks=['task2'], cache_dir={str(cache_dir)!r});"
        f"S.run_study(cfg, out={str(tmp_path / 'killed')!r}, n_jobs=1, progress=False)"
    )
    store = tmp_path / "killed" / "single" / S.default_run_id(cfg) / "cells.jsonl"
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:
        if store.exists() and store.read_bytes().count(b"\n") >= 2:
            break
        if proc.poll() is not None:
            break
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = store.read_bytes().count(b"\n")
    assert 1 <= done < len(comps), f"kill landed after {done} of {len(comps)} cells"
    resumed = S.run_study(cfg, out=tmp_path / "killed", n_jobs=1, progress=False)
    assert resumed["n_computed"] == len(comps) - done  # no finished cell lost or repeated
    assert store.read_bytes().count(b"\n") == len(comps)
    a = without_timings(read_csv(ref["run_dir"] / "results.csv"))
    b = without_timings(read_csv(resumed["run_dir"] / "results.csv"))
    assert a == b


# ---------------------------------------------------------------------------- other studies


def test_combination_tiny_run_writes_every_artefact(tmp_path, cache_dir, single_run):
    cfg = tiny("combination", cache_dir)
    before = set(Path(cache_dir).glob("demos_*.npz"))
    res = S.run_study(cfg, out=tmp_path, n_jobs=1, progress=False)
    # datasets are shared through the demo cache: the single study's Task1 sets are reused, only
    # the narrow-range train and test sets are new
    new = set(Path(cache_dir).glob("demos_*.npz")) - before
    assert len(new) == 2 and all(p.name.startswith("demos_task1_") for p in new)
    run_dir = res["run_dir"]
    for name in ("results.csv", "config.json", "run.rrd", "run.mcap", "summary.md",
                 "fig15_combination_error_vs_components.png", "fig16_decision_surfaces.png",
                 "combination_error_vs_training_size.png"):
        assert (run_dir / name).is_file(), name
    rows = read_csv(run_dir / "results.csv")
    comp = [r for r in rows if r["part"] == "components"]
    methods = {r["method"] for r in comp}
    assert methods == {f"product/{g}" for g in cfg["gates"]} | {"single", "single/knn",
                                                               "single/best-expert", "gmr"}
    keys = [(r["method"], r["n_components"], r["trial"], r["split"]) for r in comp]
    assert len(keys) == len(set(keys)) == len(methods) * len(cfg["components"]) * 2
    sizes = [r for r in rows if r["part"] == "sizes"]
    keys = [(r["range_setting"], r["n_used"], r["method"], r["split"]) for r in sizes]
    assert len(keys) == len(set(keys)) == 2 * 2 * (len(cfg["gates"]) - 1 + 1) * 2
    # the oracle has the lowest constraint error among the product's gates
    for K in cfg["components"]:
        for s in ("train", "test"):
            vals = {r["method"]: float(r["constraint_mse"]) for r in comp
                    if r["n_components"] == str(K) and r["split"] == s and r["method"].startswith("product/")}
            assert vals["product/best-pair"] <= min(vals.values()) + 1e-12
    counts = rrd_entity_row_counts(run_dir / "run.rrd")
    for g in cfg["gates"]:
        assert counts[f"/decision_surfaces/{g}/labels"] == 1
    topics = mcap_topic_counts(run_dir / "run.mcap")
    assert topics["/results"] == len(rows)


def test_expert_learning_tiny_run_writes_every_artefact(tmp_path, cache_dir):
    pytest.importorskip("taskmp_drake.expert_learning")
    cfg = tiny("expert-learning", cache_dir)
    res = S.run_study(cfg, out=tmp_path, n_jobs=1, progress=False)
    run_dir = res["run_dir"]
    for name in ("results.csv", "run.rrd", "run.mcap", "summary.md", "fig17_expert_learning.png",
                 "fig18_expert_learning_loglik.png"):
        assert (run_dir / name).is_file(), name
    rows = read_csv(run_dir / "results.csv")
    keys = [(r["method"], r["n_components"], r["trial"], r["split"]) for r in rows]
    kinds = ["naive"] + cfg["solvers"]
    assert len(keys) == len(set(keys)) == len(kinds) * len(cfg["gates"]) * len(cfg["components"]) * 2
    for m in read_mcap_messages(run_dir / "run.mcap", topics=["/training/loglik"]):
        h = np.asarray(m["data"]["loglik"], dtype=float)
        if not m["data"]["method"].startswith("naive"):
            assert np.all(np.diff(h) >= -1e-6 * np.abs(h).max())  # EM never lowers it


def test_study_scripts_are_thin_wrappers(tmp_path, capsys):
    import importlib.util

    for file, name in (("single.py", "single"), ("combination.py", "combination"),
                       ("expert_learning.py", "expert-learning")):
        spec = importlib.util.spec_from_file_location(f"study_script_{name}", REPO / "studies" / file)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        assert mod.STUDY == name and mod.__doc__.strip()
        # bad input fails before any work, with the study's own validation
        assert mod.main(["--n-train", "4", "--components", "9", "--out", str(tmp_path)]) == 2
        assert "error" in capsys.readouterr().err
    assert not any((tmp_path / n).exists() for n in S.STUDIES)


@pytest.mark.slow
def test_study_on_a_dask_local_cluster_equals_the_local_run(tmp_path, cache_dir, single_run):
    pytest.importorskip("distributed")
    cfg, res = single_run
    dask = S.run_study(cfg, out=tmp_path, scheduler="local", n_jobs=2, progress=False)
    assert dask["n_computed"] == dask["n_cells"]
    a = without_timings(read_csv(res["run_dir"] / "results.csv"))
    b = without_timings(read_csv(dask["run_dir"] / "results.csv"))
    assert a == b


def test_plotting_writes_pngs_and_rejects_bad_input(tmp_path):
    from taskmp_drake import plotting as P

    c = {"label": "test", "x": [1, 2, 5], "mean": [3.0, 2.0, 1.0], "std": [0.1, 0.2, 0.1]}
    for path in (P.figure_error_vs_components(tmp_path / "a.png", [c], "t", zoom_from=2),
                 P.figure_loglik(tmp_path / "b.png", {"run": [1.0, 2.0, 2.5]}, "t"),
                 P.figure_decision_surfaces(tmp_path / "c.png", {"oracle": np.array([[0, 3], [3, 7]])},
                                            (-4, 4, -4, 4))):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="equal"):
        P.figure_curves(tmp_path / "d.png", [{"curves": [{**c, "mean": [1.0, 2.0]}]}])
    with pytest.raises(ValueError, match="integer image"):
        P.figure_decision_surfaces(tmp_path / "e.png", {"x": np.zeros((2, 2))}, (0, 1, 0, 1))
    with pytest.raises(ValueError, match="non-empty"):
        P.figure_loglik(tmp_path / "f.png", {}, "t")
