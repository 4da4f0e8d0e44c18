"""Blending TaskMPs over time for sequential tasks (issue 22; the thesis's Sec. 7 open item).

A sequential task x = (x_1, x_2) asks sub-task 1 at t1 = 0.35 and sub-task 2 at t2 = 0.7 of one
rest-to-rest motion (:mod:`taskmp_drake.sequential`). Methods (rows ``method``):

* ``cross-fade``, ``product``, ``learned``: two TaskMPs, each trained on ``n_train`` single-via
  demonstrations of its own sub-task at its own via time, blended per time step (Eq. 19-21,
  :mod:`taskmp_drake.blending`) with the fixed cross-fade, alpha = 1, or activations learned on
  ``n_activation`` sampled sequential tasks of the trial (their own seed: neither validation nor
  test) by minimising the test-cycle error at both via times;
* ``sequential-taskmp``: one TaskMP trained on ``2 n_train`` optimal sequential demonstrations
  (equal total demonstrations).

Protocol: per trial disjoint seeds (training sets of both sub-tasks, the sequential training set,
the activation tasks, validation and test); the covariance prior is chosen per *unit* on
validation data (:data:`CHOICES`): unit ``<task>/primitives`` by the primitives' own test-cycle
error on validation tasks of their sub-tasks (independent of how they are blended), unit
``<task>/sequential`` by the sequential TaskMP's error on validation sequential tasks. At the
chosen prior every method runs at every K; the K of each method is chosen by the lowest median
validation MSE over trials (:func:`select`). Test numbers: the test-cycle error at each via time
(``mse_t1``, ``mse_t2``; ``mse`` is their sum, per point, averaged), and ``cost_ratio``: median over
test tasks of ``int |q''|^2`` of the predicted mean motion over the optimal demonstration's cost
(below 1 is possible: a prediction that misses its targets can be cheaper). Claims compare paired
trials (the same test tasks for every method).
"""

import time
from dataclasses import dataclass

import numpy as np

from taskmp_drake import plotting
from taskmp_drake.study.context import cache_dir_of as _cache_of
from taskmp_drake.study.config import ConfigError, StudyConfig, option
from taskmp_drake.study.selection import Choice, candidates
from taskmp_drake.study.tables import claims_table, match, table

NAME = "blending"
METHODS = ("cross-fade", "product", "learned", "sequential-taskmp")
BLENDS = ("cross-fade", "product", "learned")
SELECTION_METHOD = "selection"
#: Offset of the extra seeds (sub-task sets, activation tasks) above the package's seed blocks
EXTRA_SEED = 10**6


def _sequential_names():
    from taskmp_drake.sequential import SEQUENTIAL_TASKS

    return tuple(SEQUENTIAL_TASKS)


@dataclass
class Config(StudyConfig):
    STUDY = NAME

    tasks: list = option(["derived"], "selection units <task>/primitives and <task>/sequential "
                         "(derived from --sequential-tasks)", "strs", cli=False)
    sequential_tasks: list = option(["seq-task2", "seq-task1"], "sequential tasks to run", "strs",
                                    choices=_sequential_names, metavar="TASK")
    components: list = option([2, 3, 5], "components of every TaskMP", "ints", minimum=1,
                              metavar="K")
    n_activation: int = option(30, "sampled sequential tasks per trial the activations are "
                               "learned on", "int", minimum=1)
    activation_iterations: int = option(200, "Nelder-Mead iterations per start of the "
                                        "activation learning", "int", minimum=1)
    selection_components: list = option([3], "components at which the covariance prior is "
                                         "selected", "ints", minimum=1, metavar="K")

    def check(self):
        super().check()
        if max(self.selection_components) > self.n_train:
            raise ConfigError("selection_components", f"{self.selection_components} exceed the "
                                                      f"{self.n_train} training points")
        derived = [u for t in self.sequential_tasks for u in (f"{t}/primitives",
                                                              f"{t}/sequential")]
        if self.tasks not in (["derived"], derived):
            raise ConfigError("tasks", "the blending study takes --sequential-tasks, not a task "
                                       "list")
        self.tasks = derived

    def dataset_specs(self):
        return []  # sub-task and sequential sets, prepared by prepare_datasets


CHOICES = (Choice("reg_covar", "reg_covar_grid", SELECTION_METHOD),)


def trial_seeds(cfg, trial):
    """Every seed of a trial: the package's train / validation / test seeds (sequential sets)
    plus the sub-task training sets and the activation tasks (``EXTRA_SEED + 10 train + k``)."""
    s = cfg.seeds(trial)
    extra = EXTRA_SEED + 10 * s["train_seed"]
    return {**s, "sub_train": [extra, extra + 1], "activation": extra + 2,
            "sub_validation": [extra + 3, extra + 4]}


def _load(kind, task_name, n, seed, demos, cache_dir):
    """A cached demonstration set: ``("sub", k)`` single-via sets of sub-task k, ``"seq"``;
    read from ``cache_dir`` (a run's :attr:`~.context.RunContext.cache_dir`; None: the demos
    default folder)."""
    from taskmp_drake.blending import subtask_demos
    from taskmp_drake.sequential import generate_sequential_demos

    task = _task(task_name)
    if kind == "seq":
        return generate_sequential_demos(task, n, seed, cache_dir=cache_dir, **demos)
    return subtask_demos(task, kind[1], n, seed, cache_dir=cache_dir, **demos)


_TASKS = {}


def _task(name):
    from taskmp_drake.tasks import make_task

    if name not in _TASKS:
        _TASKS[name] = make_task(name)
    return _TASKS[name]


def prepare_datasets(cfg, cache_dir=None):
    """Generate (or load) every demonstration set of the study in this process (in
    ``cache_dir``); seconds."""
    start = time.perf_counter()
    demos = cfg.demo_options()
    for t in range(cfg.trials):
        s = trial_seeds(cfg, t)
        for name in cfg.sequential_tasks:
            for k in (0, 1):
                _load(("sub", k), name, cfg.n_train, s["sub_train"][k], demos, cache_dir)
            _load("seq", name, 2 * cfg.n_train, s["train_seed"], demos, cache_dir)
            _load("seq", name, cfg.n_test, s["test_seed"], demos, cache_dir)
    return time.perf_counter() - start


def _cell(cfg, name, trial, K, reg, splits, methods):
    s = trial_seeds(cfg, trial)
    p = {"study": NAME, "task": name, "trial": trial, "n_components": K,
         "model_seed": s["model_seed"], "reg_covar": reg,
         "model_primitives": cfg.model_options(reg[0]),
         "model_sequential": cfg.model_options(reg[1]),
         "demos": cfg.demo_options(), "criterion": cfg.criterion, "n_train": cfg.n_train,
         "n_validation": cfg.n_validation, "n_activation": cfg.n_activation,
         "activation_iterations": cfg.activation_iterations, "methods": list(methods),
         "splits": list(splits), "seeds": {k: v for k, v in s.items()
                                           if k != "test_seed" or "test" in splits}}
    if "test" in splits:
        p["n_test"] = cfg.n_test
    return p


# ---------------------------------------------------------------------------- selection


def selection_cells(cfg, run=None):
    """Per task x prior x selection K x trial: the primitives' and the sequential TaskMP's
    validation error (no test seed reaches these cells)."""
    prepare_datasets(cfg, _cache_of(run))
    return [_cell(cfg, name, t, K, (v, v), ("validation",), ())
            for name in cfg.sequential_tasks for v in candidates(cfg, CHOICES[0])
            for K in cfg.selection_components for t in range(cfg.trials)]


def _fit(options, K, seed, X, W):
    from taskmp_drake.taskmp import TaskMP

    return TaskMP(n_components=K, random_state=seed, **options).fit(X, W)


def _models(p, which, cache_dir):
    """Fitted primitives (2 TaskMPs) and/or the sequential TaskMP of a cell."""
    s, K, demos = p["seeds"], p["n_components"], p["demos"]
    out = {}
    if "primitives" in which:
        subs = [_load(("sub", k), p["task"], p["n_train"], s["sub_train"][k], demos, cache_dir)
                for k in (0, 1)]
        out["primitives"] = [_fit(p["model_primitives"], K, p["model_seed"], d.X, d.W)
                             for d in subs]
        out["basis"] = subs[0].basis
    if "sequential" in which:
        d = _load("seq", p["task"], 2 * p["n_train"], s["train_seed"], demos, cache_dir)
        out["sequential"] = _fit(p["model_sequential"], K, p["model_seed"], d.X, d.W)
        out["basis"] = d.basis
    return out


def selection_cell(p, run=None):
    """Validation rows (method ``selection``) of both units at one prior and K."""
    from taskmp_drake.blending import sequential_task_errors
    from taskmp_drake.evaluation import task_errors

    task = _task(p["task"])
    m = _models(p, ("primitives", "sequential"), _cache_of(run))
    rows = []
    err = 0.0
    for k, (sub, model) in enumerate(zip(task.subtasks, m["primitives"])):
        Xv = sub.sample(p["n_validation"], p["seeds"]["sub_validation"][k])
        err += float(np.mean(np.sum(task_errors(sub, m["basis"], model.predict(Xv), Xv), 1)))
    rows.append({"task": f"{p['task']}/primitives", "method": SELECTION_METHOD,
                 "split": "validation", "mse": err, "reg_covar": p["reg_covar"][0]})
    Xv = task.sample(p["n_validation"], p["seeds"]["validation_seed"])
    e = sequential_task_errors(task, m["basis"], m["sequential"].predict(Xv), Xv)
    rows.append({"task": f"{p['task']}/sequential", "method": SELECTION_METHOD,
                 "split": "validation", "mse": float(np.mean(e.sum(1))),
                 "reg_covar": p["reg_covar"][1]})
    return rows


# ---------------------------------------------------------------------------- cells


def cells(cfg, chosen, run=None):
    prepare_datasets(cfg, _cache_of(run))
    rc = chosen["reg_covar"]
    return [_cell(cfg, name, t, K, (rc[f"{name}/primitives"], rc[f"{name}/sequential"]),
                  ("validation", "test"), METHODS)
            for name in cfg.sequential_tasks for K in cfg.components for t in range(cfg.trials)]


def _rows(method, task, basis, W, X, split, trial, costs=None, extra=None):
    from taskmp_drake.blending import sequential_task_errors
    from taskmp_drake.sequential import trajectory_cost

    e = sequential_task_errors(task, basis, W, X)
    d1 = task.dims[0]
    row = {"method": method, "split": split, "mse": float(np.mean(e.sum(1))),
           "mse_t1": float(np.mean(e[:, :d1].sum(1))), "mse_t2": float(np.mean(e[:, d1:].sum(1))),
           "n_points": int(len(X)), **(extra or {})}
    if costs is not None:
        ratio = trajectory_cost(basis, W, task.n_links) / costs
        row["cost_ratio"] = float(np.median(ratio))
        row["cost_ratio_mean"] = float(np.mean(ratio))
    if split == "test" and trial == 0:
        row["artefacts"] = {"example_weights": W[:3], "errors": e.sum(1)}
    return row


def cell(p, run=None):
    """All four methods of one (task, K, trial) on validation and test."""
    from taskmp_drake.blending import PRODUCT, BlendedTaskMP, SigmoidActivations, \
        learn_activations

    t0 = time.process_time()
    task = _task(p["task"])
    m = _models(p, ("primitives", "sequential"), _cache_of(run))
    basis = m["basis"]
    s = p["seeds"]
    blended = BlendedTaskMP(m["primitives"], task, basis)
    Xa = task.sample(p["n_activation"], s["activation"])
    t1 = time.process_time()
    learned, info = learn_activations(blended, Xa, max_iter=p["activation_iterations"])
    learn_cpu = time.process_time() - t1
    acts = {"cross-fade": SigmoidActivations.cross_fade(task.via_times), "product": PRODUCT,
            "learned": learned}
    test = _load("seq", p["task"], p["n_test"], s["test_seed"], p["demos"], _cache_of(run))
    splits = {"validation": (task.sample(p["n_validation"], s["validation_seed"]), None),
              "test": (test.X, test.costs)}
    rows = []
    for split, (X, costs) in splits.items():
        frame = blended.frame(X)
        for method in BLENDS:
            extra = {"activations": acts[method].to_json()}
            if method == "learned":
                extra.update({"activation_objective": info["objective"],
                              "activation_start_objective": info["start_objective"],
                              "activation_evaluations": info["evaluations"],
                              "activation_cpu_seconds": learn_cpu})
            rows.append(_rows(method, task, basis, frame.weights(acts[method](blended.times)), X,
                              split, p["trial"], costs, extra))
        rows.append(_rows("sequential-taskmp", task, basis, m["sequential"].predict(X), X, split,
                          p["trial"], costs))
    cpu = time.process_time() - t0
    return [{**r, "task": p["task"], "reg_covar_primitives": p["reg_covar"][0],
             "reg_covar_sequential": p["reg_covar"][1], "cell_cpu_seconds": cpu} for r in rows]


# ---------------------------------------------------------------------------- report


def select(rows, name, method, components, trials):
    """The K of ``method`` with the lowest median validation MSE over trials (ties: smaller K);
    None if no K has every trial."""
    best = None
    for K in sorted(components):
        v = [r["mse"] for r in match(rows, {"task": name, "method": method, "n_components": K,
                                            "split": "validation"})]
        if len(v) != trials or not all(np.isfinite(v)):
            continue
        score = float(np.median(v))
        if best is None or score < best["validation_median"]:
            best = {"n_components": K, "validation_median": score}
    return best


STAT_COLUMNS = [("trials", {}, "n"), ("mean [95 % CI]", {}, "mean_ci"), ("median", {}, "median"),
                ("failed (> 10x median)", {}, "failure_rate")]


def _where(name, method, choice):
    return {"task": name, "method": method, "n_components": choice["n_components"]}


def _tables(cfg, name, sel):
    test = {"split": "test"}
    rows = [(f"{m} (K = {c['n_components']})", _where(name, m, c)) for m, c in sel.items()]
    out = [table(f"{name}: test MSE summed over both via times, every method at its "
                 "validation-chosen K, statistics over trials", test, rows, STAT_COLUMNS,
                 row_label="method (K)")]
    for value, what in (("mse_t1", "at t1 (sub-task 1)"), ("mse_t2", "at t2 (sub-task 2)"),
                        ("cost_ratio", "cost ratio: median over test tasks of the predicted "
                                       "motion's int |q''|^2 over the optimal demonstration's")):
        out.append(table(f"{name}: test {'MSE ' if value != 'cost_ratio' else ''}{what}", test,
                         rows, [("mean [95 % CI]", {}, "mean_ci"), ("median", {}, "median")],
                         value=value, row_label="method (K)"))
    return out


def _claims(cfg, name, sel):
    test = {"split": "test"}
    claims = []
    if "learned" in sel:
        a = {**test, **_where(name, "learned", sel["learned"])}
        for other in ("cross-fade", "product", "sequential-taskmp"):
            if other in sel:
                who = "target" if other != "sequential-taskmp" else "ours"
                text = (f"{who}: {name}, learned activations below the {other}" if other !=
                        "sequential-taskmp" else f"ours: {name}, learned activations below a "
                        "TaskMP trained on sequential demonstrations (equal total "
                        "demonstrations)")
                claims.append((text, a, {**test, **_where(name, other, sel[other])}))
    return claims


def _activation_curves(cfg, rows, name, sel, times):
    from taskmp_drake.blending import PRODUCT, SigmoidActivations

    task = _task(name)
    curves = []
    styles = {"cross-fade": ("tab:gray", "--"), "product": ("tab:olive", ":"),
              "learned": ("tab:red", "-")}
    for method in BLENDS:
        if method not in sel:
            continue
        r = match(rows, {**_where(name, method, sel[method]), "split": "test", "trial": 0})
        if not r:
            continue
        spec = r[0]["activations"]
        act = (SigmoidActivations(spec["centres"], spec["widths"]) if spec["kind"] == "sigmoid"
               else PRODUCT)
        alpha = act(times)
        for i in range(2):
            colour, ls = styles[method]
            curves.append({"label": f"{method}: alpha_{i + 1}", "x": times, "mean": alpha[:, i],
                           "std": None, "style": {"color": colour, "linestyle": ls, "marker": "",
                                                  "linewidth": 2.0 if i else 1.0}})
    return task, curves


def report(cfg, run_dir, rows, log, run=None):
    """Tables, claims, figures of alpha(t) and of the blended motion; Rerun / MCAP logs."""
    times = np.linspace(0.0, 1.0, cfg.n_times)
    figures, sections = [], []
    claims = []
    for name in cfg.sequential_tasks:
        sel = {m: c for m in METHODS
               if (c := select(rows, name, m, cfg.components, cfg.trials)) is not None}
        log.log_json(f"/blending/{name}/selected", sel)
        task, curves = _activation_curves(cfg, rows, name, sel, times)
        if curves:
            figures.append(plotting.figure_curves(
                run_dir / f"activations_{name}.png",
                [{"curves": curves, "title": f"{name}: activations (trial 0, chosen K)",
                  "error_bars": False, "xlabel": "t", "ylabel": "alpha(t)"}],
                log_y=False))
            for c in curves:
                log.log_scalars(f"activations/{name}/{c['label'].replace(': ', '/')}",
                                np.arange(times.size), c["mean"], timeline="blend_step",
                                names=[c["label"]])
        figures += _motion_figure(cfg, run_dir, rows, name, sel, log, _cache_of(run))
        claims += _claims(cfg, name, sel)
        text = [f"Sequential task `{name}`: sub-task 1 at t1 = {task.via_times[0]:g}, sub-task 2 at "
                f"t2 = {task.via_times[1]:g}. The blends use two TaskMPs trained on {cfg.n_train} "
                f"single-via demonstrations each; `sequential-taskmp` is one TaskMP on "
                f"{2 * cfg.n_train} sequential demonstrations. K per method chosen on validation "
                "(lowest median over trials): " + ", ".join(
                    f"{m} K = {c['n_components']}" for m, c in sel.items()) + "."]
        sections.append({"title": f"Blending, {name}", "text": text,
                         "tables": _tables(cfg, name, sel)})
    if claims:
        sections.append({"title": "Claims of the blending study", "text": [
            "Paired trials (the same test tasks for every method), MSE summed over both via "
            "times; the thesis has no numbers here (Sec. 7 names the open item)."],
            "tables": [claims_table("Claims of the blending study (paired trials)", claims)]})
    return figures, sections


def _motion_figure(cfg, run_dir, rows, name, sel, log, cache_dir):
    """Joint trajectories of test point 0 (trial 0): optimal demonstration vs each method."""
    r0 = [r for r in rows if r.get("task") == name and r["split"] == "test" and r["trial"] == 0
          and r.get("artefacts") and r["method"] in sel
          and r["n_components"] == sel[r["method"]]["n_components"]]
    if not r0:
        return []
    test = _load("seq", name, r0[0]["n_test"] if "n_test" in r0[0] else cfg.n_test,
                 r0[0]["seeds"]["test_seed"] if "seeds" in r0[0] else cfg.seeds(0)["test_seed"],
                 cfg.demo_options(), cache_dir)
    task, basis = _task(name), test.basis
    times = np.linspace(0.0, 1.0, 101)
    from taskmp_drake.sequential import sequential_profiles

    s = sequential_profiles(times, task.via_times)
    q_opt = s[:, :1] * test.q_v[0] + s[:, 1:] * test.q_v2[0]
    joints = list(range(min(4, task.n_links)))
    panels = []
    log.log_joint_trajectories(f"/blending/{name}/optimal", times, q_opt,
                               extra=[{"x": test.X[0], "method": "optimal"}])
    for r in sorted(r0, key=lambda r: METHODS.index(r["method"])):
        W = np.asarray(r["artefacts"]["example_weights"], dtype=float)[0]
        q = basis.trajectories(times, W, task.n_links)
        log.log_joint_trajectories(f"/blending/{name}/{r['method']}", times, q,
                                   extra=[{"x": test.X[0], "method": r["method"],
                                           "n_components": r["n_components"]}])
        log.log_arm_motion(f"arm/{name}/{r['method']}", times, task.link_points(q_opt),
                           task.link_points(q), target=task.target_points(test.X[0]))
        curves = []
        for j in joints:
            colour = plotting.COLOURS.get(f"joint{j}", f"C{j}")
            curves.append({"label": f"q{j + 1}", "x": times, "mean": q[:, j], "std": None,
                           "style": {"color": colour, "linestyle": "-", "marker": ""}})
            curves.append({"label": f"q{j + 1} optimal", "x": times, "mean": q_opt[:, j],
                           "std": None, "style": {"color": colour, "linestyle": ":", "marker": ""}})
        panels.append({"curves": curves, "title": f"{r['method']} (K = {r['n_components']})",
                       "error_bars": False, "xlabel": "t (via times "
                       f"{task.via_times[0]:g}, {task.via_times[1]:g})", "ylabel": "rad"})
    return [plotting.figure_curves(run_dir / f"motion_{name}.png", panels,
                                   title=f"{name}: test point 0, x = "
                                   f"{np.round(test.X[0], 2).tolist()} (dotted: optimal)",
                                   log_y=False)]
