"""Single TaskMP: train and test error vs number of components (thesis Fig. 13, 14).

One TaskMP per (task, K, trial), evaluated with the thesis's own Gaussian gating (method
``gating``) and with registered gates over its experts (``gates.GATES``: by default the KNN gate
over best-expert labels and the exhaustive FK-verified selection ``best-pair``, which reads only x
and the forward kinematics of every expert's predicted posture). The covariance prior and the KNN
neighbours are chosen on validation data (:mod:`.selection`) unless given.
"""

from dataclasses import dataclass

import numpy as np

from taskmp_drake.baselines import with_ik
from taskmp_drake.study import baselines as SB, evaluate as E, logs
from taskmp_drake.study.config import ConfigError, StudyConfig, option, thesis
from taskmp_drake.study.selection import (Choice, prior_and_knn_cells, scope_option, value,
                                         with_knn_grid)
from taskmp_drake import plotting
from taskmp_drake._lazy import LazyModule
from taskmp_drake.gate_registry import GATES
from taskmp_drake.study.context import cache_dir_of, gate_config
from taskmp_drake.study.data import cell_data
from taskmp_drake.study.tables import claims_table, curve, stats_columns, table

# estimators load when a cell runs, so the study configuration (--help) stays import-light
G = LazyModule("taskmp_drake.gates")

NAME = "single"


#: Methods followed by k Gauss-Newton steps on the task (``<method>+ik<k>``, k FK per query more).
IK_STEPS = (1, 2)


def _method_choices():
    base = ("gating",) + tuple(g for g in GATES if g != "product-of-gatings")
    return base + tuple(f"{m}+ik{k}" for m in base for k in IK_STEPS)


def split_ik(method):
    """``(base method, Gauss-Newton steps)`` of a method name (``"gating+ik1"`` -> ("gating", 1))."""
    base, sep, k = method.rpartition("+ik")
    return (base, int(k)) if sep and k.isdigit() else (method, 0)


@dataclass
class Config(StudyConfig):
    STUDY = NAME

    tasks: list = option(["task1", "task2"], "tasks to run", "strs",
                         choices=StudyConfig.__dataclass_fields__["tasks"].metadata["choices"],
                         metavar="TASK")
    methods: list = option(["gating", "knn", "verified", "best-pair", "gating+ik1"],
                           "evaluations of each fitted TaskMP: its own gating or a registered gate",
                           "strs", choices=_method_choices, metavar="METHOD")
    knn_neighbors: int = option(None, "KNN gate neighbours; none = chosen on validation from "
                                "--knn-grid", "int", minimum=1, nullable=True)
    knn_grid: list = option([1, 3, 5, 10, 20, 50], "candidate KNN neighbours", "ints", minimum=1)
    n_candidates: int = option(3, "pairs the verified gate checks by the test cycle", "int",
                               minimum=1)
    selection_components: list = option([20, 50], "components at which hyper-parameters are "
                                         "selected", "ints", minimum=1, metavar="K")
    selection_scope: str = scope_option()
    baseline_methods: list = SB.methods_option()

    def check(self):
        super().check()
        bad = [k for k in self.selection_components if k > self.n_train]
        if bad:
            raise ConfigError("selection_components", f"{bad} exceed the {self.n_train} training "
                                                      "points")


CHOICES = (Choice("reg_covar", "reg_covar_grid", "gating"),
           Choice("knn_neighbors", "knn_grid", "knn", after=("reg_covar",)))


# ---------------------------------------------------------------------------- selection


def selection_cells(cfg, run=None):
    """One cell per (task, prior on the grid, selection K, trial), on train and validation only."""
    return prior_and_knn_cells(cfg, CHOICES)


def selection_cell(p, run=None):
    """Fit on train, evaluate the own gating and KNN for every neighbour count on validation;
    ``run`` is the run's :class:`~taskmp_drake.study.context.RunContext`."""

    sets, Xtr, Wtr = cell_data(p, ("train", "validation"), run)
    task, basis = sets["train"].task, sets["train"].basis
    model, info = E.fit_taskmp(p["model"], p["n_components"], p["model_seed"], Xtr, Wtr)
    data = {"validation": sets["validation"].X}
    rows = E.rows_for("gating", task, basis, model.predict, data, p["trial"], info)
    return with_knn_grid(rows, "knn", model, (Xtr, Wtr, task, basis), p, data, info, {})


# ---------------------------------------------------------------------------- cells


def cells(cfg, chosen, run=None):
    out = []
    for task in cfg.tasks:
        for K in cfg.components:
            for t in range(cfg.trials):
                rc = value(chosen, "reg_covar", task, t)
                out.append({**cfg.cell_params(task, t, K, ("train", "validation", "test")),
                            "model": cfg.model_options(rc), "reg_covar": rc, "methods": cfg.methods,
                            "knn_neighbors": value(chosen, "knn_neighbors", task, t),
                            "n_candidates": cfg.n_candidates})
    return out + SB.cells(cfg, cfg.baseline_methods)


def cell(p, run=None):
    """One TaskMP with K components, evaluated by each method on train, validation and test (or
    one baseline of :mod:`taskmp_drake.baselines`, :func:`.baselines.cell`). The verified gate's
    re-learned Gaussian gate gets the cell's chosen prior in the TaskMP's meaning (the chosen
    ``reg_covar``, standardised as the TaskMP), through :func:`.context.gate_config`."""

    if "baseline" in p:
        return SB.cell(p, run)
    sets, Xtr, Wtr = cell_data(p, ("train", "validation", "test"), run)
    task, basis = sets["train"].task, sets["train"].basis
    model, info = E.fit_taskmp(p["model"], p["n_components"], p["model_seed"], Xtr, Wtr)
    data = {"train": Xtr, "validation": sets["validation"].X, "test": sets["test"].X}
    mask = SB.test_mask(sets)
    gates = gate_config(p)
    rows, cache = [], {}
    P = p["n_components"]
    for method in p["methods"]:
        base, steps = split_ik(method)
        if base == "gating":
            predict, fk = model.predict, 0
        else:
            gate, entry = G.fit_gate(base, model, Xtr, Wtr, gates, task, basis, cache)
            predict, fk = E.gate_predict(model, gate), entry.fk_per_query(P, gates)
        if steps:
            predict, fk = with_ik(predict, task, basis, steps), fk + steps
        rows += SB.rows_for(method, task, basis, predict, data, p["trial"],
                            {**info, "fk_per_query": fk}, mask)
    hist = np.asarray(getattr(model, "log_likelihood_history_", []), dtype=float)
    rows[0].setdefault("artefacts", {})["loglik"] = hist
    return rows


def derived_rows(cfg, rows):
    """Rows of every TaskMP method at the K chosen per trial on that trial's validation set."""
    return SB.selected_k_rows(rows, cfg.methods)


# ---------------------------------------------------------------------------- report


def baseline_tables(cfg, task):
    """The floor, every method side by side, and the claims at equal information."""
    where = {"task": task}
    out = [SB.floor_table(f"{task}: representation floor, test-cycle task MSE of the test "
                          f"demonstrations' own weights ({cfg.weight_fit} fit)", where),
           SB.method_table(f"{task}: every method, test MSE at the K chosen per trial on its "
                           "validation set (TaskMP) beside the baselines", where,
                           SB.method_rows(cfg.methods, cfg.baseline_methods))]
    no_fk = [m for m in cfg.methods if m in ("gating", "knn")]
    budget = {"gating": 0, "knn": 0, "verified": cfg.n_candidates, "best-pair": "K"}
    fk = []
    for m in cfg.methods:
        base, steps = split_ik(m)
        if base in ("verified", "best-pair") or steps:
            b = budget.get(base, 0)
            fk.append((m, f"{b} + {steps}" if steps and b else str(b or steps)))
    claims = SB.equal_information_claims(where, no_fk, fk, cfg.baseline_methods)
    return out + SB.claims_tables(task, claims)


ZOOM = {"task1": 15, "task2": 10, "task2-wide": 10}


def report(cfg, run_dir, rows, log, run=None):
    """Figures (Fig. 13/14 per task, arm motions) and summary sections with table specs."""

    figures, sections = [], []
    th = thesis(NAME)
    for task in cfg.tasks:
        curves = []
        for method in cfg.methods:
            for split in ("train", "test"):
                style = {"color": plotting.COLOURS[split],
                         "linestyle": plotting.method_linestyle(method)}
                curves.append(curve(rows, "n_components", f"{method} {split}", task=task,
                                    method=method, split=split, style=style))
        figures.append(plotting.figure_error_vs_components(
            run_dir / f"fig13_14_{task}_error_vs_components.png", curves,
            f"{task}: single TaskMP, MSE vs components ({cfg.n_train} train / {cfg.n_test} test, "
            f"{cfg.trials} trial(s))", zoom_from=ZOOM.get(task)))
        logs.curves(log, f"curves/{task}", curves)
        for r in rows:
            h = (r.get("artefacts") or {}).get("loglik")
            if r["task"] == task and h is not None and len(h) and r["trial"] == 0:
                log.log_scalars(f"training/{task}/K{r['n_components']}/loglik", np.arange(len(h)),
                                np.asarray(h, float), names=["log-likelihood per point"])
        Ks = [(str(K), {"n_components": K}) for K in cfg.components]
        tables = [
            table(f"{task}: test MSE, mean over trials [95 % bootstrap CI]", {"task": task,
                  "split": "test"}, Ks, [(m, {"method": m}, "mean_ci") for m in cfg.methods]),
            table(f"{task}: test MSE of the thesis's gating, every statistic",
                  {"task": task, "split": "test", "method": "gating"}, Ks, stats_columns()),
            table(f"{task}: train MSE, mean over trials", {"task": task, "split": "train"}, Ks,
                  [(m, {"method": m}, "mean") for m in cfg.methods]),
            table(f"{task}: test-cycle (FK) evaluations per query at K = {max(cfg.components)}",
                  {"task": task, "split": "test", "n_components": max(cfg.components)},
                  [(m, {"method": m}) for m in cfg.methods], [("evaluations", {}, "mean")],
                  value="fk_per_query", row_label="method"),
            table(f"{task}: time to choose and predict, microseconds per query at "
                  f"K = {max(cfg.components)} (shared machine)",
                  {"task": task, "split": "test", "n_components": max(cfg.components)},
                  [(m, {"method": m}) for m in cfg.methods],
                  [("mean", {}, "mean"), ("median", {}, "median")],
                  value="choose_us_per_query", row_label="method"),
        ]
        claims = []
        Kset = set(cfg.components)
        g = {"task": task, "split": "test", "method": "gating"}
        if task.startswith("task2") and {10, 50, 110} <= Kset:
            claims += [("Thesis: the test error falls from K = 10 to its minimum at K = 50",
                        {**g, "n_components": 50}, {**g, "n_components": 10}),
                       ("Thesis: over-fitting beyond K = 50 (K = 50 lower than K = 110)",
                        {**g, "n_components": 50}, {**g, "n_components": 110})]
        if task == "task1" and {5, 20} <= Kset:
            claims.append(("Thesis: Task1 converges with more components (K = 20 below K = 5)",
                           {**g, "n_components": 20}, {**g, "n_components": 5}))
        for m in cfg.methods:
            if m != "gating" and m != "best-pair" and cfg.components:
                K = max(cfg.components)
                claims.append((f"ours: {m} below the own gating at K = {K}",
                               {"task": task, "split": "test", "method": m, "n_components": K},
                               {**g, "n_components": K}))
        if claims:
            tables.append(claims_table(f"{task}: claims (paired trials)", claims))
        tables += baseline_tables(cfg, task)
        text = []
        if task in th:
            t = th[task]
            text.append(f"Thesis ({t['where']}): train {t['train']:.3g}, test {t['test']:.3g}.")
        sections.append({"title": f"Single TaskMP, {task} (Fig. 13, 14)", "text": text,
                         "tables": tables})
    figures += logs.examples(log, run_dir, cfg, rows, "gating",
                             cache_dir=cache_dir_of(run))
    return figures, sections
