"""Combination of TaskMPs on a combined task (thesis Fig. 15, 16) and "fewer components, less data".

A combined task is a task of ``tasks.SUB_TASKS`` (``--tasks``, default Task1: sub-tasks y_11 and
y_ee; ``spatial-pose``: the ``ee`` position (x, y, z) and orientation (rx, ry, rz) of the 7-DoF
arm; Task3: three heights). The product has one split-trained TaskMP factor per sub-task, each on
that sub-task's columns of x (read from the sub-task's variable names), with K components each,
evaluated with every registered gate of ``gates.GATES`` -- including the exhaustive FK-verified
selection ``best-pair`` (P = K^M test-cycle evaluations per query, reads only x and the forward
kinematics of each pair's predicted posture: a deployable method, not a peek at the test w) and
the verified top-m gate -- against a single TaskMP of the same number of *trained* components
(M K) and gmr's Gaussian mixture regression. Decision surfaces (Fig. 16) at
``surface_components`` for tasks with a 2-D x; test error vs training-set size in two range
settings at ``size_components`` (narrow: the ``<task>-narrow`` variant of ``study.data``).

Errors: ``mse`` sums the squared errors of every task variable (on ``spatial-pose`` metres² of
the position plus radians² of the orientation); a sub-task with more than one variable also gets
its own column ``mse_<sub-task>`` (the sum over its variables: ``mse_spatial-position`` in m²,
``mse_spatial-orientation`` in rad²), and the summary reports it separately. One-variable
sub-tasks (Task1's heights) are the ``mse_dim<d>`` columns already.

Best pairs are labelled by the ``criterion`` error (default: the whole via constraint, which also
penalises a posture whose tips leave the line x = x_c). That is why the exhaustive selection can
lose to a learned gate on the *task* MSE in some rows: it minimises the constraint error, and a
pair with a slightly larger constraint error can have a smaller task error. ``--criterion task``
labels by the task error (the thesis's choice).
"""

import time
from dataclasses import dataclass

import numpy as np

from taskmp_drake.study import baselines as SB, evaluate as E, logs
from taskmp_drake.study.config import ConfigError, StudyConfig, option, thesis
from taskmp_drake.study.context import cache_dir_of, gate_config
from taskmp_drake.study.data import base_task, cell_data, make_task, task_names
from taskmp_drake.study.selection import (Choice, prior_and_knn_cells, scope_option, value,
                                         with_knn_grid)
from taskmp_drake import plotting
from taskmp_drake._lazy import LazyModule
from taskmp_drake.gate_registry import GATES
from taskmp_drake.study.tables import claims_table, curve, stats_columns, table
from taskmp_drake.tasks import SUB_TASKS

# estimators load when a cell runs, so the study configuration (--help) stays import-light
G = LazyModule("taskmp_drake.gates")

NAME = "combination"

#: Range settings of the size sweep -> the suffix of the combined task's key (``study.data``).
RANGE_SETTINGS = {"wide": "", "narrow": "-narrow"}


def _gate_choices():
    return tuple(GATES)


def _combined_choices():
    return tuple(SUB_TASKS)


def range_key(task, setting):
    """Task key of combined task ``task`` in range setting ``setting`` (wide: the task itself)."""
    return task + RANGE_SETTINGS[setting]


def sub_tasks(task_key):
    """The sub-tasks (``tasks.SUB_TASKS``) of the combined task of a task key."""

    return SUB_TASKS[base_task(task_key)]


def sub_columns(task_key):
    """Columns of the combined task's x that each sub-task's variables occupy (one list each)."""
    names = list(make_task(task_key).variable_names)
    return [[names.index(v) for v in make_task(sub).variable_names] for sub in sub_tasks(task_key)]


def error_groups(task_key):
    """``{column: (sub-task, x columns, unit)}`` of the sub-tasks with more than one variable.

    Their squared errors summed over the sub-task's variables get a result column of their own
    (``mse_<sub-task>``); one-variable sub-tasks are the ``mse_dim<d>`` columns already.
    """
    task = make_task(task_key)
    out = {}
    for sub, cols in zip(sub_tasks(task_key), sub_columns(task_key)):
        if len(cols) > 1:
            units = sorted({task.units[c] for c in cols})
            out[f"mse_{sub}"] = (sub, cols, f"{units[0]}²" if len(units) == 1 else "mixed units")
    return out


def _with_groups(rows, groups):
    """Rows with one ``mse_<sub-task>`` column per error group (sum of its ``mse_dim`` columns)."""
    for r in rows:
        for col, (_sub, cols, _unit) in groups.items():
            r[col] = float(sum(r[f"mse_dim{d}"] for d in cols))
    return rows


@dataclass
class Config(StudyConfig):
    STUDY = NAME

    tasks: list = option(["task1"], "combined tasks to run (tasks with sub-tasks in "
                         "tasks.SUB_TASKS: one product factor per sub-task)", "strs",
                         choices=_combined_choices, metavar="TASK")
    components: list = option([2, 3, 4, 5, 6, 7, 8, 9], "components per factor (Fig. 15)",
                              "ints", minimum=1, metavar="K")
    gates: list = option(["product-of-gatings", "gaussian", "knn", "discriminative", "verified",
                          "best-pair"], "gates of the product", "strs", choices=_gate_choices,
                         metavar="GATE")
    baselines: list = option(["single", "gmr"], "baselines with 2 K components", "strs",
                             choices=("single", "gmr"))
    selection_scope: str = scope_option()
    baseline_methods: list = SB.methods_option()
    surface_components: int = option(5, "components per factor of the decision surfaces (Fig. 16)",
                                     "int", minimum=1)
    surface_grid: int = option(61, "decision-surface grid points per axis", "int", minimum=2)
    sizes: list = option([50, 100, 200, 300, 500], "training-set sizes of the size sweep (at most "
                         "--n-train)", "ints", minimum=2, metavar="N")
    size_components: int = option(5, "components per factor in the size sweep", "int", minimum=1)
    range_settings: list = option(["wide", "narrow"], "range settings of the size sweep", "strs",
                                  choices=tuple(RANGE_SETTINGS))
    knn_neighbors: int = option(None, "KNN gate neighbours; none = chosen on validation from "
                                "--knn-grid", "int", minimum=1, nullable=True)
    knn_grid: list = option([1, 3, 5, 10, 20, 50], "candidate KNN neighbours", "ints", minimum=1)
    n_candidates: int = option(3, "pairs the verified gate checks by the test cycle", "int",
                               minimum=1)
    selection_components: list = option([5], "components per factor at which hyper-parameters "
                                         "are selected", "ints", minimum=1, metavar="K")

    def check(self):
        n = self.n_train
        M = max(len(sub_tasks(t)) for t in self.tasks)
        need = M * max(self.components) if self.baselines else max(self.components)
        if need > n:
            raise ConfigError("components", f"up to {max(self.components)} per factor need "
                                            f"{need} <= n_train = {n} training points (the single "
                                            f"baseline has M K, M = {M} factors)")
        missing = [range_key(t, r) for t in self.tasks for r in self.range_settings
                   if range_key(t, r) not in task_names()]
        if missing:
            raise ConfigError("range_settings", f"no task variant {', '.join(missing)} "
                                                "(study.data.VARIANTS)")
        if max(self.sizes) > n:
            raise ConfigError("sizes", f"{self.sizes} exceed n_train = {n} (smaller sets are "
                                       "prefixes of the n_train set)")
        if M * self.size_components > min(self.sizes):
            raise ConfigError("size_components", f"{self.size_components} needs M K = "
                                                 f"{M * self.size_components} <= the smallest "
                                                 f"training-set size {min(self.sizes)}")
        if M * max(self.selection_components) > n:
            raise ConfigError("selection_components", f"{self.selection_components} exceed "
                                                      f"n_train / M = {n // M}")

    def task_keys(self):
        return list(dict.fromkeys([k for t in self.tasks for k in
                                   [t] + [range_key(t, r) for r in self.range_settings]]))


CHOICES = (Choice("reg_covar", "reg_covar_grid", "product/gaussian"),
           Choice("knn_neighbors", "knn_grid", "product/knn", after=("reg_covar",)))


def _fit_product(p, Xtr, Wtr):
    t0 = time.perf_counter()
    K = p["n_components"]
    split = sub_columns(p["task"])
    from taskmp_drake.product import ProductTaskMP

    product = ProductTaskMP.fit_split(Xtr, Wtr, n_components=[K] * len(split), split=split,
                                      random_state=p["model_seed"], **p["model"])
    return product, {"fit_seconds": time.perf_counter() - t0, "n_pairs": product.n_experts}


# ---------------------------------------------------------------------------- selection


def selection_cells(cfg, run=None):
    """One cell per (task, prior on the grid, selection K, trial), on train and validation only."""
    return prior_and_knn_cells(cfg, CHOICES)


def selection_cell(p, run=None):
    """Fit the product on train; its Gaussian gate and KNN (every grid value) on validation."""

    sets, Xtr, Wtr = cell_data(p, ("train", "validation"), run)
    task, basis = sets["train"].task, sets["train"].basis
    product, info = _fit_product(p, Xtr, Wtr)
    data = {"validation": sets["validation"].X}
    rows, cache = [], {}
    gate, _ = G.fit_gate("gaussian", product, Xtr, Wtr, gate_config(p), task, basis, cache)
    rows += E.rows_for("product/gaussian", task, basis, E.gate_predict(product, gate), data,
                       p["trial"], info)
    rows = with_knn_grid(rows, "product/knn", product, (Xtr, Wtr, task, basis), p, data, info,
                         cache)
    return _with_groups(rows, error_groups(p["task"]))


# ---------------------------------------------------------------------------- cells


def cells(cfg, chosen, run=None):
    out = []
    for task in cfg.tasks:
        out += _task_cells(cfg, chosen, task)
    return out + SB.cells(cfg, cfg.baseline_methods, part="components", range_setting="wide",
                          n_used=cfg.n_train)


def derived_rows(cfg, rows):
    """Rows of every K-swept method at the K chosen per trial on that trial's validation set."""
    comp = [r for r in rows if r.get("part") == "components"]
    return SB.selected_k_rows(comp, set(_methods(cfg)), group=("task", "part"))


def has_surface(task):
    """Decision surfaces are drawn over a 2-D task variable only."""
    return len(make_task(task).variable_names) == 2


def _task_cells(cfg, chosen, task):
    splits = ("train", "validation", "test")
    def extras(t):  # the trial's chosen prior and neighbours (pooled: the same for every trial)
        rc, kn = value(chosen, "reg_covar", task, t), value(chosen, "knn_neighbors", task, t)
        return {"model": cfg.model_options(rc), "reg_covar": rc, "knn_neighbors": kn,
                "n_candidates": cfg.n_candidates}

    out = []
    surf_K = nearest(cfg.components, cfg.surface_components) if has_surface(task) else None
    for K in cfg.components:
        for kind in ["product"] + list(cfg.baselines):
            for t in range(cfg.trials):
                c = {**cfg.cell_params(task, t, K, splits), **extras(t), "part": "components",
                     "model_kind": kind, "range_setting": "wide", "n_used": cfg.n_train}
                if kind == "product":
                    c.update(gates=cfg.gates, surface=bool(t == 0 and K == surf_K),
                             surface_grid=cfg.surface_grid)
                out.append(c)
    for rs in cfg.range_settings:
        for n in cfg.sizes:
            for kind in ("product", "single"):
                for t in range(cfg.trials):
                    c = {**cfg.cell_params(range_key(task, rs), t, cfg.size_components, splits),
                         **extras(t), "part": "sizes", "model_kind": kind, "range_setting": rs,
                         "n_used": n}
                    if kind == "product":
                        c.update(gates=[g for g in cfg.gates if g != "product-of-gatings"],
                                 surface=False)
                    out.append(c)
    return out


def nearest(ks, want):
    """``want`` if swept, else the largest swept K below it (else the smallest)."""
    below = [k for k in ks if k <= want]
    return max(below) if below else min(ks)


def _gmr_predict(Xtr, Wtr, n_components, seed, reg_covar):
    """gmr's Gaussian mixture regression: a GMM on [x, w] conditioned on x (its mean).

    The joint mixture is fitted with scikit-learn's ``GaussianMixture`` on [x, w] standardised as
    ``TaskMP(standardize=True)`` standardises them (x per column, w by one scalar), so that
    ``reg_covar`` -- added to the diagonal of every standardised covariance, keeping the
    rank-deficient weight covariances positive definite -- means what it means for the study's
    TaskMPs. The mixture is mapped back to original units exactly (means m + D mu', covariances
    D C' D) and handed to ``gmr.GMM``, whose ``predict`` conditions on x. (gmr's own
    ``from_samples`` has no regulariser.)
    """
    from gmr import GMM
    from sklearn.mixture import GaussianMixture

    Z = np.hstack([Xtr, Wtr])
    x_scale = Xtr.std(axis=0)
    w_scale = float(np.sqrt(np.mean(Wtr.var(axis=0))))
    scale = np.concatenate([np.where(x_scale > 0, x_scale, 1.0),
                            np.full(Wtr.shape[1], w_scale if w_scale > 0 else 1.0)])
    shift = Z.mean(axis=0)
    gm = GaussianMixture(n_components=n_components, covariance_type="full", reg_covar=reg_covar,
                         random_state=seed, max_iter=200).fit((Z - shift) / scale)
    model = GMM(n_components=n_components, priors=gm.weights_, means=gm.means_ * scale + shift,
                covariances=gm.covariances_ * scale[None, :, None] * scale[None, None, :],
                random_state=seed)
    idx = np.arange(Xtr.shape[1])
    return lambda X: model.predict(idx, X)


def surface_grid(task, n):
    lo = np.array([task.ranges[v][0] for v in task.variable_names])
    hi = np.array([task.ranges[v][1] for v in task.variable_names])
    return np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n)


def cell(p, run=None):
    """One cell: ``model_kind`` product (every gate), single (M K, own gating; for reference also
    KNN and the exhaustive selection over its experts) or gmr (M K), M = number of sub-tasks;
    or one baseline of :mod:`taskmp_drake.baselines` (:func:`.baselines.cell`). The re-learned
    Gaussian gates get the TaskMPs' covariance prior in the TaskMPs' meaning
    (:func:`.context.gate_config`)."""

    if "baseline" in p:
        return _with_groups(SB.cell(p, run), error_groups(p["task"]))
    sets, Xtr, Wtr = cell_data(p, ("train", "validation", "test"), run)
    task, basis = sets["train"].task, sets["train"].basis
    data = {"train": Xtr, "validation": sets["validation"].X, "test": sets["test"].X}
    K = p["n_components"]
    KM = len(sub_tasks(p["task"])) * K  # components a single model gets: the product's total
    extras = {"trained_components": KM}
    gates = gate_config(p)
    rows, cache = [], {}
    mask = SB.test_mask(sets, p.get("n_used"))

    def rows_for(*args):  # the evaluate rows plus the near-jump split of the test row
        return SB.rows_for(*args, mask=mask)

    if p["model_kind"] == "product":
        product, info = _fit_product(p, Xtr, Wtr)
        extras.update(info)
        surfaces = {}
        for name in p["gates"]:
            gate, entry = G.fit_gate(name, product, Xtr, Wtr, gates, task, basis, cache)
            rows += rows_for(f"product/{name}", task, basis, E.gate_predict(product, gate), data,
                               p["trial"], {**extras, "fk_per_query":
                                            entry.fk_per_query(product.n_experts, gates)})
            if p.get("surface"):
                gx, gy = surface_grid(task, p["surface_grid"])
                surfaces[name] = np.flipud(G.decision_surface(gate, gx, gy))  # row 0 = top
        if surfaces:
            rows[-1].setdefault("artefacts", {})["surfaces"] = surfaces
            rows[-1]["artefacts"]["pair_index"] = [[i // K, i % K] for i in range(K * K)]
    elif p["model_kind"] == "single":
        model, info = E.fit_taskmp(p["model"], KM, p["model_seed"], Xtr, Wtr)
        extras.update(info)
        rows += rows_for("single", task, basis, model.predict, data, p["trial"],
                           {**extras, "fk_per_query": 0})
        if p["part"] == "components":
            for name, label in (("knn", "single/knn"), ("best-pair", "single/best-pair")):
                gate, entry = G.fit_gate(name, model, Xtr, Wtr, gates, task, basis, cache)
                rows += rows_for(label, task, basis, E.gate_predict(model, gate), data,
                                   p["trial"], {**extras, "fk_per_query":
                                                entry.fk_per_query(KM, gates)})
    elif p["model_kind"] == "gmr":
        t0 = time.perf_counter()
        predict = _gmr_predict(Xtr, Wtr, KM, p["model_seed"], p["model"]["reg_covar"])
        extras["fit_seconds"] = time.perf_counter() - t0
        rows += rows_for("gmr", task, basis, predict, data, p["trial"],
                           {**extras, "fk_per_query": 0})
    else:
        raise ValueError(f"unknown model kind {p['model_kind']!r}")
    return _with_groups(rows, error_groups(p["task"]))


# ---------------------------------------------------------------------------- report


def _methods(cfg):
    m = [f"product/{g}" for g in cfg.gates]
    if "single" in cfg.baselines:
        m += ["single", "single/knn", "single/best-pair"]
    if "gmr" in cfg.baselines:
        m.append("gmr")
    return m


def _style(method):
    fam = method.split("/")[-1] if method.startswith("product/") else method.split("/")[0]
    return {"color": plotting.colour(fam),
            "linestyle": "-" if method.startswith("product/") else
            (":" if "/" in method else "--"),
            "marker": "o" if method.startswith("product/") else "s"}


def _file(stem, task):
    """Figure file of a task: Task1 keeps the thesis's figure names, other tasks add their key."""
    return f"{stem}.png" if task == "task1" else f"{stem}_{task}.png"


def _values(task):
    """(result column, label) of the errors the tables report: the task MSE, then per group."""
    groups = error_groups(task)
    return [("mse", "Test MSE" + (" (all task variables: " + " + ".join(
        u for _s, _c, u in groups.values()) + ")" if groups else ""))] + \
        [(col, f"Test MSE of {sub} ({unit})") for col, (sub, _c, unit) in groups.items()]


def report(cfg, run_dir, rows, log, run=None):
    figures, sections = [], []
    for task in cfg.tasks:
        keys = {task} | {range_key(task, r) for r in cfg.range_settings}
        f, sec = _task_report(cfg, run_dir, [r for r in rows if r.get("task") in keys], log, task)
        figures += f
        sections += sec
    comp = [r for r in rows if r.get("part") == "components"]
    figures += logs.examples(log, run_dir, cfg, comp, "product/knn" if "knn" in cfg.gates
                             else f"product/{cfg.gates[0]}",
                             cache_dir=cache_dir_of(run))
    return figures, sections


def _baseline_tables(cfg, task, present):
    """The floor, every method side by side (K chosen per trial on validation), and the claims
    at equal information: without FK at query time, and with FK at a stated budget."""
    M = len(sub_tasks(task))
    where = {"task": task, "part": "components"}
    methods = _methods(cfg)
    out = [SB.floor_table(f"{task}: representation floor, test-cycle task MSE of the test "
                          f"demonstrations' own weights ({cfg.weight_fit} fit)", where),
           SB.method_table(f"{task}: every method, test MSE at the K chosen per trial on its "
                           "validation set (TaskMP products, single, gmr) beside the baselines",
                           where, SB.method_rows(methods, cfg.baseline_methods))]
    no_fk = [m for m in methods if m in ("product/knn", "product/gaussian", "single", "gmr")]
    fk = [(m, b) for m, b in (("product/verified", str(cfg.n_candidates)),
                              ("product/best-pair", f"K^{M}"), ("single/best-pair", f"{M} K"))
          if m in methods]
    claims = SB.equal_information_claims(where, no_fk, fk, cfg.baseline_methods)
    if "product/best-pair" in methods and "single/best-pair" in methods:
        w = {**where, "split": "test"}
        claims.append((f"with FK: the product's exhaustive selection (K^{M} FK / query) below "
                       f"the single TaskMP's exhaustive selection over its {M} K experts "
                       f"({M} K FK / query)", {**w, "method": SB.selected("product/best-pair")},
                       {**w, "method": SB.selected("single/best-pair")}))
    return out + SB.claims_tables(task, claims)


def _task_report(cfg, run_dir, rows, log, task):
    """Figures and sections of one combined task: the component sweep (Fig. 15, 16), its
    tables and claims, and the size sweep."""
    M = len(sub_tasks(task))
    comp = [r for r in rows if r.get("part") == "components"]
    methods = _methods(cfg)
    figures = _component_figures(cfg, run_dir, comp, log, task, methods)
    sizes = [r for r in rows if r.get("part") == "sizes"]
    size_methods = [f"product/{g}" for g in cfg.gates if g != "product-of-gatings"] + ["single"]
    figures += _size_figures(cfg, run_dir, sizes, log, task, size_methods)
    Kmax = max(cfg.components)
    g = {"task": task, "part": "components", "split": "test", "n_components": Kmax}
    src = "Thesis" if task == "task1" else "Thesis (on Task1)"
    tables = _component_tables(cfg, task, methods) + _component_claims(cfg, task, g, src)
    sections = [{"title": f"Combination of {M} TaskMPs, {task} (Fig. 15, 16)",
                 "text": _task_text(cfg, task), "tables": tables}]
    if sizes:
        sections.append(_size_section(cfg, task, size_methods, src))
    return figures, sections


def _component_figures(cfg, run_dir, comp, log, task, methods):
    """Fig. 15 (test MSE per gate, train vs test, per sub-task) and Fig. 16 (decision surfaces)."""
    M = len(sub_tasks(task))
    MK = f"{M} K"
    values = _values(task)
    figures = []
    left = [curve(comp, "n_components", m, method=m, split="test", style=_style(m)) for m in methods]
    right = []
    for m in ("product/gaussian", "product/best-pair"):
        if m.split("/")[1] in cfg.gates:
            for split in ("train", "test"):
                right.append(curve(comp, "n_components", f"{m} {split}", method=m, split=split,
                                   style={"color": plotting.colour(m.split("/")[1]),
                                          "linestyle": "-" if split == "test" else "--"}))
    panels = [{"curves": left, "title": f"test MSE per gate (single/gmr: {MK} components)"},
              {"curves": right, "title": "train vs test"}]
    for col, label in values[1:]:
        cs = [curve(comp, "n_components", m, value=col, method=m, split="test", style=_style(m))
              for m in methods]
        panels.append({"curves": cs, "title": label})
        logs.curves(log, f"curves/{task}/test_{col}", cs)
    figures.append(plotting.figure_curves(
        run_dir / _file("fig15_combination_error_vs_components", task), panels,
        title=f"{task}: product of {M} TaskMPs ({cfg.n_train} train / {cfg.n_test} test, "
              f"{cfg.trials} trial(s))", xlabel="components per TaskMP (K)"))
    logs.curves(log, f"curves/{task}/test", left)
    logs.curves(log, f"curves/{task}/train_vs_test", right)
    surf = [r for r in comp if (r.get("artefacts") or {}).get("surfaces")]
    if surf:
        s = surf[0]["artefacts"]["surfaces"]
        gx, gy = surface_grid(make_task(task), cfg.surface_grid)
        imgs = {g: np.asarray(s[g], dtype=np.int64) for g in cfg.gates if g in s}
        K = surf[0]["n_components"]
        names = {i: f"({i // K + 1}, {i % K + 1})" for i in range(K * K)}
        axes = ", ".join(make_task(task).variable_names)
        figures.append(plotting.figure_decision_surfaces(
            run_dir / _file("fig16_decision_surfaces", task), imgs,
            (gx[0], gx[-1], gy[0], gy[-1]),
            title=f"{task}: chosen pair ({' expert, '.join(sub_tasks(task))} expert) over "
                  f"({axes}), K = {K} per factor", pair_names=names))
        for g, img in imgs.items():
            log.log_image(f"decision_surfaces/{g}" if task == "task1"
                          else f"decision_surfaces/{task}/{g}", img)
    return figures


def _size_figures(cfg, run_dir, sizes, log, task, size_methods):
    """Test MSE vs training-set size in every range setting."""
    M = len(sub_tasks(task))
    figures = []
    panels = []
    for rs in cfg.range_settings:
        cs = [curve(sizes, "n_used", m, method=m, split="test", range_setting=rs, style=_style(m))
              for m in size_methods]
        panels.append({"curves": cs, "title": f"{rs} ranges", "xlabel": "training points"})
        logs.curves(log, f"curves/{task}/sizes/{rs}", cs, timeline="n_train")
    if panels:
        figures.append(plotting.figure_curves(
            run_dir / _file("combination_error_vs_training_size", task), panels,
            title=f"{task} test MSE vs training-set size: product {M} x {cfg.size_components} "
                  f"vs single TaskMP of {M * cfg.size_components}"))
    return figures


def _component_tables(cfg, task, methods):
    """The component sweep's tables: error statistics per K and the cost per query."""
    M = len(sub_tasks(task))
    MK = f"{M} K"
    values = _values(task)
    Ks = [(str(K), {"n_components": K}) for K in cfg.components]
    base = {"task": task, "part": "components", "split": "test"}
    Kmax = max(cfg.components)
    g = {**base, "n_components": Kmax}
    tables = []
    for col, label in values:
        tables += [
            table(f"{task}: {label} per factor K, mean over trials [95 % bootstrap CI] "
                  f"(single/gmr: {MK} components)", base, Ks,
                  [(m, {"method": m}, "mean_ci") for m in methods], value=col),
            table(f"{task}: {label}, median over trials", base, Ks,
                  [(m, {"method": m}, "median") for m in methods], value=col)]
        if col == "mse":
            tables += [
                table(f"{task}: Test MSE, share of failed trials (> 10x the cell median)", base,
                      Ks, [(m, {"method": m}, "failure_rate") for m in methods]),
                table(f"{task}: Train MSE, mean over trials", {**base, "split": "train"}, Ks,
                      [(m, {"method": m}, "mean") for m in methods])]
        tables.append(table(f"{task}: {label} at K = {Kmax} per factor, every statistic", g,
                            [(m, {"method": m}) for m in methods], stats_columns(),
                            row_label="method", value=col))
    tables += [
        table(f"{task}: Test constraint MSE (whole via constraint; best pairs labelled by the "
              f"`{cfg.criterion}` error), mean", base, Ks,
              [(m, {"method": m}, "mean") for m in methods], value="constraint_mse"),
        table(f"{task}: Cost per query at K = {Kmax}: test-cycle (FK) evaluations", g,
              [(m, {"method": m}) for m in methods],
              [("evaluations", {}, "mean")], value="fk_per_query", row_label="method"),
        table(f"{task}: Cost per query at K = {Kmax}: microseconds to choose and predict (shared "
              "machine)", g, [(m, {"method": m}) for m in methods],
              [("mean", {}, "mean"), ("median", {}, "median")], value="choose_us_per_query",
              row_label="method"),
    ]
    return tables


def _component_claims(cfg, task, g, src):
    """The claims at the largest K (paired trials) and the baselines' tables."""
    M = len(sub_tasks(task))
    MK = f"{M} K"
    Kmax = g["n_components"]
    values = _values(task)
    tables = []
    # (claim, method A, method B); a claim is made when the run has both methods
    candidates = [
        (f"{src}: exhaustive selection below the gaussian gate at K = {Kmax}",
         "product/best-pair", "product/gaussian"),
        (f"{src}: exhaustive selection below the knn gate at K = {Kmax}",
         "product/best-pair", "product/knn"),
        (f"{src}: KNN below the re-learned Gaussian gating at K = {Kmax}",
         "product/knn", "product/gaussian"),
        (f"{src}: the re-learned gating below the product of gatings (Eq. 42) at K = {Kmax}",
         "product/gaussian", "product/product-of-gatings"),
        (f"{src}: the product (KNN) below a single TaskMP of {MK} = {M * Kmax}",
         "product/knn", "single"),
        (f"ours: the product (KNN) below gmr with {MK} = {M * Kmax}", "product/knn", "gmr"),
        (f"ours: verified top-{cfg.n_candidates} below the Gaussian gate it wraps",
         "product/verified", "product/gaussian"),
        (f"ours: the product's exhaustive selection below a single TaskMP of {MK} = {M * Kmax}",
         "product/best-pair", "single"),
    ]
    present = {f"product/{gate}" for gate in cfg.gates} | set(cfg.baselines)
    claims = [(title, {**g, "method": a}, {**g, "method": b}) for title, a, b in candidates
              if a in present and b in present]
    for col, label in values:
        tables.append(claims_table(f"{task}: claims at the largest K (paired trials), {label}",
                                   claims, value=col))
    tables += _baseline_tables(cfg, task, present)
    return tables


def _task_text(cfg, task):
    """The section's sentences: the thesis's or what the task is, and what the selection does."""
    M = len(sub_tasks(task))
    values = _values(task)
    th = thesis(NAME)
    text = [f"Thesis: {th.get('text', '')}" if task == "task1" else
            f"Not in the thesis (which combines the two heights of Task1): one factor per "
            f"sub-task of {task} ({', '.join(sub_tasks(task))}), each on its own columns of x.",
            f"Best pairs are found by exhaustive FK-verified selection: every pair's "
            f"predicted posture is put through the forward kinematics at the query x "
            f"(P = K^{M} evaluations per query, no test w is read), and the lowest "
            f"`{cfg.criterion}` error wins; it can lose to a learned gate on the task "
            "MSE because it minimises the constraint error, not the task error."]
    if len(values) > 1:
        text.append("The task MSE sums the squared errors of every task variable ("
                    + " + ".join(u for _s, _c, u in error_groups(task).values())
                    + "); the tables per sub-task report each group on its own: "
                    + ", ".join(f"`{c}`" for c, _l in values[1:]) + ".")
    return text


def _size_section(cfg, task, size_methods, src):
    """The size sweep's section: error vs training points and its claims (test split only)."""
    M = len(sub_tasks(task))
    values = _values(task)
    sz = [(str(n), {"n_used": n}) for n in cfg.sizes]
    st = []
    size_claims = []
    for rs in cfg.range_settings:
        w0 = {"task": range_key(task, rs), "part": "sizes", "split": "test",
              "range_setting": rs}
        for col, label in values:
            st.append(table(f"{task}, {rs} ranges: {label} vs training points, mean "
                            f"[95 % CI] (product {M} x {cfg.size_components} vs single "
                            f"{M * cfg.size_components})", w0, sz,
                            [(m, {"method": m}, "mean_ci") for m in size_methods],
                            row_label="n_train", value=col))
            st.append(table(f"{task}, {rs} ranges: {label} vs training points, median",
                            w0, sz, [(m, {"method": m}, "median") for m in size_methods],
                            row_label="n_train", value=col))
        gate = "knn" if "knn" in cfg.gates else size_methods[0].split("/")[-1]
        for n in cfg.sizes:
            w = {**w0, "n_used": n}
            size_claims.append((f"{src}: fewer components, less data — product ({gate}) "
                                f"below single, {rs}, n = {n}",
                                {**w, "method": f"product/{gate}"}, {**w, "method": "single"}))
    st.append(claims_table(f"{task}: claims of the size sweep (paired trials)", size_claims))
    return {"title": f"{task}: fewer components, less data (test split only)", "text": [],
            "tables": st}
