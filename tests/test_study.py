"""Studies: protocol (disjoint seeds, selection on validation only), artefacts, tables rebuilt
from results.csv, logs read back, resume, kill, lock, bad input."""

import csv
import json
import os
import re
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
TINY = dict(trials=1, n_train=40, n_validation=20, n_test=20, components=[1, 2],
            reg_covar_grid=[1e-2, 3e-2], selection_components=[2])
SPLITS = ("train", "validation", "test")
#: Baselines of the tiny single / combination runs (the cheap ones; each adds one cell per task
#: and trial, plus one floor cell per task and trial).
TINY_BASELINES = ("knn-regression", "nearest+ik1")


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("demo-cache")


def tiny(study, **kw):
    extra = dict(TINY)
    if study in ("single", "combination"):
        extra.update(knn_grid=[1, 3], baseline_methods=list(TINY_BASELINES))
    if study == "combination":
        extra.update(sizes=[20, 40], size_components=1, surface_components=2, surface_grid=9,
                     components=[1, 2], n_train=40, selection_components=[1])
    if study == "expert-learning":
        extra.update(em_iter=2, loglik_components=2, pca=4, selection_components=[2])
    extra.update(kw)
    return S.make_config(study, **extra)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def without_timings(rows):
    return [{k: v for k, v in r.items() if k not in S.TIMING_COLUMNS} for r in rows]


@pytest.fixture(scope="module")
def single_run(tmp_path_factory, cache_dir):
    out = tmp_path_factory.mktemp("out")
    cfg = tiny("single")
    res = S.run_study(cfg, out=out, n_jobs=1, progress=False, cache_dir=cache_dir)
    return cfg, res


# ---------------------------------------------------------------------------- protocol


def test_seed_lists_are_disjoint_and_recorded(single_run):
    cfg, res = single_run
    saved = json.loads((res["run_dir"] / "config.json").read_text())
    assert saved == cfg.to_json()
    seeds = saved["seeds"]
    assert set(seeds) == set(SPLITS)
    assert all(len(seeds[s]) == cfg.trials for s in SPLITS)
    for a in SPLITS:
        for b in SPLITS:
            if a != b:
                assert not set(seeds[a]) & set(seeds[b]), (a, b)
    # disjoint over many trials and neighbouring base seeds too
    many = S.make_config("single", trials=300, seed=1)
    lists = many.seed_lists()
    flat = [x for s in SPLITS for x in lists[s]]
    other = S.make_config("single", trials=300, seed=2).seed_lists()
    assert len(set(flat)) == len(flat)
    assert not set(flat) & {x for s in SPLITS for x in other[s]}
    with pytest.raises(S.ConfigError, match="trials"):
        S.make_config("single", trials=334)


def test_selection_never_receives_test_data(tmp_path, cache_dir, monkeypatch):
    """Record every demonstration set loaded while the selection runs: no test seed among them;
    the selection function itself refuses non-validation rows."""
    from taskmp_drake.study import data, selection

    cfg = tiny("single", tasks=["task2"], components=[1])
    test_seeds = set(cfg.seed_lists()["test"])
    seen = []
    real_load = data.load_demos
    real_choose = selection.choose
    phase = {"selection": True}

    def spy_load(task, n, seed, *a, **k):
        seen.append((phase["selection"], seed))
        return real_load(task, n, seed, *a, **k)

    def spy_choose(cfg_, choices, rows):
        assert {r["split"] for r in rows} == {"validation"}
        assert all("test_seed" not in r for r in rows)
        out = real_choose(cfg_, choices, rows)
        phase["selection"] = False
        return out

    monkeypatch.setattr(data, "load_demos", spy_load)
    monkeypatch.setattr(selection, "choose", spy_choose)
    S.run_study(cfg, out=tmp_path, n_jobs=1, progress=False, cache_dir=cache_dir)
    during = [s for sel, s in seen if sel]
    after = [s for sel, s in seen if not sel]
    assert during and not set(during) & test_seeds
    assert set(after) & test_seeds  # the final cells do read the test sets
    with pytest.raises(ValueError, match="validation only"):
        real_choose(cfg, S.get("single").CHOICES, [{"split": "test", "task": "task2"}])
    for c in S.get("single").selection_cells(cfg):
        assert "test_seed" not in c and "n_test" not in c


def test_selection_rule_against_an_independent_computation(single_run):
    cfg, res = single_run
    run_dir = res["run_dir"]
    rows = read_csv(run_dir / "selection.csv")
    sel = json.loads((run_dir / "selection.json").read_text())
    assert {r["split"] for r in rows} == {"validation"}
    assert cfg.selection_scope == "per-trial"  # the default: every trial chooses on its own
    for task in cfg.tasks:
        for trial in range(cfg.trials):
            scores = {}
            for v in cfg.reg_covar_grid:
                per_k = {}
                for r in rows:
                    if r["task"] == task and r["method"] == "gating" and float(r["reg_covar"]) == v \
                            and int(r["trial"]) == trial:
                        per_k.setdefault(r["n_components"], []).append(float(r["mse"]))
                scores[v] = np.exp(np.mean([np.log(np.median(x)) for x in per_k.values()]))
            best = min(cfg.reg_covar_grid, key=lambda v: (scores[v], cfg.reg_covar_grid.index(v)))
            assert sel["chosen"]["reg_covar"][task][str(trial)] == best
    # the final cells use the chosen values of their trial
    for r in read_csv(run_dir / "results.csv"):
        if r.get("baseline") or r["method"] == "demo-weights":  # no covariance prior, no KNN
            continue
        assert float(r["reg_covar"]) == sel["chosen"]["reg_covar"][r["task"]][r["trial"]]
        assert json.loads(r["model"])["reg_covar"] == float(r["reg_covar"])
        assert int(r["knn_neighbors"]) == sel["chosen"]["knn_neighbors"][r["task"]][r["trial"]]
    assert "Rule:" in (run_dir / "selection.md").read_text()


def test_per_trial_selection_chooses_on_each_trials_rows_alone():
    """Two trials whose validation errors prefer different priors: per trial, each keeps its own
    choice (and its edge flag); pooled, the median over the trials decides for both."""
    from taskmp_drake.study import selection

    choice = selection.Choice("reg_covar", "reg_covar_grid", "gating")
    grid = [1e-3, 1e-2, 1e-1]
    mse = {0: {1e-3: 1.0, 1e-2: 2.0, 1e-1: 3.0}, 1: {1e-3: 9.0, 1e-2: 1.0, 1e-1: 2.0},
           2: {1e-3: 9.0, 1e-2: 1.5, 1e-1: 0.5}}
    rows = [{"split": "validation", "task": "task2", "method": "gating", "reg_covar": v,
             "n_components": 1, "trial": t, "mse": mse[t][v]} for t in mse for v in grid]
    cfg = tiny("single", tasks=["task2"], components=[1], reg_covar_grid=grid, trials=3)
    chosen, table = selection.choose(cfg, (choice,), rows)
    assert chosen == {"reg_covar": {"task2": {"0": 1e-3, "1": 1e-2, "2": 1e-1}}}
    assert [t["trial"] for t in table if t["chosen"]] == [0, 1, 2]
    assert selection.value(chosen, "reg_covar", "task2", 1) == 1e-2
    note = selection.edge_note(chosen, {"reg_covar": grid})
    assert "1e-3" in note.replace("0.001", "1e-3") and "task2 (1 of 3 trials)" in note
    pooled = tiny("single", tasks=["task2"], components=[1], reg_covar_grid=grid, trials=3,
                  selection_scope="pooled")
    chosen, _ = selection.choose(pooled, (choice,), rows)
    assert chosen == {"reg_covar": {"task2": 1e-2}}  # medians 9, 1.5, 2
    assert selection.value(chosen, "reg_covar", "task2", 2) == 1e-2


def test_selection_flags_a_value_chosen_at_the_end_of_its_grid():
    """A choice at either end of its grid is flagged in the table and in selection.md; inside, not."""
    from taskmp_drake.study import selection

    cfg = tiny("single", tasks=["task2"], components=[1], reg_covar_grid=[1e-3, 1e-2, 1e-1],
               selection_scope="pooled")  # synthetic rows without trials
    choice = selection.Choice("reg_covar", "reg_covar_grid", "gating")
    for best, edge in ((1e-2, False), (1e-3, True), (1e-1, True)):
        rows = [{"split": "validation", "task": "task2", "method": "gating", "reg_covar": v,
                 "n_components": 1, "mse": 1.0 + (v != best)} for v in cfg.reg_covar_grid]
        chosen, table = selection.choose(cfg, [choice], rows)
        assert chosen["reg_covar"]["task2"] == best
        assert [t["value"] for t in table if t["at_grid_edge"]] == ([best] if edge else [])
        assert ("end of its grid" in selection.markdown(cfg, [choice], table)) == edge


def test_given_hyper_parameters_skip_the_selection(tmp_path, cache_dir):
    cfg = tiny("single", tasks=["task2"], components=[1], reg_covar=3e-2, knn_neighbors=2)
    res = S.run_study(cfg, out=tmp_path, n_jobs=1, progress=False, cache_dir=cache_dir)
    assert res["chosen"] == {"reg_covar": {"task2": 3e-2}, "knn_neighbors": {"task2": 2}}
    assert not (res["run_dir"] / "selection.jsonl").exists()


# ---------------------------------------------------------------------------- single


def test_single_writes_every_artefact(single_run):
    cfg, res = single_run
    run_dir = res["run_dir"]
    for name in ("results.csv", "config.json", "cells.jsonl", "run.rrd", "run.mcap", "summary.md",
                 "selection.md", "selection.json", "selection.csv", "tables.json",
                 "fig13_14_task1_error_vs_components.png", "fig13_14_task2_error_vs_components.png",
                 "arm_task1.png", "arm_task2.png"):
        assert (run_dir / name).is_file() and (run_dir / name).stat().st_size > 0, name
    assert run_dir.parent.name == "single" and run_dir.name == S.default_run_id(cfg)
    summary = (run_dir / "summary.md").read_text()
    assert "Thesis" in summary and ("0.000278" in summary or "2.78e-04" in summary)
    n_baseline = len(cfg.tasks) * cfg.trials * (1 + len(TINY_BASELINES))
    assert res["n_computed"] == res["n_cells"] == 2 * 2 * 1 + n_baseline
    assert "representation floor" in summary
    for png in run_dir.glob("*.png"):  # every figure embedded in the summary
        assert f"]({png.name})" in summary


def test_single_table_one_row_per_task_method_components_trial_split(single_run):
    cfg, res = single_run
    rows = read_csv(res["run_dir"] / "results.csv")
    keys = [(r["task"], r["method"], r["n_components"], r["trial"], r["split"]) for r in rows]
    expected = {(t, m, str(k), "0", s) for t in cfg.tasks for m in cfg.methods
                for k in cfg.components for s in SPLITS}
    # the baselines and the floor: validation and test rows, no K
    expected |= {(t, m, "", "0", s) for t in cfg.tasks
                 for m in ("demo-weights",) + TINY_BASELINES for s in ("validation", "test")}
    # every TaskMP method again at the K its trial chose on validation (method "<m>@val-K")
    chosen = {}
    for r in rows:
        if r["method"] in cfg.methods and r["split"] == "validation":
            key = (r["task"], r["method"], r["trial"])
            cand = (float(r["mse"]), int(r["n_components"]))
            chosen[key] = min(chosen.get(key, cand), cand)
    expected |= {(t, f"{m}@val-K", str(chosen[(t, m, tr)][1]), tr, s)
                 for (t, m, tr) in chosen for s in SPLITS}
    assert len(keys) == len(set(keys)) == len(expected)
    assert set(keys) == expected
    s = cfg.seeds(0)
    for r in rows:
        assert int(r["train_seed"]) == s["train_seed"] and int(r["test_seed"]) == s["test_seed"]
        assert int(r["validation_seed"]) == s["validation_seed"]
        assert np.isfinite(float(r["mse"])) and float(r["mse"]) >= 0
        assert int(r["n_points"]) == getattr(cfg, f"n_{r['split']}")
    by = {(r["task"], r["method"], r["n_components"], r["split"]): float(r["constraint_mse"])
          for r in rows}
    for t in cfg.tasks:
        for k in cfg.components:
            for s_ in SPLITS:
                best = by[(t, "best-pair", str(k), s_)]
                for m in cfg.methods:
                    if "+ik" not in m:  # a Gauss-Newton step may go below every expert
                        assert best <= by[(t, m, str(k), s_)] + 1e-12
        assert by[(t, "gating", "1", "test")] == pytest.approx(by[(t, "best-pair", "1", "test")])
    # cost per query: the exhaustive selection evaluates every expert, the verified gate m of them
    from taskmp_drake.baselines import BASELINES

    for r in rows:
        if r.get("baseline"):  # the registry's count (the floor reads no FK)
            b = BASELINES.get(r["method"], None)
            assert int(r["fk_per_query"]) == (0 if b is None else b.fk_per_query)
            continue
        P = int(r["n_components"])
        want = {"gating": 0, "knn": 0, "verified": min(cfg.n_candidates, P), "best-pair": P}
        base, _, steps = r["method"].removesuffix("@val-K").partition("+ik")
        assert int(r["fk_per_query"]) == want[base] + int(steps or 0)  # + one FK per GN step


def test_single_mse_matches_an_independent_test_cycle(single_run, cache_dir):
    """Refit one cell's TaskMP and compute the task error with plain numpy FK (not tasks/evaluation)."""
    from taskmp_drake.demos import generate_demos
    from taskmp_drake.taskmp import TaskMP

    cfg, res = single_run
    rows = read_csv(res["run_dir"] / "results.csv")
    row = next(r for r in rows if r["task"] == "task1" and r["method"] == "gating"
               and r["n_components"] == "2" and r["split"] == "test")
    s = cfg.seeds(0)
    train = generate_demos("task1", cfg.n_train, s["train_seed"], cache_dir=cache_dir, progress=False)
    test = generate_demos("task1", cfg.n_test, s["test_seed"], cache_dir=cache_dir, progress=False)
    model = TaskMP(n_components=2, random_state=s["model_seed"], **json.loads(row["model"]))
    W = model.fit(train.X, train.W).predict(test.X)
    B = train.metadata["basis"]["n_basis"]
    phi = train.basis.features(np.array([0.5]))[0]  # (B,)
    q_v = W.reshape(len(W), 20, B) @ phi  # (n, 20)
    pts, _ = planar_fk(q_v)  # (n, 21, 2)
    err = (pts[:, 11, 1] - test.X[:, 0]) ** 2 + (pts[:, 20, 1] - test.X[:, 1]) ** 2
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
    nK = len(cfg.components)
    for t in cfg.tasks:
        for m in cfg.methods:
            for s in ("train", "test"):
                # Rerun escapes '+' in entity paths (gating+ik1 -> gating\+ik1)
                assert counts[f"/curves/{t}/{m}_{s}".replace("+", "\\+")] == nK
        arms = [e for e in counts if e.startswith(f"/arm/{t}/gating/") and e.endswith("/achieved")]
        assert len(arms) == 3
        for e in arms:
            assert counts[e] == 50 and counts[e.replace("achieved", "desired")] == 50
    topics = mcap_topic_counts(run_dir / "run.mcap")
    n_rows = len(read_csv(run_dir / "results.csv"))
    assert topics["/results"] == n_rows  # one message per row, logged cell by cell
    # one EM history per TaskMP cell (baseline and floor cells fit no TaskMP)
    assert topics["/training/loglik"] == len(cfg.tasks) * len(cfg.components) * cfg.trials
    assert topics["/config"] == 1
    # baseline rows have no K (empty n_components); TaskMP rows one per (task, method, K, split)
    def k(v):
        return None if v in ("", None) else int(v)

    table = {(r["task"], r["method"], k(r["n_components"]), r["split"], r["trial"]): float(r["mse"])
             for r in read_csv(run_dir / "results.csv") if r["mse"] != ""}
    n_checked = 0
    for m in read_mcap_messages(run_dir / "run.mcap", topics=["/results"]):
        d = m["data"]
        key = (d["task"], d["method"], k(d.get("n_components")), d["split"], str(d["trial"]))
        if key in table:
            assert d["mse"] == pytest.approx(table[key])
            n_checked += 1
    assert n_checked == len(table)


def test_rerun_skips_finished_cells_and_cache_dir_is_not_identity(single_run, tmp_path, cache_dir):
    cfg, res = single_run
    before = (res["run_dir"] / "results.csv").read_text()
    lines = (res["run_dir"] / "cells.jsonl").read_text().count("\n")
    # another cache folder (empty: nothing may be generated in it for finished cells... but the
    # runner prepares datasets first, so point it at a copy of the same cache)
    import shutil

    cache2 = tmp_path / "cache-copy"
    shutil.copytree(cache_dir, cache2)
    again = S.run_study(cfg, out=res["run_dir"].parent.parent, n_jobs=1, progress=False,
                        cache_dir=cache2)
    assert again["run_dir"] == res["run_dir"]
    assert again["n_computed"] == 0
    assert (res["run_dir"] / "cells.jsonl").read_text().count("\n") == lines
    assert (res["run_dir"] / "results.csv").read_text() == before
    n_rows = len(read_csv(res["run_dir"] / "results.csv"))
    assert mcap_topic_counts(res["run_dir"] / "run.mcap")["/results"] == n_rows


# ---------------------------------------------------------------------------- tables


def _parse_tables(md):
    """{title: (header, body rows)} of every '**title**' + markdown table in summary.md."""
    out = {}
    blocks = re.split(r"\n\*\*(.+?)\*\*\n\n", "\n" + md)
    for title, body in zip(blocks[1::2], blocks[2::2]):
        lines = [ln for ln in body.split("\n\n")[0].splitlines() if ln.startswith("|")]
        cells = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]
        out[title] = (cells[0], cells[2:])
    return out


def _typed(v):
    try:
        return int(v)
    except ValueError:
        try:
            return float(v)
        except ValueError:
            return v


def _boot(v, n_boot=2000, seed=0):
    v = np.asarray(v, float)
    if v.size == 1:
        return v[0], v[0]
    idx = np.random.default_rng(seed).integers(0, v.size, size=(n_boot, v.size))
    m = v[idx].mean(axis=1)
    return tuple(np.quantile(m, [0.025, 0.975]))


def _g(v):
    return f"{v:.3g}"


def _cell_text(vals, stat):
    if not vals:
        return "—"
    v = np.asarray(vals, float)
    lo, hi = _boot(v)
    if stat == "mean_ci":
        return f"{_g(v.mean())} [{_g(lo)}, {_g(hi)}]"
    if stat == "failure_rate":
        return f"{100 * np.mean(v > 10 * np.median(v)):.0f} %"
    if stat == "n":
        return str(v.size)
    return _g({"mean": v.mean(), "median": np.median(v), "ci_low": lo, "ci_high": hi}[stat])


def _select(rows, where):
    return [r for r in rows if all(_typed(r.get(k, "")) == v if not isinstance(v, str)
                                   else r.get(k) == v for k, v in where.items())]


def rebuild_and_compare(run_dir):
    """Every number of every summary.md table, recomputed from results.csv by its spec."""
    rows = read_csv(run_dir / "results.csv")
    specs = json.loads((run_dir / "tables.json").read_text())
    parsed = _parse_tables((run_dir / "summary.md").read_text())
    assert len(specs) == len(parsed) or set(s["title"] for s in specs) <= set(parsed)
    n_numbers = 0
    for spec in specs:
        header, body = parsed[spec["title"]]
        if spec["kind"] == "claims":
            assert len(body) == len(spec["claims"])
            for c, line in zip(spec["claims"], body):
                # empty cells (e.g. no test point near a jump) are left out, as the code does
                a = {int(r["trial"]): float(r[spec["value"]]) for r in _select(rows, c["a"])
                     if r[spec["value"]] != ""}
                b = {int(r["trial"]): float(r[spec["value"]]) for r in _select(rows, c["b"])
                     if r[spec["value"]] != ""}
                t = sorted(set(a) & set(b))
                if not t:
                    assert line[1:] == ["—"] * 4
                    continue
                f = c.get("factor", 1.0)  # the claim "A below f B": judged on A / (f B)
                d = np.log([a[i] for i in t]) - np.log([f * b[i] for i in t])
                lo, hi = _boot(d)
                assert line[1] == _g(np.mean([a[i] for i in t]))
                assert line[2] == _g(np.mean([b[i] for i in t]))
                assert line[3] == (f"{_g(f * np.exp(d.mean()))} [{_g(f * np.exp(lo))}, "
                                   f"{_g(f * np.exp(hi))}]")
                v = ("holds" if hi < 0 else "fails" if lo > 0 else "not resolved") \
                    if len(t) >= 5 else "not resolved"
                assert line[4].startswith(v), (line, v)
                n_numbers += 3
            continue
        assert "split" in spec["where"]
        assert header[1:] == [c["label"] for c in spec["columns"]]
        assert [ln[0] for ln in body] == [r["label"] for r in spec["rows"]]
        for rspec, line in zip(spec["rows"], body):
            for cspec, text in zip(spec["columns"], line[1:]):
                sel = _select(rows, {**spec["where"], **rspec["where"], **cspec["where"]})
                assert len({r["trial"] for r in sel}) == len(sel)  # one row per trial
                assert all(r["split"] == spec["where"]["split"] for r in sel)
                value = cspec.get("value", spec["value"])  # a column may read its own value
                vals = [float(r[value]) for r in sel if r.get(value, "") != ""]
                assert text == _cell_text(vals, cspec["stat"]), (spec["title"], rspec, cspec)
                n_numbers += 1
    return n_numbers


def test_every_summary_number_is_rebuilt_from_results_csv(single_run, combination_run,
                                                           expert_run, composition_run):
    for _cfg, res in (single_run, combination_run, expert_run, composition_run):
        assert rebuild_and_compare(res["run_dir"]) > 20


def test_a_drifted_table_is_caught(single_run, tmp_path):
    import shutil

    _cfg, res = single_run
    run_dir = tmp_path / "copy"
    shutil.copytree(res["run_dir"], run_dir)
    rows = read_csv(run_dir / "results.csv")
    i = next(i for i, r in enumerate(rows) if r["split"] == "test" and r["method"] == "gating")
    rows[i]["mse"] = str(float(rows[i]["mse"]) * 1.5)
    with open(run_dir / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with pytest.raises(AssertionError):
        rebuild_and_compare(run_dir)


def test_stats_against_numpy():
    from taskmp_drake.study import stats

    v = [1.0, 2.0, 3.0, 40.0, 2.5]
    d = stats.describe(v)
    assert d["mean"] == pytest.approx(np.mean(v)) and d["median"] == pytest.approx(2.5)
    assert d["failure_rate"] == pytest.approx(0.2)  # 40 > 10 x 2.5
    lo, hi = _boot(v)
    assert (d["ci_low"], d["ci_high"]) == pytest.approx((lo, hi))
    assert d["ci_low"] < d["mean"] < d["ci_high"]
    assert stats.compare([1.0] * 6, [2.0, 2.1, 1.9, 2.2, 2.0, 2.05])["verdict"] == "holds"
    assert stats.compare([2.0, 2.1, 1.9, 2.2, 2.0, 2.05], [1.0] * 6)["verdict"] == "fails"
    assert stats.compare([1.0, 3.0, 1.0, 3.0, 1.0, 3.0], [2.0] * 6)["verdict"].startswith("not")
    assert stats.compare([1.0, 1.0], [2.0, 2.0])["verdict"].startswith("not resolved")
    with pytest.raises(ValueError):
        stats.compare([1.0], [1.0, 2.0])


# ---------------------------------------------------------------------------- bad input, lock


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_bad_inputs_fail_before_any_work(tmp_path, capsys):
    from taskmp_drake.cli import main

    cache = tmp_path / "cache"
    with pytest.raises(SystemExit) as e:
        main(["study", "no-such-study"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(["study", "single", "--no-such-option"])
    assert e.value.code == 2
    with pytest.raises(S.ConfigError, match="exceed the 40 training points"):
        S.make_config("single", n_train=40, components=[1, 50])
    with pytest.raises(S.ConfigError, match="need 8 <= n_train"):
        S.make_config("combination", n_train=6, components=[4], sizes=[6])
    with pytest.raises(S.ConfigError, match="unknown option"):
        S.make_config("single", gates=["knn"])
    with pytest.raises(S.ConfigError, match="unknown study"):
        S.make_config("singles")
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    capsys.readouterr()
    base = ["study", "single", "--n-train", "40", "--n-test", "20", "--components", "1",
            "--trials", "1", "--cache-dir", str(cache), "--no-progress"]
    o = ["--out", str(tmp_path / "o")]
    t0 = time.perf_counter()
    cases = [
        (base + ["--out", str(blocker / "sub")], "argument --out: cannot create the output folder"),
        (base + ["--components", "1", "41"] + o, "argument --components: [41] exceed the 40"),
        (base + o + ["--scheduler", f"tcp://127.0.0.1:{_free_port()}", "--connect-timeout",
                     "0.5"], "argument --scheduler:"),
        (base + o + ["--scheduler", "not-an-address"], "argument --scheduler: expected an address"),
        (base + o + ["--pca", "5"], "argument --pca: applies to the expert-learning study only"),
        (base + o + ["--sizes", "10"], "argument --sizes: applies to the combination study only"),
        (base + o + ["--trials", "0"], "argument --trials: expected a value >= 1"),
        (base + o + ["--reg-covar", "0"], "argument --reg-covar: expected a value > 0"),
        (base + o + ["--cache-dir", str(blocker)], "argument --cache-dir"),
        (base + o + ["--jobs", "0"], "argument --jobs"),
        (base + o + ["--run-id", ".."], "argument --run-id"),
        (base + o + ["--selection-components", "50"], "argument --selection-components: [50] "
                                                       "exceed the 40"),
    ]
    for argv, message in cases:
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, (argv, err)
    with pytest.raises(SystemExit) as e:
        main(["study", "expert-learning", "--pca", "abc"] + o)
    assert e.value.code == 2
    assert "--pca" in capsys.readouterr().err
    assert time.perf_counter() - t0 < 30
    assert not cache.exists() or not any(cache.iterdir())  # no demonstration was generated
    assert not (tmp_path / "o" / "single").exists()  # no run folder was started


def test_explicit_none_differs_from_not_given():
    from taskmp_drake.cli.study import add_arguments, configs
    import argparse

    def cfg(argv):
        p = argparse.ArgumentParser()
        add_arguments(p)
        return configs(p.parse_args(argv))[0]

    default = cfg(["expert-learning"])
    none = cfg(["expert-learning", "--pca", "none"])
    assert default.pca == 10 and none.pca is None
    assert S.default_run_id(default) != S.default_run_id(none)
    assert cfg(["expert-learning", "--pca", "rank"]).pca == "rank"
    assert cfg(["single", "--reg-covar", "none"]).reg_covar is None
    assert cfg(["single", "--reg-covar", "0.03"]).reg_covar == 0.03


def test_help_states_the_defaults_of_the_code(capsys):
    from taskmp_drake.cli import main

    with pytest.raises(SystemExit):
        main(["study", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    # the defaults stated are what a run without --quick uses: the field default or the preset's
    trials = {name: S.make_config(name).trials for name in S.STUDIES}
    quick = {name: S.make_config(name, quick=True).trials for name in S.STUDIES}
    stated = "(default " + "; ".join(f"{n} {t}" for n, t in trials.items()) + "; quick " + \
        "; ".join(f"{n} {t}" for n, t in quick.items()) + ")"
    assert stated in text, stated
    assert trials["composition"] != trials["single"]  # the preset's value, not the field's
    assert "--reg-covar-grid" in text and "0.003 0.01 0.03 0.1" in text
    solvers = " ".join(S.make_config("expert-learning").solvers)
    assert f"(default {solvers})" in text  # the expert-learning solvers of its full preset


def test_run_folder_lock_config_and_advice(tmp_path, cache_dir, capsys):
    from taskmp_drake.fileio import FolderLock, LockedError

    cfg = tiny("single", tasks=["task2"], components=[1])
    run_dir = S.prepare_run_dir(cfg, tmp_path, "fixed")
    other = tiny("single", tasks=["task2"], components=[1], trials=2)
    with pytest.raises(ValueError, match="different configuration"):
        S.prepare_run_dir(other, tmp_path, "fixed")
    # a second run on a locked folder refuses at once, with one line, touching nothing
    before = sorted(p.name for p in run_dir.iterdir())
    with FolderLock(run_dir):
        with pytest.raises(LockedError, match="in use by another run"):
            S.run_study(cfg, out=tmp_path, run_id="fixed", n_jobs=1, progress=False,
                        cache_dir=cache_dir)
        from taskmp_drake.cli import main

        argv = ["study", "single", "--tasks", "task2", "--components", "1", "--trials", "1",
                "--n-train", "40", "--n-validation", "20", "--n-test", "20",
                "--reg-covar-grid", "0.01", "0.03", "--selection-components", "2",
                "--knn-grid", "1", "3", "--out", str(tmp_path), "--run-id", "fixed",
                "--cache-dir", str(cache_dir), "--no-progress"]
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "in use by another run" in err
    assert sorted(p.name for p in run_dir.iterdir()) == before
    # an empty config.json: refused with advice that keeps the finished cells
    (run_dir / "cells.jsonl").write_text('{"v": 1}\n')
    (run_dir / "config.json").write_text("")
    with pytest.raises(ValueError) as e:
        S.prepare_run_dir(cfg, tmp_path, "fixed")
    msg = str(e.value)
    assert "1 finished cell(s)" in msg and "kept" in msg and "another --run-id" in msg
    assert "remove" not in msg and "delete" not in msg
    assert (run_dir / "cells.jsonl").read_text() == '{"v": 1}\n'


# ---------------------------------------------------------------------------- kill and resume


def test_kill_mid_run_then_resume_equals_uninterrupted(tmp_path, cache_dir):
    comps = [1, 2, 3, 4, 5, 6]
    kw = dict(trials=1, n_train=40, n_validation=20, n_test=20, components=comps,
              tasks=["task2"], reg_covar=3e-2, knn_neighbors=3, baseline_methods=["nearest+ik1"])
    cfg = S.make_config("single", **kw)
    ref = S.run_study(cfg, out=tmp_path / "ref", n_jobs=1, progress=False, cache_dir=cache_dir)
    script = (
        "import sys; from taskmp_drake import study as S;"
        f"cfg = S.make_config('single', **{kw!r});"
        f"S.run_study(cfg, out={str(tmp_path / 'killed')!r}, n_jobs=1, progress=False,"
        f" cache_dir={str(cache_dir)!r})"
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
    n_cells = ref["n_cells"]  # the K sweep, the floor cell and the baseline cell
    assert n_cells == len(comps) + 2
    assert 1 <= done < n_cells, f"kill landed after {done} of {n_cells} cells"
    resumed = S.run_study(cfg, out=tmp_path / "killed", n_jobs=1, progress=False,
                          cache_dir=cache_dir)
    assert resumed["n_computed"] == n_cells - done
    assert store.read_bytes().count(b"\n") == n_cells
    a = without_timings(read_csv(ref["run_dir"] / "results.csv"))
    b = without_timings(read_csv(resumed["run_dir"] / "results.csv"))
    assert a == b


# ---------------------------------------------------------------------------- other studies


@pytest.fixture(scope="module")
def combination_run(tmp_path_factory, cache_dir, single_run):
    cfg = tiny("combination")
    out = tmp_path_factory.mktemp("comb")
    return cfg, S.run_study(cfg, out=out, n_jobs=1, progress=False, cache_dir=cache_dir)


@pytest.fixture(scope="module")
def expert_run(tmp_path_factory, cache_dir, single_run):
    pytest.importorskip("taskmp_drake.expert_learning")
    cfg = tiny("expert-learning")
    out = tmp_path_factory.mktemp("expert")
    return cfg, S.run_study(cfg, out=out, n_jobs=1, progress=False, cache_dir=cache_dir)


COMPOSITION_TINY = dict(trials=1, n_factors=[2], variability=["hidden-label"],
                        n_per_primitive=[8], components=[1, 2], selection_components=[1],
                        reg_covar_grid=[1e-2, 3e-2], n_gate=12, n_validation=6, n_test=7)


@pytest.fixture(scope="module")
def composition_run(tmp_path_factory, composition_cache):
    """A tiny composition run (trial 0: the demonstration sets of tests/test_composition.py),
    recording every task sample and demonstration load while the selection runs."""
    from taskmp_drake.study import composition_cell as C
    from taskmp_drake.study import selection
    from taskmp_drake.tasks import Task

    cfg = S.make_config("composition", quick=True, **COMPOSITION_TINY)
    seen, phase = [], {"selection": True}
    real_sample, real_loader, real_choose = Task.sample, C.make_loader, selection.choose

    def spy_sample(self, n, random_state=None):
        seen.append((phase["selection"], "sample", random_state))
        return real_sample(self, n, random_state)

    def spy_loader(*a, **k):
        load = real_loader(*a, **k)

        def spied(kind, *args):
            seen.append((phase["selection"], kind, args[-1]))  # the set's seed
            return load(kind, *args)
        return spied

    def spy_choose(cfg_, choices, rows):
        assert {r["split"] for r in rows} == {"validation"}
        out = real_choose(cfg_, choices, rows)
        phase["selection"] = False
        return out

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Task, "sample", spy_sample)
        mp.setattr(C, "make_loader", spy_loader)
        mp.setattr(selection, "choose", spy_choose)
        res = S.run_study(cfg, out=tmp_path_factory.mktemp("compose"), n_jobs=1, progress=False,
                          cache_dir=composition_cache)
    res["seen"] = seen
    return cfg, res


def test_composition_selection_never_receives_test_data(composition_run):
    """No test seed reaches a selection cell (params in selection.jsonl), none is sampled or
    loaded before the choice is made; the final cells do sample the test tasks."""
    from taskmp_drake.sweep import read_store

    cfg, res = composition_run
    test_seeds = set(cfg.seed_lists()["test"])
    sel = read_store(res["run_dir"] / "selection.jsonl")
    assert len(sel) == len(S.get("composition").units(cfg)) * len(cfg.reg_covar_grid)
    for rec in sel.values():
        p = rec["params"]
        assert "test" not in p["seeds"] and "n_test" not in p and p["splits"] == ["validation"]
        assert {r["split"] for r in rec["rows"]} == {"validation"}
    during = [x for sel_, _kind, x in res["seen"] if sel_]
    after = [x for sel_, kind, x in res["seen"] if not sel_ and kind == "sample"]
    assert during and not set(during) & test_seeds
    assert set(after) & test_seeds
    saved = json.loads((res["run_dir"] / "selection.json").read_text())
    assert set(saved["chosen"]["reg_covar"]) == set(cfg.tasks)


def test_composition_tiny_run_writes_every_artefact(composition_run):
    cfg, res = composition_run
    run_dir = res["run_dir"]
    for name in ("config.json", "cells.jsonl", "results.csv", "composition_error_vs_demos.png",
                 "run.rrd", "run.mcap", "summary.md", "tables.json", "selection.md"):
        assert (run_dir / name).is_file(), name
    rows = read_csv(run_dir / "results.csv")
    assert {"mode", "n_factors", "variability", "method", "split", "mse"} <= set(rows[0])
    assert {(r["mode"], r["variability"]) for r in rows} == {
        ("single", "none"), ("split", "none"), ("independent", "hidden-label"),
        ("reference", "none")}
    keys = [(r["task"], r["method"], r["n_components"], r["trial"], r["split"]) for r in rows]
    assert len(keys) == len(set(keys))
    chosen = json.loads((run_dir / "selection.json").read_text())["chosen"]["reg_covar"]
    assert all(float(r["reg_covar"]) == chosen[r["task"]] for r in rows if r["mode"] != "reference")
    assert all(r["reg_covar"] == "" for r in rows if r["mode"] == "reference")  # no model
    assert mcap_topic_counts(run_dir / "run.mcap")["/results"] == len(rows)
    summary = (run_dir / "summary.md").read_text()
    assert "Thesis:" in summary and "within 2x of split" in summary
    specs = json.loads((run_dir / "tables.json").read_text())
    factors = [c.get("factor") for t in specs if t["kind"] == "claims" for c in t["claims"]]
    assert 2.0 in factors  # the "within 2x" target is the claim A < 2 B


def test_combination_tiny_run_writes_every_artefact(combination_run):
    cfg, res = combination_run
    run_dir = res["run_dir"]
    for name in ("results.csv", "config.json", "run.rrd", "run.mcap", "summary.md",
                 "fig15_combination_error_vs_components.png", "fig16_decision_surfaces.png",
                 "combination_error_vs_training_size.png"):
        assert (run_dir / name).is_file(), name
    rows = read_csv(run_dir / "results.csv")
    # the baselines and the floor, then the rows at the K chosen per trial, apart
    base = [r for r in rows if r.get("baseline")]
    assert {r["method"] for r in base} == {"demo-weights", *TINY_BASELINES}
    assert {r["method"] for r in rows if r.get("k_selection")} == {
        f"{m}@val-K" for m in {r["method"] for r in rows if r["part"] == "components"
                               and not r.get("baseline") and not r.get("k_selection")}}
    comp = [r for r in rows if r["part"] == "components" and not r.get("baseline")
            and not r.get("k_selection")]
    methods = {r["method"] for r in comp}
    assert methods == {f"product/{g}" for g in cfg.gates} | {"single", "single/knn",
                                                            "single/best-pair", "gmr"}
    keys = [(r["method"], r["n_components"], r["trial"], r["split"]) for r in comp]
    assert len(keys) == len(set(keys)) == len(methods) * len(cfg.components) * 3
    sizes = [r for r in rows if r["part"] == "sizes"]
    keys = [(r["range_setting"], r["n_used"], r["method"], r["split"]) for r in sizes]
    assert len(keys) == len(set(keys)) == 2 * 2 * (len(cfg.gates) - 1 + 1) * 3
    for K in cfg.components:
        for s in SPLITS:
            vals = {r["method"]: float(r["constraint_mse"]) for r in comp
                    if r["n_components"] == str(K) and r["split"] == s
                    and r["method"].startswith("product/")}
            assert vals["product/best-pair"] <= min(vals.values()) + 1e-12
    counts = rrd_entity_row_counts(run_dir / "run.rrd")
    for g in cfg.gates:
        assert counts[f"/decision_surfaces/{g}/labels"] == 1
    assert mcap_topic_counts(run_dir / "run.mcap")["/results"] == len(rows)
    summary = (run_dir / "summary.md").read_text()
    assert "exhaustive FK-verified selection" in summary and "Thesis:" in summary


# ---- the combination study on other combined tasks of tasks.SUB_TASKS (spatial-pose)


def test_combination_factors_sit_on_their_sub_tasks_columns():
    from taskmp_drake.study import combination as C
    from taskmp_drake.tasks import SUB_TASKS

    assert C.sub_columns("task1") == C.sub_columns("task1-narrow") == [[0], [1]]
    assert C.sub_columns("spatial-pose") == [[0, 1, 2], [3, 4, 5]]
    assert C.error_groups("task1") == {}  # one-variable sub-tasks: the mse_dim columns
    groups = C.error_groups("spatial-pose-narrow")
    assert {k: v[1:] for k, v in groups.items()} == {
        "mse_spatial-position": ([0, 1, 2], "m²"), "mse_spatial-orientation": ([3, 4, 5], "rad²")}
    choices = S.get("combination").Config.__dataclass_fields__["tasks"].metadata["choices"]()
    assert set(choices) == set(SUB_TASKS)
    with pytest.raises(S.ConfigError, match="tasks"):
        S.make_config("combination", tasks=["task2"])  # no sub-tasks
    cfg = S.make_config("combination", quick=True, tasks=["spatial-pose"])
    assert cfg.task_keys() == ["spatial-pose", "spatial-pose-narrow"]
    assert S.make_config("combination", quick=True).task_keys() == ["task1", "task1-narrow"]


def test_spatial_narrow_variant_is_the_default_box_at_a_quarter_of_its_side():
    from taskmp_drake.study.data import make_task

    wide, narrow = make_task("spatial-pose").ranges, make_task("spatial-pose-narrow").ranges
    assert set(wide) == set(narrow)
    for v, (lo, hi) in wide.items():
        c, h = 0.5 * (lo + hi), (hi - lo) / 8
        assert narrow[v] == pytest.approx((c - h, c + h), abs=1e-12), v


def test_task1_product_on_its_sub_task_columns_equals_the_default_split():
    """Task1 runs are unchanged by reading the factors' columns from SUB_TASKS."""
    from taskmp_drake.product import ProductTaskMP
    from taskmp_drake.study.combination import sub_columns

    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, size=(60, 2))
    W = np.column_stack([np.sin(3 * X[:, 0]), X[:, 1] ** 2, X @ [1.0, -2.0]]) \
        + 0.01 * rng.normal(size=(60, 3))
    kw = dict(n_components=[2, 2], random_state=3, reg_covar=1e-2, standardize=True)
    a = ProductTaskMP.fit_split(X, W, **kw)
    b = ProductTaskMP.fit_split(X, W, split=sub_columns("task1"), **kw)
    np.testing.assert_array_equal(a.expert_means(X), b.expert_means(X))
    np.testing.assert_array_equal(a.log_gating_proba(X), b.log_gating_proba(X))


@pytest.fixture(scope="module")
def spatial_combination_run(tmp_path_factory, cache_dir):
    cfg = tiny("combination", tasks=["spatial-pose"])
    out = tmp_path_factory.mktemp("comb-spatial")
    return cfg, S.run_study(cfg, out=out, n_jobs=1, progress=False, cache_dir=cache_dir)


@pytest.mark.slow
def test_spatial_combination_rebuilt_with_errors_per_sub_task(spatial_combination_run):
    from rerun.chunk import RrdReader

    cfg, res = spatial_combination_run
    run_dir = res["run_dir"]
    assert rebuild_and_compare(run_dir) > 100
    for name in ("fig15_combination_error_vs_components_spatial-pose.png",
                 "combination_error_vs_training_size_spatial-pose.png", "arm_spatial-pose.png"):
        assert (run_dir / name).is_file(), name
    assert not list(run_dir.glob("fig16*"))  # no decision surface over a 6-D x
    rows = read_csv(run_dir / "results.csv")
    assert {r["task"] for r in rows} == {"spatial-pose", "spatial-pose-narrow"}
    # the baseline and representation-floor rows train no product: no trained_components
    assert all(r["trained_components"] == "" for r in rows if r.get("baseline"))
    rows = [r for r in rows if not r.get("baseline")]
    assert rows and {r["trained_components"] for r in rows} == \
        {str(2 * k) for k in cfg.components} | {str(2 * cfg.size_components)}
    for r in rows:  # position (m²) and orientation (rad²) apart; the task MSE is their sum
        pos, ori = float(r["mse_spatial-position"]), float(r["mse_spatial-orientation"])
        assert pos == pytest.approx(sum(float(r[f"mse_dim{d}"]) for d in range(3)), rel=1e-12)
        assert ori == pytest.approx(sum(float(r[f"mse_dim{d}"]) for d in range(3, 6)), rel=1e-12)
        assert float(r["mse"]) == pytest.approx(pos + ori, rel=1e-9)
    summary = (run_dir / "summary.md").read_text()
    assert "Test MSE of spatial-position (m²)" in summary
    assert "Test MSE of spatial-orientation (rad²)" in summary
    arms = {}  # the arm drawn in 3-D: link-frame origins as LineStrips3D, errors as Points3D
    for c in RrdReader(str(run_dir / "run.rrd")).stream():
        if c.entity_path.startswith(("/arm/spatial-pose/", "/errors/spatial-pose/")):
            arms.setdefault(c.entity_path, set()).update(c.to_record_batch().schema.names)
    strips = [e for e, names in arms.items() if "LineStrips3D:strips" in names]
    assert strips and {e.rsplit("/", 1)[1] for e in strips} == {"desired", "achieved"}
    points = [e for e, names in arms.items() if "Points3D:positions" in names
              and e.startswith("/errors/")]
    assert {e.rsplit("/", 1)[1] for e in points} == {"desired", "achieved"}


def test_expert_learning_tiny_run_writes_every_artefact(expert_run):
    cfg, res = expert_run
    run_dir = res["run_dir"]
    for name in ("results.csv", "run.rrd", "run.mcap", "summary.md", "fig17_expert_learning.png",
                 "fig18_expert_learning_loglik.png"):
        assert (run_dir / name).is_file(), name
    rows = read_csv(run_dir / "results.csv")
    # the representation floor of the test sets (the runner's, this study has no floor cells)
    floor = [r for r in rows if r["method"] == "demo-weights"]
    assert len(floor) == cfg.trials and all(float(r["mse"]) < 1e-20 for r in floor)
    assert "representation floor" in (run_dir / "summary.md").read_text()
    rows = [r for r in rows if r["method"] != "demo-weights"]
    keys = [(r["method"], r["n_components"], r["trial"], r["split"]) for r in rows]
    kinds = ["naive"] + cfg.solvers
    assert len(keys) == len(set(keys)) == len(kinds) * len(cfg.gates) * len(cfg.components) * 3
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
        assert len((REPO / "studies" / file).read_text().splitlines()) < 30
        with pytest.raises(SystemExit) as e:
            mod.main(["--n-train", "4", "--components", "9", "--out", str(tmp_path)])
        assert e.value.code == 2
        assert "error" in capsys.readouterr().err
    assert not any((tmp_path / n).exists() for n in S.STUDIES)


def test_registries_drive_choices():
    from taskmp_drake.gates import GATES
    from taskmp_drake.tasks import TASKS

    comb = S.get("combination").Config.__dataclass_fields__["gates"].metadata["choices"]()
    assert set(comb) == set(GATES)
    from taskmp_drake.study.data import task_names

    assert set(TASKS) <= set(task_names())
    with pytest.raises(S.ConfigError, match="gates"):
        S.make_config("combination", gates=["no-such-gate"])


@pytest.mark.slow
def test_study_on_a_dask_local_cluster_equals_the_local_run(tmp_path, cache_dir, single_run):
    pytest.importorskip("distributed")
    cfg, res = single_run
    dask = S.run_study(cfg, out=tmp_path, scheduler="local", n_jobs=2, progress=False,
                       cache_dir=cache_dir)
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
                                            (-4, 4, -4, 4), pair_names={0: "(1, 1)"})):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="equal"):
        P.figure_curves(tmp_path / "d.png", [{"curves": [{**c, "mean": [1.0, 2.0]}]}])
    with pytest.raises(ValueError, match="integer image"):
        P.figure_decision_surfaces(tmp_path / "e.png", {"x": np.zeros((2, 2))}, (0, 1, 0, 1))
    with pytest.raises(ValueError, match="non-empty"):
        P.figure_loglik(tmp_path / "f.png", {}, "t")


def test_importing_the_study_layer_has_no_side_effects():
    code = ("import os, sys; before = dict(os.environ);"
            "import taskmp_drake.plotting, taskmp_drake.study, taskmp_drake.cli.study;"
            "assert dict(os.environ) == before, 'environment changed';"
            "assert 'matplotlib.pyplot' not in sys.modules;"
            "import matplotlib; print(matplotlib.get_backend() if 'matplotlib' in sys.modules else '')")
    env = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True,
                         text=True)
    assert out.returncode == 0, out.stderr


def test_results_md_tables_equal_the_summary_tables(single_run, tmp_path):
    from taskmp_drake.study import results

    cfg, res = single_run
    (tmp_path / "h.md").write_text("# Results\n")
    out = tmp_path / "R.md"
    assert results.main([str(res["run_dir"].parent.parent), "--header", str(tmp_path / "h.md"),
                         "--out", str(out)]) == 0
    text = out.read_text()
    summary = (res["run_dir"] / "summary.md").read_text()
    per_run = text[text.index("\n## single\n"):]  # after the claims index, methods and figures
    blocks = [b for b in per_run.split("\n\n") if b.startswith("| ")]
    assert len(blocks) >= 4 and all(b in summary for b in blocks)
    assert "--trials 1 --n-train 40" in text  # the command that reproduces the run


def test_results_claims_index_pairs_the_second_seed_and_moves_tables_to_the_appendix(
        single_run, cache_dir, tmp_path):
    """Two base seeds of one command: the index lists every claim of the seed-0 run with the seed-1
    verdict beside it, robust only where both hold or both fail; per-run tables go to the
    appendix; figures are embedded by paths that exist."""
    import shutil

    from taskmp_drake.study import results
    from taskmp_drake.study.tables import compare_claim

    cfg, res = single_run
    root = tmp_path / "logs"
    shutil.copytree(res["run_dir"], root / "single" / res["run_dir"].name)
    cfg1 = tiny("single", seed=1)
    S.run_study(cfg1, out=root, n_jobs=1, progress=False, cache_dir=cache_dir)
    (tmp_path / "h.md").write_text("# Results\n")
    out, app = tmp_path / "R.md", tmp_path / "R-appendix.md"
    assert results.main([str(root), "--header", str(tmp_path / "h.md"), "--out", str(out),
                         "--appendix", str(app)]) == 0
    text, appendix = out.read_text(), app.read_text()
    assert text.index("## Claims index") < text.index("## Every method") < text.index("## Key fig")
    assert "## single" not in text and "## single" in appendix and "R-appendix.md" in text
    for img in re.findall(r"!\[[^]]*\]\(([^)]+)\)", text):
        assert (tmp_path / img).is_file(), img
    runs = {r["config"]["seed"]: r for r in results.runs(root)}
    rows = {s_: [results._typed_rows(runs[s_]["run_dir"] / "results.csv")] for s_ in (0, 1)}
    specs = json.loads((runs[0]["run_dir"] / "tables.json").read_text())
    index = [ln for ln in text.split("## Claims index")[1].split("## Every method")[0].splitlines()
             if ln.startswith("| ") and not ln.startswith("| claim")]
    n = 0
    for spec in (x for x in specs if x["kind"] == "claims"):
        for c in spec["claims"]:
            v = [compare_claim(rows[s_][0], c["a"], c["b"], spec["value"], c.get("factor"))
                 for s_ in (0, 1)]
            if v[0] is None:
                continue
            line = next(ln for ln in index if ln.startswith(f"| {c['text']} ("))
            w = [x["verdict"].split(" (")[0] if x else None for x in v]
            robust = w[0] == w[1] and w[0] in ("holds", "fails")
            assert ("**robust**" in line) == robust, line
            n += 1
    assert n == len(index) > 5
    # --figures: the embedded figures are copied into a folder of their own and linked there
    figs = tmp_path / "figs"
    assert results.main([str(root), "--header", str(tmp_path / "h.md"), "--out", str(out),
                         "--appendix", str(app), "--figures", str(figs)]) == 0
    links = re.findall(r"!\[[^]]*\]\(([^)]+)\)", out.read_text())
    assert links and all(link.startswith("figs/") and (tmp_path / link).is_file() for link in links)
    src = sorted(runs[0]["run_dir"].glob("fig*.png"))
    assert sorted(p.read_bytes() for p in figs.iterdir()) == sorted(p.read_bytes() for p in src)


def test_results_comparison_pairs_runs_apart_from_the_grids_and_lists_changed_verdicts(monkeypatch):
    from taskmp_drake.study import results

    def run(study, diff, tag):
        return {"study": study, "diff": diff, "command": " ".join(["taskmp study", study] + diff),
                "tag": tag, "run_dir": Path("/nowhere") / study / tag}

    earlier = [run("single", ["--reg-covar-grid 0.01 0.1"], "old"), run("single", ["--seed 1"], "old1")]
    current = [run("single", [], "new"), run("single", ["--seed 1"], "new1"),
               run("combination", [], "unpaired")]
    verdicts = {"old": {("t", "c1"): (0.5, 0.4, 0.6, "holds"), ("t", "c2"): (1.0, 0.8, 1.2, "not resolved")},
                "new": {("t", "c1"): (2.0, 1.5, 2.5, "fails"), ("t", "c2"): (1.0, 0.9, 1.1, "not resolved"),
                        ("t", "c3"): (0.1, 0.05, 0.2, "holds")},
                "old1": {("t", "c1"): (0.5, 0.4, 0.6, "holds")}, "new1": {("t", "c1"): (0.5, 0.4, 0.6, "holds")}}
    monkeypatch.setattr(results, "runs", lambda root: earlier)
    monkeypatch.setattr(results, "claim_verdicts", lambda r: verdicts[r["tag"]])
    text = results.render_comparison("EARLIER", current)
    assert "1 of 3 paired claims changed verdict" in text  # c3 has no earlier twin; seed 1 unchanged
    assert "`single/old`, `single/old1`" in text and "nowhere" not in text
    table = [line for line in text.splitlines() if line.startswith("| `")]
    assert table == ["| `taskmp study single` | t | c1 | 0.5 [0.4, 0.6] holds | 2 [1.5, 2.5] fails |"]
    monkeypatch.setattr(results, "runs", lambda root: [])
    assert results.render_comparison("EARLIER", current) == ""


def test_report_only_renders_an_interrupted_run_from_its_finished_cells(single_run, tmp_path):
    import shutil

    cfg, res = single_run
    out = tmp_path / "out"
    run_dir = out / "single" / res["run_dir"].name
    shutil.copytree(res["run_dir"], run_dir)
    store = run_dir / "cells.jsonl"
    store.write_bytes(b"".join(store.read_bytes().splitlines(keepends=True)[:2]))
    for name in ("summary.md", "results.csv"):
        (run_dir / name).unlink()
    again = S.run_study(cfg, out=out, n_jobs=1, progress=False, report_only=True)
    assert again["n_computed"] == 0
    assert store.read_bytes().count(b"\n") == 2  # nothing computed, nothing appended
    n_cells = 4 + len(cfg.tasks) * cfg.trials * (1 + len(TINY_BASELINES))
    assert f"Interrupted run: 2 of {n_cells} final cells finished" in \
        (run_dir / "summary.md").read_text()
    # two K cells of task1, then each method again at the K chosen on validation
    assert len(read_csv(run_dir / "results.csv")) == 3 * len(cfg.methods) * 3
    assert rebuild_and_compare(run_dir) > 0


def test_run_folder_records_every_code_that_computed_its_cells(tmp_path):
    """Resumed cells keep the results of the code that computed them: code.json names it."""
    from taskmp_drake.study.runner import UNKNOWN_CODE, code_identity, record_code

    now = code_identity()
    assert now.startswith("taskmp_drake ")
    assert record_code(tmp_path) == [now]
    assert record_code(tmp_path) == [now]  # the same code is recorded once
    (tmp_path / "code.json").write_text('["taskmp_drake 0.0.1 @ 000000000000"]')
    assert record_code(tmp_path) == ["taskmp_drake 0.0.1 @ 000000000000", now]
    assert record_code(tmp_path, computes=False) == ["taskmp_drake 0.0.1 @ 000000000000", now]
    # cells stored before code.json existed are of unknown code; a report-only run adds nothing
    other = tmp_path / "old"
    other.mkdir()
    (other / "cells.jsonl").write_text('{"key": "k"}\n')
    assert record_code(other, computes=False) == [UNKNOWN_CODE]
    assert record_code(other) == [UNKNOWN_CODE, now]
    (tmp_path / "code.json").write_text('{"not": "a list"}')
    with pytest.raises(ValueError, match="code.json is not valid"):
        record_code(tmp_path)


def test_resuming_cells_of_other_code_warns_and_the_summary_names_both(tmp_path, cache_dir):
    from taskmp_drake.study.runner import code_identity

    cfg = tiny("single", tasks=["task2"], components=[1])
    run_dir = S.run_study(cfg, out=tmp_path, n_jobs=1, progress=False,
                          cache_dir=cache_dir)["run_dir"]
    assert json.loads((run_dir / "code.json").read_text()) == [code_identity()]
    (run_dir / "code.json").write_text('["taskmp_drake 0.0.1 @ 000000000000"]')
    with pytest.warns(UserWarning, match="computed by other code.*0.0.1"):
        S.run_study(cfg, out=tmp_path, n_jobs=1, progress=False, cache_dir=cache_dir)
    text = (run_dir / "summary.md").read_text()
    assert "`taskmp_drake 0.0.1 @ 000000000000`" in text and f"`{code_identity()}`" in text


# ---------------------------------------------------------------------------- typed path


def test_single_study_verified_gate_gets_the_chosen_prior_in_its_cell(single_run, cache_dir,
                                                                       monkeypatch):
    """The prior chosen on validation reaches the verified gate's re-learned Gaussian gate
    through the cell (typed GateConfig built from the cell's parameters), standardised as the
    TaskMP is -- not GaussianGate's defaults (1e-6, unstandardised)."""
    import taskmp_drake.gates as G
    from taskmp_drake.study.context import RunContext

    cfg, _ = single_run
    single = S.get("single")
    chosen = {"reg_covar": {t: 3e-2 for t in cfg.tasks}, "knn_neighbors": {t: 1 for t in cfg.tasks}}
    p = next(c for c in single.cells(cfg, chosen) if "baseline" not in c)
    assert "verified" in p["methods"] and p["reg_covar"] == 3e-2
    built = {}
    real = G.fit_gate

    def spy(name, source, X, W, config, task, basis, cache=None):
        gate, entry = real(name, source, X, W, config, task, basis, cache)
        built[name] = (config, gate)
        return gate, entry

    monkeypatch.setattr(G, "fit_gate", spy)
    rows = single.cell(p, RunContext(cache_dir=str(cache_dir)))
    config, gate = built["verified"]
    assert (config.reg_covar, config.standardize) == (3e-2, cfg.standardize)
    assert isinstance(gate.gate_, G.GaussianGate)
    assert (gate.gate_.reg_covar, gate.gate_.standardize) == (3e-2, True)
    assert {r["method"] for r in rows} >= {"verified", "knn"}


class _Stop(Exception):
    """Raised by the cache spy: the first demonstration set a cell asks for is all we look at."""


@pytest.mark.parametrize("study", sorted(S.STUDIES))
def test_two_runs_in_one_process_each_read_their_own_cache_folder(study, monkeypatch, tmp_path):
    """No module-level state carries the cache folder: a selection cell (and a baseline cell)
    given run context A, then one given B, in the same process, ask the demonstration cache for
    A's folder and then B's (the folder reaches the cache only through ``run``)."""
    from taskmp_drake import demos
    from taskmp_drake.demos import dataset, generate
    from taskmp_drake.study import baselines as SB, runner
    from taskmp_drake.study.context import RunContext

    asked = []

    def spy(cls, task, config, cache_dir=None, use_cache=True):
        asked.append(None if cache_dir is None else str(cache_dir))
        raise _Stop

    for module in (demos, dataset, generate):
        monkeypatch.setattr(module, "cached_demo_set", spy)
    cfg = S.make_config(study, quick=True)
    module = S.get(study)
    for name in ("a", "b"):
        run = RunContext(cache_dir=str(tmp_path / name))
        try:
            p = module.selection_cells(cfg, run=run)[0]
            runner.call_cell("selection", study, run, p)
        except _Stop:  # a study preparing its sets while listing cells stops there
            pass
        assert asked[-1] == run.cache_dir, (study, asked)
        if study in ("single", "combination"):
            with pytest.raises(_Stop):
                SB.cell(SB.cells(cfg, ["knn-regression"])[-1], run)
            assert asked[-1] == run.cache_dir
    assert {tmp_path / "a", tmp_path / "b"} == {Path(d) for d in asked}


def test_the_cache_folder_belongs_to_the_run_not_the_config():
    """``make_config`` refuses a cache folder (pointing at run_study), and no module of the
    package keeps one on a private attribute or a process-wide setter."""
    with pytest.raises(TypeError, match=r"run_study\(cfg, cache_dir=\.\.\.\)"):
        S.make_config("single", quick=True, cache_dir="somewhere")
    package = Path(S.__file__).resolve().parents[1]
    pattern = re.compile(r"(?<![A-Za-z0-9])_cache_dir\b|use_cache_dir|current_cache_dir|use_jobs")
    hits = [f"{f.relative_to(package)}:{i}" for f in sorted(package.rglob("*.py"))
            for i, line in enumerate(f.read_text().splitlines(), 1) if pattern.search(line)]
    assert hits == []


def test_cells_get_the_run_context_one_way(monkeypatch, tmp_path):
    """call_cell passes the typed RunContext to every cell function as ``run``; a cache folder
    or None in its place is refused (no deprecated process-wide folder behind it)."""
    from taskmp_drake.study import runner
    from taskmp_drake.study.context import RunContext

    seen = []
    monkeypatch.setitem(S.CELL_FUNCTIONS, "single", lambda p, run: seen.append(run) or [])
    run = RunContext(cache_dir=str(tmp_path), n_jobs=1)
    assert runner.call_cell("cell", "single", run, {"x": 1}) == [] and seen == [run]
    for bad in (str(tmp_path), None):
        with pytest.raises(TypeError, match="RunContext"):
            runner.call_cell("cell", "single", bad, {"x": 1})
    # a picklable, frozen context (it travels to worker processes with the cell function)
    import pickle

    assert pickle.loads(pickle.dumps(run)) == run
    with pytest.raises(Exception):
        run.cache_dir = "elsewhere"
