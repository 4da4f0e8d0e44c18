"""Studies of Sec. 6: configurations, sweep cells, run directories, result tables, logs, summaries.

Three studies reproduce the thesis's Figures 13-18 (``taskmp study NAME``, ``studies/NAME.py``):

* ``single`` -- one TaskMP, train and test error vs number of components, Task1 and Task2
  (Fig. 13, 14), error bars over trials. Besides the thesis's own Gaussian gating (method
  ``gating``) the same fitted model is also evaluated with a KNN gate over best-expert labels
  (``knn``) and the best-expert oracle (``best-expert``), because the gating is the weak link.
* ``combination`` -- Task1, product of two TaskMPs (y_11 and y_ee factors, *split* training) vs
  components per factor, every gate of ``taskmp_drake.gates``, train and test, with a single TaskMP
  of the same number of *trained* components (2 K) and gmr's Gaussian mixture regression as
  baselines (Fig. 15); decision surfaces (Fig. 16); and the "fewer components, less data" check:
  error vs training-set size in two range settings.
* ``expert-learning`` -- the learned product of mixtures (Sec. 5, cholesky and convex M-steps) vs
  its naive initialisation, best-pair and gated (Fig. 17), and its log-likelihood per EM iteration
  (Fig. 18).

Every run writes ``<out>/<study>/<run-id>/``:

``config.json``   the exact configuration (the run id defaults to ``<preset>-<sha256[:8]>`` of it)
``cells.jsonl``   the sweep store: one line per finished cell (resumable; rerun = skip finished)
``results.csv``   one row per task x method x components x trial x split (x range setting and
                  training-set size where they vary), with every cell parameter and seed
``*.png``         figures drawn like the thesis's
``run.rrd``       Rerun recording (``rerun run.rrd``)
``run.mcap``      MCAP file, JSON messages (Foxglove, ``mcap cat --json``)
``summary.md``    measured numbers beside the thesis's

Seeds (all derived from the configuration's ``seed``, default 0, and the trial t):
training set ``seed * 1000 + 2 t + 1``, test set ``seed * 1000 + 2 t + 2``, model
``seed * 1000 + 2 t + 1`` (k-means of the EM restarts). The same (task, range setting, size, seed)
is the same cached demonstration set in every study (``taskmp_drake.demos`` cache, directory
``$TASKMP_CACHE_DIR`` or ``logs/cache``); smaller training sets of the training-size sweep are the
first n points of the largest one. Datasets are generated in the parent process before the sweep,
so workers only read the cache.

Errors: every test cycle (predicted w -> q(t_v) -> forward kinematics -> achieved task) reports the
*task* MSE (``mse``: squared error of the task variable summed over its dimensions, averaged over
points -- the thesis's measure) and the *constraint* MSE (``constraint_mse``: the whole via
constraint summed over its rows, for Task1 including both points' distances from x = x_c).
"""

import copy
import hashlib
import json
import math
import os
import time
import warnings
from pathlib import Path

import numpy as np

STUDIES = ("single", "combination", "expert-learning")

#: Task1 range settings of the "fewer components, less data" check. "wide" is the default
#: square of ``tasks.Task1`` (y_11, y_ee in [-4, 4], uncorrelated, large spread: thesis Fig. 12);
#: "narrow" a box of a quarter of the side around the centre (y_11, y_ee in [-1, 1]).
RANGE_SETTINGS = {
    "wide": None,
    "narrow": {"y_11": (-1.0, 1.0), "y_ee": (-1.0, 1.0)},
}

#: Numbers read off the thesis (Sec. 6) to set beside ours in summary.md.
THESIS = {
    "single": {
        "task1": {"train": 0.36, "test": 0.39, "where": "converged, up to 110 components (Fig. 13)"},
        "task2": {"train": 3.21e-5, "test": 2.78e-4,
                  "where": "test minimum at 50 components; train converges (Fig. 14)"},
    },
    "combination": {
        "knn_and_best_pair_at_9": (0.11, 0.15),
        "single_at_110": 0.39,
        "text": "KNN and best pair about 0.11-0.15 at 9 components per factor; Gaussian gating "
                "significantly higher; train and test close, no over-fitting (Fig. 15). Best-pair "
                "surface with 7 pairs used vs tile-like Gaussian gating surface at 5 components "
                "(Fig. 16).",
    },
    "expert-learning": {
        "text": "Learned experts slightly below the naive product for best-pair evaluation except "
                "the last point; gated error high and not improved (Fig. 17, 100 training points, "
                "PCA to 10 weights). Log-likelihood converges after about 5 EM iterations at 3 "
                "components per set (Fig. 18).",
    },
}

#: Cell parameters that are not part of a row's identity when comparing tables (timings).
TIMING_COLUMNS = ("fit_seconds", "eval_seconds")

#: TaskMP options of every model (single TaskMPs, product factors, the initial TaskMPs of expert
#: learning; gmr uses ``reg_covar`` on its joint mixture). ``standardize=True`` with
#: ``reg_covar = 3e-2`` (relative to the data's scale): the one setting, of absolute 0.03 / 0.1 and
#: relative 1e-3 / 1e-2 / 3e-2 / 0.1, that was never far off on Task2, Task1 single TaskMPs and Task1
#: products (500 train / 100 test, 4-6 seeds; test MSE with own gating, K = 20 / 50): Task1 single
#: 7.4e-4 / 1.3e-3 (relative 1e-2: 0.205 / 0.076, its gating failing on 13 of 18 fits; absolute
#: 0.03: 0.025 / 0.135); Task2 2.0e-4 / 1.1e-4 (relative 1e-2: 2.4e-4 / 1.5e-4); Task1 5 x 5 product
#: with the re-learned Gaussian gate 0.039 (relative 1e-2: 0.19; absolute 0.03: 0.32), though at
#: 9 x 9 relative 1e-2 was 2.5x better (0.0100 vs 0.025). A tiny prior fails here: min-norm demonstrations are
#: deterministic and their weights rank-deficient (W = q_v (x) s-weights), so the w-term of the
#: joint likelihood swamps the x-term, the responsibilities split by w instead of x and the
#: Gaussian gating cannot pick the expert. Measured with absolute priors (no standardisation;
#: seed 1, test MSE with the model's own gating), reg_covar = 1e-6 / 1e-4 / 1e-2 / 3e-2 / 0.1 / 1:
#: Task2 (old wide box) K = 10, 100 train / 40 test: 5.43 / 3.80 / 0.95 / -- / 0.040 / 0.30;
#: Task1 K = 10, 100 / 40: 6.17 / 5.73 / 0.009 / 0.012 / 0.012 / 0.95.
_MODEL_DEFAULTS = {"ridge": 1e-6, "reg_covar": 3e-2, "standardize": True, "tol": 1e-5,
                   "max_iter": 200, "n_init": 1}

#: The KNN gate over best-expert / best-pair labels (5 neighbours, distance weights).
KNN_OPTIONS = {"n_neighbors": 5, "weights": "distance"}

# ------------------------------------------------------------------------------ presets

PRESETS = {
    "single": {
        "full": {
            "tasks": ["task1", "task2"],
            # thesis Fig. 13/14: up to 110 components (magnified from 15 and 10)
            "components": [1, 2, 3, 5, 7, 10, 15, 20, 30, 40, 50, 70, 90, 110],
            "methods": ["gating", "knn", "best-expert"],
            "n_train": 500, "n_test": 100, "trials": 5,
        },
        "quick": {
            "tasks": ["task1", "task2"],
            "components": [1, 3, 6, 10],
            "methods": ["gating", "knn", "best-expert"],
            "n_train": 100, "n_test": 40, "trials": 1,
        },
    },
    "combination": {
        "full": {
            "tasks": ["task1"],
            "components": [2, 3, 4, 5, 6, 7, 8, 9],  # per factor (thesis Fig. 15)
            "gates": ["product-of-gatings", "gaussian", "knn", "discriminative", "best-pair"],
            "baselines": ["single", "gmr"],
            "surface_components": 5,  # thesis Fig. 16
            "surface_grid": 61,
            "sizes": [50, 100, 200, 300, 500],
            "size_components": 5,
            "range_settings": ["wide", "narrow"],
            "n_train": 500, "n_test": 100, "trials": 5,
        },
        "quick": {
            "tasks": ["task1"],
            "components": [2, 4],
            "gates": ["product-of-gatings", "gaussian", "knn", "discriminative", "best-pair"],
            "baselines": ["single", "gmr"],
            "surface_components": 4,
            "surface_grid": 41,
            "sizes": [50, 100],
            "size_components": 3,
            "range_settings": ["wide", "narrow"],
            "n_train": 100, "n_test": 40, "trials": 1,
        },
    },
    "expert-learning": {
        "full": {
            "tasks": ["task1"],
            "components": [2, 3, 4, 5],  # per expert set (thesis Fig. 17)
            # cholesky only by default: on Task1 demonstrations the convex M-step's Clarabel solve
            # ends in InsufficientProgress and falls back to SCS, measured 5.8 s (K = 2) to 262 s
            # (K = 5) per EM iteration at PCA 10 and 500 points (benchmarks/run_expert_learning.py);
            # add it with --solvers convex cholesky
            "solvers": ["cholesky"],
            "gates": ["best-pair", "gaussian"],
            "loglik_components": 3,  # thesis Fig. 18
            "em_iter": 10,
            # weights projected on their first 10 principal directions, as the thesis did: the
            # convex M-step's SDP grows steeply with the dimension (measured here, K = 2, 40
            # points, one M-step: 0.27 s at 5, 1.7 s at 10, about 280 s at the lossless rank 20)
            "pca": 10,
            # the thesis's five optimiser iterations per M-step for the cholesky form
            "mstep_options": {"cholesky": {"max_iter": 5}},
            "n_train": 500, "n_test": 100, "trials": 5,
        },
        "quick": {
            "tasks": ["task1"],
            "components": [2, 3],
            # cholesky only: at 100 points the convex M-step's Clarabel solve often ends in
            # InsufficientProgress and falls back to SCS (up to 200000 iterations): measured
            # about 440 s per cell of 3 EM iterations, K = 2, PCA 5 (vs 0.7 s for cholesky)
            "solvers": ["cholesky"],
            "gates": ["best-pair", "gaussian"],
            "loglik_components": 3,
            "em_iter": 3,
            "pca": 5,
            "mstep_options": {"cholesky": {"max_iter": 5}},
            "n_train": 100, "n_test": 40, "trials": 1,
        },
    },
}

#: Demonstration options shared by every study (the demos cache key includes them).
DEMO_DEFAULTS = {"n_basis": 10, "n_times": 100}


# ------------------------------------------------------------------------------ config


def _check_name(study):
    if study not in STUDIES:
        raise ValueError(f"unknown study {study!r}; expected one of {', '.join(STUDIES)} (or 'all')")
    return study


def _int_list(name, values, minimum=1):
    if isinstance(values, (int, np.integer)) and not isinstance(values, bool):
        values = [values]
    try:
        out = [v for v in values]
    except TypeError:
        raise TypeError(f"{name} must be a list of integers, got {values!r}") from None
    if not out:
        raise ValueError(f"{name} must not be empty")
    for v in out:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise TypeError(f"{name} must hold integers, got {v!r}")
        if v < minimum:
            raise ValueError(f"{name} must hold integers >= {minimum}, got {v}")
    if len(set(out)) != len(out):
        raise ValueError(f"{name} has duplicates: {out}")
    return sorted(int(v) for v in out)


def make_config(study, quick=False, trials=None, n_train=None, n_test=None, components=None,
                seed=0, cache_dir=None, **overrides):
    """Validated configuration of a study (a JSON-able dict), from its preset plus overrides.

    Parameters
    ----------
    study : {"single", "combination", "expert-learning"}
    quick : bool
        Start from the ``quick`` preset (few components, 1 trial, fewer points) instead of the
        thesis's defaults (500 train / 100 test points, 5 trials, the thesis's component ranges).
    trials, n_train, n_test : int, optional
    components : list of int, optional
        Numbers of components (per factor / per expert set for the product studies).
    seed : int
        Base seed (see the module docstring).
    cache_dir : str or Path, optional
        Demonstration cache folder (default ``$TASKMP_CACHE_DIR`` or ``logs/cache``).
    **overrides
        Any other preset key (``tasks``, ``methods``, ``gates``, ``sizes``, ``range_settings``,
        ``model`` (TaskMP options), ``demos`` (demonstration options), ...).

    Returns
    -------
    config : dict

    Raises
    ------
    ValueError, TypeError
        Unknown study or key, a component count above the training points, bad numbers --
        before any work starts.
    """
    _check_name(study)
    if not isinstance(quick, bool):
        raise TypeError(f"quick must be a bool, got {quick!r}")
    cfg = copy.deepcopy(PRESETS[study]["quick" if quick else "full"])
    cfg["model"] = dict(_MODEL_DEFAULTS)
    cfg["demos"] = dict(DEMO_DEFAULTS)
    cfg["criterion"] = "constraint"
    for key, value in overrides.items():
        if key not in cfg:
            raise ValueError(f"unknown option {key!r} for study {study!r}; known: {sorted(cfg)}")
        if key in ("model", "demos"):
            if not isinstance(value, dict):
                raise TypeError(f"{key} must be a dict, got {value!r}")
            unknown = set(value) - set(cfg[key]) if key == "model" else set()
            if unknown:
                raise ValueError(f"unknown {key} option(s) {sorted(unknown)}; known: {sorted(cfg[key])}")
            cfg[key].update(value)
        elif value is not None:
            cfg[key] = value
    if trials is not None:
        cfg["trials"] = trials
    if n_train is not None:
        cfg["n_train"] = n_train
        if "sizes" in cfg and "sizes" not in overrides and isinstance(n_train, int):
            # training-size sweep: the preset sizes below n_train, then n_train itself
            cfg["sizes"] = sorted({s for s in cfg["sizes"] if s < n_train} | {n_train})
    if n_test is not None:
        cfg["n_test"] = n_test
    if components is not None:
        cfg["components"] = components
    cfg["study"] = study
    cfg["preset"] = "quick" if quick else "full"
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    cfg["seed"] = int(seed)
    cfg["cache_dir"] = None if cache_dir is None else str(Path(cache_dir).resolve())
    return validate_config(cfg)


def validate_config(cfg):
    """Check a configuration (as from :func:`make_config`); return it normalised."""
    from taskmp_drake.tasks import TASKS

    study = _check_name(cfg.get("study"))
    for key in ("trials", "n_train", "n_test"):
        v = cfg[key]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{key} must be a positive integer, got {v!r}")
        cfg[key] = int(v)
    if cfg["n_train"] < 2:
        raise ValueError(f"n_train must be >= 2, got {cfg['n_train']}")
    cfg["components"] = _int_list("components", cfg["components"])
    tasks = cfg["tasks"]
    if isinstance(tasks, str):
        tasks = [tasks]
    for t in tasks:
        if t not in ("task1", "task2"):
            raise ValueError(f"unknown task {t!r}; the studies use 'task1' and 'task2' "
                             f"(sub-tasks {sorted(set(TASKS) - {'task1', 'task2'})} are factors)")
    if study != "single" and tasks != ["task1"]:
        raise ValueError(f"the {study} study runs on Task1 only (two factors y_11, y_ee), got {tasks}")
    cfg["tasks"] = list(tasks)
    if cfg.get("criterion", "constraint") not in ("constraint", "task"):
        raise ValueError(f"criterion must be 'constraint' (whole via constraint) or 'task' (the "
                         f"task variable only, as the thesis), got {cfg.get('criterion')!r}")
    cfg["criterion"] = cfg.get("criterion", "constraint")
    n = cfg["n_train"]
    if study == "single":
        bad = [k for k in cfg["components"] if k > n]
        if bad:
            raise ValueError(f"components {bad} exceed the {n} training points (a TaskMP needs "
                             "K <= n_train)")
        known = ("gating", "knn", "best-expert")
        for m in cfg["methods"]:
            if m not in known:
                raise ValueError(f"unknown single-study method {m!r}; expected some of {known}")
    elif study == "combination":
        known = ("product-of-gatings", "gaussian", "knn", "discriminative", "best-pair")
        for g in cfg["gates"]:
            if g not in known:
                raise ValueError(f"unknown gate {g!r}; expected some of {known}")
        for b in cfg["baselines"]:
            if b not in ("single", "gmr"):
                raise ValueError(f"unknown baseline {b!r}; expected 'single' and/or 'gmr'")
        # the single baseline has 2K components (equal trained components)
        need = 2 * max(cfg["components"]) if cfg["baselines"] else max(cfg["components"])
        if need > n:
            raise ValueError(f"components up to {max(cfg['components'])} per factor need "
                             f"{need} <= n_train = {n} training points (the single baseline has 2 K)")
        cfg["sizes"] = _int_list("sizes", cfg["sizes"], minimum=2)
        if max(cfg["sizes"]) > n:
            raise ValueError(f"training-set sizes {cfg['sizes']} exceed n_train = {n} (smaller "
                             "sets are prefixes of the n_train set)")
        k = cfg["size_components"]
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"size_components must be a positive integer, got {k!r}")
        if 2 * k > min(cfg["sizes"]):
            raise ValueError(f"size_components = {k} needs 2 K = {2 * k} <= the smallest training-"
                             f"set size {min(cfg['sizes'])}")
        for r in cfg["range_settings"]:
            if r not in RANGE_SETTINGS:
                raise ValueError(f"unknown range setting {r!r}; expected some of {sorted(RANGE_SETTINGS)}")
        for key in ("surface_components", "surface_grid"):
            v = cfg[key]
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < (1 if key[8] == "c" else 2):
                raise ValueError(f"{key} must be a positive integer, got {v!r}")
    elif study == "expert-learning":
        for s in cfg["solvers"]:
            if s not in ("convex", "cholesky"):
                raise ValueError(f"unknown M-step solver {s!r}; expected 'convex' and/or 'cholesky'")
        for g in cfg["gates"]:
            if g not in ("best-pair", "gaussian"):
                raise ValueError(f"unknown expert-learning gate {g!r}; expected 'best-pair', 'gaussian'")
        if max(cfg["components"]) ** 2 > n:
            raise ValueError(f"{max(cfg['components'])}^2 pairs exceed the {n} training points")
        v = cfg["em_iter"]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"em_iter must be a positive integer, got {v!r}")
        v = cfg["pca"]
        if not (v is None or v == "rank" or (isinstance(v, int) and not isinstance(v, bool) and v >= 1)):
            raise ValueError(f"pca must be None (full weights), 'rank' or a positive integer, got {v!r}")
    return json.loads(json.dumps(cfg))  # plain JSON (tuples -> lists)


def config_hash(cfg):
    """sha256 of the configuration's canonical JSON (without the cache folder)."""
    ident = {k: v for k, v in cfg.items() if k != "cache_dir"}
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()


def default_run_id(cfg):
    """``<preset>-<sha256[:8]>``: the same command maps to the same run folder (resume)."""
    return f"{cfg['preset']}-{config_hash(cfg)[:8]}"


def seeds(cfg, trial):
    """Seeds of a trial: ``{"train_seed", "test_seed", "model_seed"}`` (module docstring)."""
    base = cfg["seed"] * 1000 + 2 * trial
    return {"train_seed": base + 1, "test_seed": base + 2, "model_seed": base + 1}


# ------------------------------------------------------------------------------ datasets


def _task(name, range_setting="wide"):
    from taskmp_drake.tasks import make_task

    ranges = RANGE_SETTINGS[range_setting]
    return make_task(name) if ranges is None else make_task(name, ranges=dict(ranges))


def load_demos(task, n, seed, range_setting="wide", demos=None, cache_dir=None, progress=False,
               n_jobs=1):
    """The cached demonstration set of (task, range setting, n, seed); generated if missing.

    Returns
    -------
    DemoSet
        ``X`` (n, dim), ``W`` (n, dw), ``basis``, ``task``.
    """
    from taskmp_drake.demos import generate_demos

    opts = dict(DEMO_DEFAULTS if demos is None else demos)
    return generate_demos(_task(task, range_setting), n, seed, cache_dir=cache_dir,
                          progress=progress, n_jobs=n_jobs, **opts)


def dataset_specs(cfg):
    """Every (task, range setting, n, seed) the study reads, de-duplicated, in a fixed order."""
    specs = []
    settings = ["wide"]
    if cfg["study"] == "combination":
        settings = sorted(set(["wide"] + list(cfg["range_settings"])), key=list(RANGE_SETTINGS).index)
    for t in range(cfg["trials"]):
        s = seeds(cfg, t)
        for task in cfg["tasks"]:
            for rs in settings:
                specs.append((task, rs, cfg["n_train"], s["train_seed"]))
                specs.append((task, rs, cfg["n_test"], s["test_seed"]))
    return list(dict.fromkeys(specs))


def prepare_datasets(cfg, progress=True, n_jobs=None):
    """Generate (or load) every dataset of the study in this process, before the sweep.

    Returns
    -------
    seconds : float
        Wall time spent (mostly demonstration solves on an empty cache).
    """
    from tqdm.auto import tqdm

    start = time.perf_counter()
    n_jobs = (os.cpu_count() or 1) if n_jobs in (None, -1) else n_jobs
    specs = dataset_specs(cfg)
    for task, rs, n, seed in tqdm(specs, desc="datasets", unit="set", disable=not progress,
                                  dynamic_ncols=True):
        load_demos(task, n, seed, rs, cfg["demos"], cfg["cache_dir"], progress=False,
                   n_jobs=n_jobs)
    return time.perf_counter() - start


def _train_test(p):
    """(train DemoSet, X_train, W_train, test DemoSet) of a cell; train cut to ``n_used``."""
    rs = p.get("range_setting", "wide")
    train = load_demos(p["task"], p["n_train"], p["train_seed"], rs, p["demos"], p["cache_dir"])
    test = load_demos(p["task"], p["n_test"], p["test_seed"], rs, p["demos"], p["cache_dir"])
    n_used = p.get("n_used", p["n_train"])
    return train, train.X[:n_used], train.W[:n_used], test


# ------------------------------------------------------------------------------ evaluation


def _error_row(te, ce):
    row = {"mse": float(np.mean(np.sum(te, axis=1))),
           "constraint_mse": float(np.mean(np.sum(ce, axis=1))),
           "n_points": int(te.shape[0])}
    for d in range(te.shape[1]):
        row[f"mse_dim{d}"] = float(np.mean(te[:, d]))
    return row


def _rows_for(method, task, basis, preds, data, trial, extras=None, n_examples=3):
    """Rows (train and test) of one method from predicted weights per split.

    ``preds`` maps split -> predicted W; ``data`` split -> X. Trial 0's test row carries
    ``artefacts`` (per-point errors, achieved task, example weights) for the run logs.
    """
    from taskmp_drake.evaluation import evaluate

    rows = []
    for split in ("train", "test"):
        t0 = time.perf_counter()
        ach, te, ce = evaluate(task, basis, preds[split], data[split])
        row = {"method": method, "split": split, **_error_row(te, ce)}
        row["eval_seconds"] = time.perf_counter() - t0
        if extras:
            row.update(extras)
        if split == "test" and trial == 0:
            row["artefacts"] = {
                "errors": np.sum(te, axis=1), "achieved": ach,
                "example_weights": preds[split][:n_examples],
            }
        rows.append(row)
    return rows


# ------------------------------------------------------------------------------ cells


def _knn(X):
    """KNN gate options, with no more neighbours than training points."""
    return {**KNN_OPTIONS, "n_neighbors": min(KNN_OPTIONS["n_neighbors"], len(X))}


def _taskmp(p, n_components, seed):
    from taskmp_drake.taskmp import TaskMP

    return TaskMP(n_components=n_components, random_state=seed, **p["model"])


def _fit_info(model, seconds):
    return {"fit_seconds": seconds, "n_iter": int(getattr(model, "n_iter_", -1)),
            "converged": bool(getattr(model, "converged_", False)),
            "n_components_fitted": int(getattr(model, "n_components_", -1))}


def cell_single(p):
    """One cell of the ``single`` study: a TaskMP with K components, evaluated by each method.

    Parameters
    ----------
    p : dict
        Cell parameters (see :func:`make_cells`).

    Returns
    -------
    rows : list of dict
        One per method x split.
    """
    from taskmp_drake import gates as G

    train, Xtr, Wtr, test = _train_test(p)
    task, basis = train.task, train.basis
    t0 = time.perf_counter()
    model = _taskmp(p, p["n_components"], p["model_seed"]).fit(Xtr, Wtr)
    info = _fit_info(model, time.perf_counter() - t0)
    data = {"train": Xtr, "test": test.X}
    rows = []
    errors_train = None
    for method in p["methods"]:
        if method == "gating":
            preds = {s: model.predict(X) for s, X in data.items()}
        else:
            if errors_train is None:
                errors_train = G.pair_errors(model, Xtr, task, basis, criterion=p["criterion"])
            if method == "knn":
                gate = G.KNNGate(**_knn(Xtr)).fit(model, Xtr, errors=errors_train)
            else:  # best-expert oracle
                gate = G.OracleGate(task, basis, criterion=p["criterion"]).fit(model)
            src = G.as_expert_source(model)
            preds = {s: src.pair_means(X, np.asarray(gate.choose(X))) for s, X in data.items()}
        rows += _rows_for(method, task, basis, preds, data, p["trial"], extras=info)
    hist = np.asarray(getattr(model, "log_likelihood_history_", []), dtype=float)
    rows[0].setdefault("artefacts", {})["loglik"] = hist
    return rows


def _gmr_predict(Xtr, Wtr, Xs, n_components, seed, reg_covar):
    """gmr's Gaussian mixture regression: a GMM on [x, w], conditioned on x (its mean).

    The joint mixture is fitted with scikit-learn's ``GaussianMixture`` (``reg_covar`` keeps the
    rank-deficient weight covariances positive definite; gmr's own ``from_samples`` has no
    regulariser), then handed to ``gmr.GMM`` whose ``predict`` conditions on x.
    """
    from gmr import GMM
    from sklearn.mixture import GaussianMixture

    Z = np.hstack([Xtr, Wtr])
    gm = GaussianMixture(n_components=n_components, covariance_type="full", reg_covar=reg_covar,
                         random_state=seed, max_iter=200).fit(Z)
    model = GMM(n_components=n_components, priors=gm.weights_, means=gm.means_,
                covariances=gm.covariances_, random_state=seed)
    idx = np.arange(Xtr.shape[1])
    return {k: model.predict(idx, X) for k, X in Xs.items()}


def _product_gate(name, product, task, basis, Xtr, Wtr, errors_train, seed, criterion):
    from taskmp_drake import gates as G

    if name == "product-of-gatings":
        return G.ProductOfGatingsGate().fit(product)
    if name == "gaussian":
        return G.GaussianGate(random_state=seed).fit(product, Xtr, Wtr)
    if name == "knn":
        return G.KNNGate(**_knn(Xtr)).fit(product, Xtr, errors=errors_train)
    if name == "discriminative":
        return G.DiscriminativeGate(random_state=seed).fit(product, Xtr, errors=errors_train)
    if name == "best-pair":
        return G.OracleGate(task, basis, criterion=criterion).fit(product)
    raise ValueError(f"unknown gate {name!r}")


def _surface_grid(task, n):
    lo = np.array([task.ranges[v][0] for v in task.variable_names])
    hi = np.array([task.ranges[v][1] for v in task.variable_names])
    return np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n)


def cell_combination(p):
    """One cell of the ``combination`` study.

    ``p["model"]`` selects the model: ``"product"`` (two split-trained TaskMPs with K components
    each, evaluated with every gate of ``p["gates"]``), ``"single"`` (one TaskMP with
    ``2 K`` components, its own gating; methods ``single`` and, for reference, ``single/knn``
    and ``single/best-expert``) or ``"gmr"`` (gmr with 2 K components). ``p["part"]`` is
    ``"components"`` (Fig. 15) or ``"sizes"`` (training-set size sweep).
    """
    from taskmp_drake import gates as G
    from taskmp_drake.product import ProductTaskMP

    train, Xtr, Wtr, test = _train_test(p)
    task, basis = train.task, train.basis
    data = {"train": Xtr, "test": test.X}
    K = p["n_components"]
    trained = 2 * K
    rows = []
    extras = {"trained_components": trained}
    if p["model_kind"] == "product":
        t0 = time.perf_counter()
        product = ProductTaskMP.fit_split(Xtr, Wtr, n_components=[K, K], random_state=p["model_seed"],
                                          **p["model"])
        extras.update(fit_seconds=time.perf_counter() - t0, n_pairs=product.n_experts)
        errors_train = None
        if any(g in ("knn", "discriminative") for g in p["gates"]):
            errors_train = G.pair_errors(product, Xtr, task, basis, criterion=p["criterion"])
        surfaces = {}
        for name in p["gates"]:
            gate = _product_gate(name, product, task, basis, Xtr, Wtr, errors_train, p["model_seed"],
                                 p["criterion"])
            preds = {s: product.pair_means(X, np.asarray(gate.choose(X))) for s, X in data.items()}
            rows += _rows_for(f"product/{name}", task, basis, preds, data, p["trial"], extras)
            if p.get("surface"):
                gx, gy = _surface_grid(task, p["surface_grid"])
                img = G.decision_surface(gate, gx, gy)  # row 0 = lowest y_ee
                surfaces[name] = np.flipud(img)  # row 0 = top
        if surfaces:
            rows[-1].setdefault("artefacts", {})["surfaces"] = surfaces
    elif p["model_kind"] == "single":
        t0 = time.perf_counter()
        model = _taskmp(p, trained, p["model_seed"]).fit(Xtr, Wtr)
        extras.update(_fit_info(model, time.perf_counter() - t0))
        rows += _rows_for("single", task, basis, {s: model.predict(X) for s, X in data.items()},
                          data, p["trial"], extras)
        if p["part"] == "components":
            errors_train = G.pair_errors(model, Xtr, task, basis, criterion=p["criterion"])
            src = G.as_expert_source(model)
            oracle = G.OracleGate(task, basis, criterion=p["criterion"]).fit(model)
            knn = G.KNNGate(**_knn(Xtr)).fit(model, Xtr, errors=errors_train)
            for name, gate in (("single/knn", knn), ("single/best-expert", oracle)):
                preds = {s: src.pair_means(X, np.asarray(gate.choose(X))) for s, X in data.items()}
                rows += _rows_for(name, task, basis, preds, data, p["trial"], extras)
    elif p["model_kind"] == "gmr":
        t0 = time.perf_counter()
        preds = _gmr_predict(Xtr, Wtr, data, trained, p["model_seed"], p["model"]["reg_covar"])
        extras["fit_seconds"] = time.perf_counter() - t0
        rows += _rows_for("gmr", task, basis, preds, data, p["trial"], extras)
    else:
        raise ValueError(f"unknown model kind {p['model_kind']!r}")
    return rows


def cell_expert_learning(p):
    """One cell of the ``expert-learning`` study.

    ``p["model_kind"]``: ``"naive"`` -- the initialisation: two TaskMPs fitted in split mode with a
    re-learned Gaussian gating over their pairs (``ProductOfMixtures`` with ``max_iter = 0``); or a
    solver name (``"convex"``, ``"cholesky"``) -- the learned product of mixtures started from that
    same initialisation (same seed) with ``p["em_iter"]`` EM iterations. The weights are projected
    as ``p["pca"]`` says (an int: that many principal directions, as the thesis's 10; ``"rank"``:
    the numerical rank, lossless; None: full). Methods ``<model>/<gate>``: ``best-pair`` (the oracle) and
    ``gaussian`` (the model's own Gaussian gating over the pairs).
    """
    from sklearn.exceptions import ConvergenceWarning

    from taskmp_drake import gates as G
    from taskmp_drake.expert_learning import ProductOfMixtures

    train, Xtr, Wtr, test = _train_test(p)
    task, basis = train.task, train.basis
    data = {"train": Xtr, "test": test.X}
    K = p["n_components"]
    kind = p["model_kind"]
    opts = p["model"]
    t0 = time.perf_counter()
    pom = ProductOfMixtures(
        n_components=(K, K), solver="convex" if kind == "naive" else kind,
        max_iter=0 if kind == "naive" else p["em_iter"], reg_covar=opts["reg_covar"], pca=p["pca"],
        wishart_scale=opts["reg_covar"],  # the gate prior's own name; this value keeps the old setting
        init_kwargs={k: opts[k] for k in ("ridge", "standardize", "tol", "max_iter", "n_init")
                     if k in opts},
        mstep_options=dict(p.get("mstep_options") or {}).get(kind), random_state=p["model_seed"])
    with warnings.catch_warnings():  # a fixed EM budget is the study's choice; see "converged"
        warnings.simplefilter("ignore", ConvergenceWarning)
        pom.fit(Xtr, Wtr)
    hist = np.asarray(pom.log_likelihood_history_, dtype=float)
    extras = {"fit_seconds": time.perf_counter() - t0, "n_iter": int(pom.n_iter_),
              "converged": bool(pom.converged_), "n_dims": int(pom.n_dims_),
              "pca_reconstruction_error": float(pom.pca_reconstruction_error_),
              "loglik_final": float(hist[-1])}
    try:
        share = pom.beta_dependence()["info_share"]
        extras.update(set1_share_y11=float(share[0][0]), set2_share_y11=float(share[1][0]))
    except Exception:  # analysis only; never fail a cell for it
        pass
    rows = []
    for name in p["gates"]:
        if name == "best-pair":
            gate = G.OracleGate(task, basis, criterion=p["criterion"]).fit(pom)
        else:
            gate = G.ProductOfGatingsGate().fit(pom)  # the model's own gating over its pairs
        preds = {s: pom.pair_means(X, np.asarray(gate.choose(X))) for s, X in data.items()}
        rows += _rows_for(f"{kind}/{name}", task, basis, preds, data, p["trial"], extras)
    rows[0].setdefault("artefacts", {})["loglik"] = hist
    return rows


CELL_FUNCTIONS = {"single": cell_single, "combination": cell_combination,
                  "expert-learning": cell_expert_learning}


def _common(cfg, task, trial, n_components):
    return {"study": cfg["study"], "task": task, "trial": trial, "n_components": n_components,
            "n_train": cfg["n_train"], "n_test": cfg["n_test"], **seeds(cfg, trial),
            "model": cfg["model"], "demos": cfg["demos"], "cache_dir": cfg["cache_dir"],
            "criterion": cfg["criterion"],
            "config_hash": config_hash(cfg)[:12]}


def nearest_component(cfg, key):
    """The component count of ``cfg[key]`` if swept, else the largest swept one below it (else
    the smallest swept one): where the decision surfaces / likelihood curves are drawn."""
    want, ks = cfg[key], cfg["components"]
    below = [k for k in ks if k <= want]
    return max(below) if below else min(ks)


def make_cells(cfg):
    """The sweep grid of a study: list of parameter dicts (cells).

    ``single``: task x K x trial. ``combination``: (K x model in product/single/gmr x trial) on the
    wide setting, plus (range setting x size x model in product/single x trial) at
    ``size_components``. ``expert-learning``: K x model in naive/solvers x trial.
    """
    study = cfg["study"]
    cells = []
    if study == "single":
        for task in cfg["tasks"]:
            for K in cfg["components"]:
                for t in range(cfg["trials"]):
                    cells.append({**_common(cfg, task, t, K), "methods": cfg["methods"]})
    elif study == "combination":
        kinds = ["product"] + list(cfg["baselines"])
        for K in cfg["components"]:
            for kind in kinds:
                for t in range(cfg["trials"]):
                    c = {**_common(cfg, "task1", t, K), "part": "components", "model_kind": kind,
                         "range_setting": "wide", "n_used": cfg["n_train"]}
                    if kind == "product":
                        c["gates"] = cfg["gates"]
                        c["surface"] = bool(t == 0 and K == nearest_component(cfg, "surface_components"))
                        c["surface_grid"] = cfg["surface_grid"]
                    cells.append(c)
        for rs in cfg["range_settings"]:
            for n in cfg["sizes"]:
                for kind in ["product", "single"]:
                    for t in range(cfg["trials"]):
                        c = {**_common(cfg, "task1", t, cfg["size_components"]), "part": "sizes",
                             "model_kind": kind, "range_setting": rs, "n_used": n}
                        if kind == "product":
                            c["gates"] = [g for g in cfg["gates"] if g != "product-of-gatings"]
                            c["surface"] = False
                        cells.append(c)
    else:
        for K in cfg["components"]:
            for kind in ["naive"] + list(cfg["solvers"]):
                for t in range(cfg["trials"]):
                    cells.append({**_common(cfg, "task1", t, K), "model_kind": kind,
                                  "gates": cfg["gates"], "em_iter": cfg["em_iter"],
                                  "mstep_options": cfg["mstep_options"], "pca": cfg["pca"]})
    return cells


# ------------------------------------------------------------------------------ checks


def check_output_dir(out):
    """Create ``out`` if needed and check it is a writable folder (ValueError otherwise)."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot create the output folder {str(out)!r}: {exc}") from None
    if not out.is_dir():
        raise ValueError(f"output path {str(out)!r} is not a folder")
    probe = out / f".write-test-{os.getpid()}"
    try:
        probe.write_text("ok")
        probe.unlink()
    except OSError as exc:
        raise ValueError(f"output folder {str(out)!r} is not writable: {exc}") from None
    return out


def check_scheduler(scheduler, connect_timeout=5.0):
    """Contact a Dask scheduler address once (before any work); raise if unreachable.

    ``None`` and ``"local"`` need no check. Raises
    :class:`taskmp_drake.sweep.SchedulerUnreachableError` or ``ValueError`` (bad address).
    """
    if scheduler is None or scheduler == "local":
        return
    from taskmp_drake.sweep import _connect

    if not isinstance(scheduler, str) or "://" not in scheduler:
        raise ValueError(f"scheduler address must look like 'tcp://host:8786' (or be 'local'), "
                         f"got {scheduler!r}")
    _client, cleanup = _connect(scheduler, 1, connect_timeout)
    for close in cleanup:
        close()


def prepare_run_dir(cfg, out="logs", run_id=None):
    """``<out>/<study>/<run-id>/`` with ``config.json``; refuses a folder of another configuration.

    Returns
    -------
    run_dir : Path
    """
    out = check_output_dir(out)
    if run_id is None:
        run_id = default_run_id(cfg)
    if not isinstance(run_id, str) or not run_id or "/" in run_id or run_id in (".", ".."):
        raise ValueError(f"run id must be a non-empty folder name without '/', got {run_id!r}")
    run_dir = check_output_dir(out / cfg["study"] / run_id)
    path = run_dir / "config.json"
    ident = {k: v for k, v in cfg.items() if k != "cache_dir"}
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            old = None
        old_ident = None if not isinstance(old, dict) else {k: v for k, v in old.items() if k != "cache_dir"}
        if old_ident != ident:
            raise ValueError(f"{str(run_dir)!r} holds a run of a different configuration; pass "
                             "another --run-id (or remove the folder) to start a new run")
    path.write_text(json.dumps(cfg, indent=2, sort_keys=True) + "\n")
    return run_dir


# ------------------------------------------------------------------------------ tables


def strip_artefacts(rows):
    """Rows without their ``artefacts`` (and the nested option dicts flattened to JSON text)."""
    out = []
    for r in rows:
        r = {k: v for k, v in r.items() if k != "artefacts"}
        out.append(r)
    return out


def aggregate(rows, by, value="mse"):
    """Mean, std (over trials, ddof 0) and count of ``value`` per group.

    Parameters
    ----------
    rows : list of dict
    by : tuple of str
        Grouping columns.
    value : str

    Returns
    -------
    groups : dict
        ``{tuple of by-values: {"mean", "std", "median", "n"}}`` in first-seen order.
    """
    groups = {}
    for r in rows:
        v = r.get(value)
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            continue
        groups.setdefault(tuple(r.get(b) for b in by), []).append(float(v))
    return {k: {"mean": float(np.mean(v)), "std": float(np.std(v)), "median": float(np.median(v)),
                "n": len(v)} for k, v in groups.items()}


def curve(rows, x, label, value="mse", style=None, **match):
    """One plotting curve (``plotting`` format): mean/std of ``value`` over trials vs column ``x``."""
    sel = [r for r in rows if all(r.get(k) == v for k, v in match.items())]
    agg = aggregate(sel, (x,), value)
    xs = sorted(k[0] for k in agg)
    return {"label": label, "x": np.array(xs, float),
            "mean": np.array([agg[(k,)]["mean"] for k in xs]),
            "std": np.array([agg[(k,)]["std"] for k in xs]), "style": style or {}}


def _fmt(v):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, str):
        return v
    return f"{v:.3g}"


def markdown_table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(v) for v in r) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ run logs


def _log_rows(log, rows):
    """Stream result rows to MCAP ``/results`` (and training curves to ``/training/loglik``)."""
    for r in rows:
        art = r.get("artefacts") or {}
        msg = {k: v for k, v in strip_artefacts([r])[0].items() if not isinstance(v, (dict, list))}
        log.log_json("/results", msg)
        if "loglik" in art and len(art["loglik"]):
            log.log_json("/training/loglik", {
                "task": r["task"], "method": r["method"], "n_components": r["n_components"],
                "trial": r["trial"], "loglik": np.asarray(art["loglik"], dtype=float)})


def _motions(task, basis, W_desired, W_achieved, times):
    from taskmp_drake.arms import planar_fk

    out = []
    for wd, wa in zip(W_desired, W_achieved):
        qd = basis.trajectories(times, wd, task.n_links)  # (T, n)
        qa = basis.trajectories(times, wa, task.n_links)
        pd, _ = planar_fk(qd, task.link_length)  # (T, n+1, 2)
        pa, _ = planar_fk(qa, task.link_length)
        out.append((qd, qa, pd, pa))
    return out


def _targets(task, x):
    """Task-space target points (m, 2) to draw for a task variable x."""
    if task.name == "task2":
        return np.asarray(x[:2])[None, :]
    return np.array([[task.x_c, x[0]], [task.x_c, x[1]]])


def log_examples(log, run_dir, cfg, rows, method, value_filter=None, n_times=50, tag=""):
    """Arm motions (desired vs achieved), per-point task errors and joint trajectories of a few
    test points, for the trial-0 test row of ``method`` at its best K, per task.

    Returns
    -------
    figures : list of Path
    """
    from taskmp_drake import plotting

    figures = []
    times = np.linspace(0.0, 1.0, n_times)
    for task_name in cfg["tasks"]:
        cand = [r for r in rows if r["task"] == task_name and r["method"] == method
                and r["split"] == "test" and r["trial"] == 0 and r.get("artefacts")
                and "example_weights" in r["artefacts"]
                and (value_filter is None or value_filter(r))]
        if not cand:
            continue
        best = min(cand, key=lambda r: r["mse"])
        rs = best.get("range_setting", "wide")
        test = load_demos(task_name, best["n_test"], best["test_seed"], rs, cfg["demos"],
                          cfg["cache_dir"])
        task, basis = test.task, test.basis
        art = best["artefacts"]
        Wa = np.asarray(art["example_weights"], dtype=float)
        k = Wa.shape[0]
        motions = _motions(task, basis, test.W[:k], Wa, times)
        base = f"{task_name}{tag}/{method.replace('/', '_')}/K{best['n_components']}"
        fig_motions = []
        for i, (qd, qa, pd, pa) in enumerate(motions):
            log.log_arm_motion(f"arm/{base}/point{i}", times, pd, pa, target=_targets(task, test.X[i]))
            log.log_joint_trajectories(f"/joints/{task_name}{tag}/desired", times, qd,
                                       extra=[{"test_index": i, "x": test.X[i], "method": "demonstration"}])
            log.log_joint_trajectories(f"/joints/{task_name}{tag}/achieved", times, qa,
                                       extra=[{"test_index": i, "x": test.X[i], "method": method,
                                               "n_components": best["n_components"]}])
            iv = int(np.argmin(np.abs(times - task.via_time)))
            fig_motions.append({"label": f"test point {i}: x = {np.round(test.X[i], 2).tolist()}",
                                "desired": pd[:iv + 1], "achieved": pa[:iv + 1],
                                "target": _targets(task, test.X[i])})
        ach = np.asarray(art["achieved"], dtype=float)
        log.log_task_errors(f"errors/{base}", test.X, ach)
        figures.append(plotting.figure_arm_motions(
            run_dir / f"arm_{task_name}{tag.replace('/', '_')}.png", fig_motions,
            f"{task_name}: {method}, K = {best['n_components']} (posture at t_v; grey demo, blue model)"))
    return figures


def _log_curves(log, entity, curves, timeline="n_components"):
    for c in curves:
        if c["x"].size:
            name = c["label"].replace(" ", "_").replace("/", "_")
            log.log_scalars(f"{entity}/{name}", c["x"].astype(int), c["mean"], timeline=timeline,
                            names=[c["label"]])


# ------------------------------------------------------------------------------ study outputs


def _single_outputs(cfg, run_dir, rows, log):
    from taskmp_drake import plotting

    figures = []
    zoom = {"task1": 15, "task2": 10}
    lines = []
    for task in cfg["tasks"]:
        curves = []
        for method in cfg["methods"]:
            for split in ("train", "test"):
                style = {"color": plotting.COLOURS[split],
                         "linestyle": "-" if method == "gating" else ("--" if method == "knn" else ":")}
                curves.append(curve(rows, "n_components", f"{method} {split}", task=task,
                                    method=method, split=split, style=style))
        figures.append(plotting.figure_error_vs_components(
            run_dir / f"fig13_14_{task}_error_vs_components.png", curves,
            f"{task}: single TaskMP, MSE vs components ({cfg['n_train']} train / "
            f"{cfg['n_test']} test, {cfg['trials']} trial(s))", zoom_from=zoom[task]))
        _log_curves(log, f"curves/{task}", curves)
        for r in rows:
            if r["task"] == task and r["method"] == "gating" and r["split"] == "train" \
                    and r["trial"] == 0 and r.get("artefacts", {}).get("loglik") is not None:
                h = np.asarray(r["artefacts"]["loglik"], dtype=float)
                if h.size:
                    log.log_scalars(f"training/{task}/K{r['n_components']}/loglik",
                                    np.arange(h.size), h, names=["log-likelihood per point"])
        lines.append(_single_summary_lines(cfg, rows, task))
    figures += log_examples(log, run_dir, cfg, rows, "gating")
    return figures, "\n\n".join(lines)


def _single_summary_lines(cfg, rows, task):
    th = THESIS["single"][task]
    out = [f"### {task}", "",
           f"Thesis ({th['where']}): train {th['train']:.3g}, test {th['test']:.3g}.", ""]
    sub = [r for r in rows if r["task"] == task]
    agg = aggregate(sub, ("method", "split", "n_components"))
    header = ["K"] + [f"{m} {s}" for m in cfg["methods"] for s in ("train", "test")]
    if cfg["trials"] > 1 and "gating" in cfg["methods"]:
        header.append("gating test (median)")
    table = []
    for K in cfg["components"]:
        row = [str(K)]
        for m in cfg["methods"]:
            for s in ("train", "test"):
                g = agg.get((m, s, K))
                row.append(None if g is None else g["mean"])
        if len(header) > len(row):
            row.append(agg.get(("gating", "test", K), {}).get("median"))
        table.append(row)
    out.append("Task MSE (mean over trials):")
    out.append("")
    out.append(markdown_table(header, table))
    test = {K: agg[("gating", "test", K)]["mean"] for K in cfg["components"] if ("gating", "test", K) in agg}
    if test:
        kbest = min(test, key=test.get)
        tr = agg.get(("gating", "train", kbest), {}).get("mean")
        out.append("")
        out.append(f"Ours (thesis's gating): lowest test MSE {test[kbest]:.3g} at K = {kbest} "
                   f"(train {_fmt(tr)}); thesis test {th['test']:.3g}. "
                   f"Ratio ours/thesis: {test[kbest] / th['test']:.3g}.")
        if task == "task2" and 50 in test:
            out.append(f"At K = 50: test {test[50]:.3g} (thesis 2.78e-4), train "
                       f"{_fmt(agg.get(('gating', 'train', 50), {}).get('mean'))} (thesis 3.21e-5).")
    return "\n".join(out)


def _combination_outputs(cfg, run_dir, rows, log):
    from taskmp_drake import plotting

    figures = []
    comp = [r for r in rows if r.get("part") == "components"]
    methods = [f"product/{g}" for g in cfg["gates"]] + (["single", "single/knn", "single/best-expert"]
                                                        if "single" in cfg["baselines"] else []) \
        + (["gmr"] if "gmr" in cfg["baselines"] else [])
    left = []
    for m in methods:
        fam = m.split("/")[-1] if m.startswith("product/") else m.split("/")[0]
        style = {"color": plotting.COLOURS.get(fam, "k"),
                 "linestyle": "-" if m.startswith("product/") else "--",
                 "marker": "o" if m.startswith("product/") else "s"}
        if m in ("single/knn", "single/best-expert"):
            style["linestyle"] = ":"
        left.append(curve(comp, "n_components", m, method=m, split="test", style=style))
    right = []
    for m in ("product/gaussian", "product/best-pair"):
        if m.split("/")[1] in cfg["gates"]:
            for split in ("train", "test"):
                right.append(curve(comp, "n_components", f"{m} {split}", method=m, split=split,
                                   style={"color": plotting.COLOURS[m.split('/')[1]],
                                          "linestyle": "-" if split == "test" else "--"}))
    figures.append(plotting.figure_curves(
        run_dir / "fig15_combination_error_vs_components.png",
        [{"curves": left, "title": "test MSE per gate (single/gmr: 2 K components)"},
         {"curves": right, "title": "train vs test"}],
        title=f"Task1: product of two TaskMPs ({cfg['n_train']} train / {cfg['n_test']} test, "
              f"{cfg['trials']} trial(s))", xlabel="components per TaskMP (K)"))
    _log_curves(log, "curves/task1/test", left)
    _log_curves(log, "curves/task1/train_vs_test", right)
    # decision surfaces (Fig. 16)
    surf_rows = [r for r in comp if r.get("artefacts", {}).get("surfaces")]
    if surf_rows:
        s = surf_rows[0]["artefacts"]["surfaces"]
        task = _task("task1")
        gx, gy = _surface_grid(task, cfg["surface_grid"])
        order = [g for g in ("best-pair", "gaussian", "knn", "discriminative", "product-of-gatings")
                 if g in s]
        imgs = {g: np.asarray(s[g], dtype=np.int64) for g in order}
        figures.append(plotting.figure_decision_surfaces(
            run_dir / "fig16_decision_surfaces.png", imgs, (gx[0], gx[-1], gy[0], gy[-1]),
            title=f"Task1: chosen pair over (y_11, y_ee), K = {surf_rows[0]['n_components']} per factor"))
        for g, img in imgs.items():
            log.log_image(f"decision_surfaces/{g}", img)
    # training-set sizes
    sizes = [r for r in rows if r.get("part") == "sizes"]
    panels = []
    for rs in cfg["range_settings"]:
        cs = []
        for m in [f"product/{g}" for g in cfg["gates"] if g != "product-of-gatings"] + ["single"]:
            fam = m.split("/")[-1] if m.startswith("product/") else "single"
            cs.append(curve(sizes, "n_used", m, method=m, split="test", range_setting=rs,
                            style={"color": plotting.COLOURS.get(fam, "k"),
                                   "linestyle": "-" if m.startswith("product/") else "--"}))
        panels.append({"curves": cs, "title": f"{rs} ranges {RANGE_SETTINGS[rs] or '[-4, 4]^2'}",
                       "xlabel": "training points"})
        _log_curves(log, f"curves/task1/sizes/{rs}", cs, timeline="n_train")
    if panels:
        figures.append(plotting.figure_curves(
            run_dir / "combination_error_vs_training_size.png", panels,
            title=f"Task1 test MSE vs training-set size: product {cfg['size_components']} + "
                  f"{cfg['size_components']} vs single TaskMP of {2 * cfg['size_components']}"))
    figures += log_examples(log, run_dir, cfg, comp, "product/knn" if "knn" in cfg["gates"]
                            else f"product/{cfg['gates'][0]}")
    return figures, _combination_summary(cfg, rows)


def _combination_summary(cfg, rows):
    comp = [r for r in rows if r.get("part") == "components"]
    agg = aggregate(comp, ("method", "split", "n_components"))
    methods = sorted({r["method"] for r in comp}, key=lambda m: (not m.startswith("product"), m))
    out = ["### Fig. 15: test MSE vs components per factor (single/gmr: 2 K components)", "",
           THESIS["combination"]["text"], ""]
    header = ["K"] + methods
    table = [[str(K)] + [agg.get((m, "test", K), {}).get("mean") for m in methods]
             for K in cfg["components"]]
    out.append(markdown_table(header, table))
    out += ["", "Train MSE:", ""]
    table = [[str(K)] + [agg.get((m, "train", K), {}).get("mean") for m in methods]
             for K in cfg["components"]]
    out.append(markdown_table(header, table))
    aggc = aggregate(comp, ("method", "split", "n_components"), "constraint_mse")
    out += ["", f"Test constraint MSE (whole via constraint, incl. x deviations from x_c; best "
            f"pairs/experts are labelled by the `{cfg['criterion']}` error):", ""]
    table = [[str(K)] + [aggc.get((m, "test", K), {}).get("mean") for m in methods]
             for K in cfg["components"]]
    out.append(markdown_table(header, table))
    K = max(cfg["components"])
    oracle = agg.get(("product/best-pair", "test", K), {}).get("mean")
    if oracle:
        out += ["", f"At K = {K} per factor: best-pair oracle test MSE {oracle:.3g} (thesis "
                "0.11-0.15 at 9)."]
        for g in cfg["gates"]:
            v = agg.get((f"product/{g}", "test", K), {}).get("mean")
            if v is not None and g != "best-pair":
                out.append(f"- product/{g}: {v:.3g} ({100 * (v / oracle - 1):+.0f} % vs oracle)")
        for m in ("single", "single/knn", "single/best-expert", "gmr"):
            v = agg.get((m, "test", K), {}).get("mean")
            if v is not None:
                out.append(f"- {m} with {2 * K} components: {v:.3g}")
    sizes = [r for r in rows if r.get("part") == "sizes"]
    if sizes:
        agg2 = aggregate(sizes, ("range_setting", "method", "n_used"))
        ms = sorted({r["method"] for r in sizes}, key=lambda m: (not m.startswith("product"), m))
        out += ["", f"### Fewer components, less data: test MSE vs training points "
                f"(product {cfg['size_components']} + {cfg['size_components']} vs single "
                f"{2 * cfg['size_components']} = equal trained components)", ""]
        for rs in cfg["range_settings"]:
            out += [f"{rs} ranges ({RANGE_SETTINGS[rs] or 'y_11, y_ee in [-4, 4]'}):", ""]
            table = [[str(n)] + [agg2.get((rs, m, n), {}).get("mean") for m in ms] for n in cfg["sizes"]]
            out.append(markdown_table(["n_train"] + ms, table))
            verdict = []
            for n in cfg["sizes"]:
                single = agg2.get((rs, "single", n), {}).get("mean")
                best_gate = min(((agg2[(rs, m, n)]["mean"], m) for m in ms
                                 if m.startswith("product/") and m != "product/best-pair"
                                 and (rs, m, n) in agg2), default=None)
                if single is not None and best_gate is not None:
                    verdict.append(f"n={n}: {best_gate[1]} {best_gate[0]:.3g} vs single {single:.3g} "
                                   f"({'product better' if best_gate[0] < single else 'single better'})")
            out += ["", "; ".join(verdict), ""]
    return "\n".join(out)


def _expert_outputs(cfg, run_dir, rows, log):
    from taskmp_drake import plotting

    figures = []
    kinds = ["naive"] + list(cfg["solvers"])
    colours = {"naive": "tab:green", "convex": "tab:red", "cholesky": "tab:blue"}
    panels = []
    for g in cfg["gates"]:
        cs = []
        for kind in kinds:
            for split in ("test", "train"):
                cs.append(curve(rows, "n_components", f"{kind} {split}", method=f"{kind}/{g}",
                                split=split, style={"color": colours[kind],
                                                    "linestyle": "-" if split == "test" else ":"}))
        panels.append({"curves": cs, "title": f"{g}", "xlabel": "components per expert set"})
        _log_curves(log, f"curves/task1/expert_learning/{g}", cs)
    figures.append(plotting.figure_curves(
        run_dir / "fig17_expert_learning.png", panels,
        title=f"Task1: learned product vs naive initialisation ({cfg['n_train']} train / "
              f"{cfg['n_test']} test, {cfg['trials']} trial(s))"))
    K = nearest_component(cfg, "loglik_components")
    hists = {}
    for r in rows:
        h = (r.get("artefacts") or {}).get("loglik")
        if h is None or not len(h) or r["split"] != "train":
            continue
        kind = r["model_kind"]
        log.log_scalars(f"training/task1/{kind}/K{r['n_components']}/trial{r['trial']}/loglik",
                        np.arange(len(h)), np.asarray(h, dtype=float), names=["log-likelihood"])
        if r["n_components"] == K and r["trial"] == 0 and kind != "naive":
            hists[f"{kind} M-step"] = np.asarray(h, dtype=float)
    if hists:
        figures.append(plotting.figure_loglik(
            run_dir / "fig18_expert_learning_loglik.png", hists,
            f"Task1: expert learning, {K} components per set (trial 0)"))
    figures += log_examples(log, run_dir, cfg, rows, f"{cfg['solvers'][0]}/best-pair"
                            if cfg["solvers"] else "naive/best-pair")
    agg = aggregate(rows, ("method", "split", "n_components"))
    methods = [f"{k}/{g}" for g in cfg["gates"] for k in kinds]
    out = ["### Fig. 17: test MSE, learned vs naive", "", THESIS["expert-learning"]["text"], ""]
    out.append(markdown_table(["K"] + methods, [[str(K_)] + [agg.get((m, "test", K_), {}).get("mean")
                                                            for m in methods] for K_ in cfg["components"]]))
    if hists:
        out += ["", f"### Fig. 18: log-likelihood per EM iteration at K = {K}", ""]
        for name, h in hists.items():
            monotone = bool(np.all(np.diff(h) >= -1e-8 * np.abs(h).max()))
            out.append(f"- {name}: {' -> '.join(f'{v:.4g}' for v in h[:12])}"
                       f"{' ...' if len(h) > 12 else ''} (monotone: {monotone})")
    return figures, "\n".join(out)


OUTPUTS = {"single": _single_outputs, "combination": _combination_outputs,
           "expert-learning": _expert_outputs}


# ------------------------------------------------------------------------------ running


def run_study(cfg, out="logs", run_id=None, n_jobs=None, scheduler=None, progress=True,
              connect_timeout=5.0):
    """Run (or resume) a study and write every artefact of its run folder.

    Parameters
    ----------
    cfg : dict
        From :func:`make_config`.
    out : str or Path
        Root of the run folders (default ``logs``).
    run_id : str, optional
        Default :func:`default_run_id` (so the same command resumes the same run).
    n_jobs, scheduler, progress, connect_timeout
        As :func:`taskmp_drake.sweep.run_sweep`.

    Returns
    -------
    result : dict
        ``run_dir``, ``rows`` (with artefacts), ``n_cells``, ``n_computed`` (cells computed in this
        call), ``seconds`` (wall time), ``data_seconds`` (dataset preparation), ``files``.
    """
    from taskmp_drake.runlog import RunLog
    from taskmp_drake.sweep import read_store, run_sweep, write_csv

    start = time.perf_counter()
    cfg = validate_config(dict(cfg))
    check_scheduler(scheduler, connect_timeout)  # before any work
    run_dir = prepare_run_dir(cfg, out, run_id)
    cells = make_cells(cfg)
    store_path = run_dir / "cells.jsonl"
    finished = read_store(store_path)
    data_seconds = prepare_datasets(cfg, progress=progress, n_jobs=n_jobs)
    computed = []
    with RunLog(run_dir, f"{cfg['study']}-{run_dir.name}") as log:
        log.log_json("/config", cfg)
        for rec in finished.values():  # cells of earlier runs go to the new log first
            _log_rows(log, [{**rec["params"], **r} for r in rec["rows"]])

        def on_result(cell, rows):
            computed.append(cell.key)
            _log_rows(log, rows)

        rows = run_sweep(CELL_FUNCTIONS[cfg["study"]], cells, store_path, n_jobs=n_jobs,
                         scheduler=scheduler, progress=progress, connect_timeout=connect_timeout,
                         on_result=on_result)
        table = strip_artefacts(rows)
        write_csv(table, run_dir / "results.csv")
        figures, body = OUTPUTS[cfg["study"]](cfg, run_dir, rows, log)
    seconds = time.perf_counter() - start
    write_summary(cfg, run_dir, body, seconds, data_seconds, len(cells), len(computed))
    return {"run_dir": run_dir, "rows": rows, "n_cells": len(cells), "n_computed": len(computed),
            "seconds": seconds, "data_seconds": data_seconds,
            "files": sorted(p.name for p in run_dir.iterdir())}


def write_summary(cfg, run_dir, body, seconds, data_seconds, n_cells, n_computed):
    """summary.md: configuration line, wall time, our tables beside the thesis's numbers."""
    lines = [f"# {cfg['study']} study — run `{run_dir.name}`", "",
             f"Preset `{cfg['preset']}`: {cfg['n_train']} training / {cfg['n_test']} test points, "
             f"{cfg['trials']} trial(s), components {cfg['components']}, seed {cfg['seed']}, "
             f"config sha256 {config_hash(cfg)[:12]}.",
             f"Wall time of this invocation: {seconds:.1f} s (datasets {data_seconds:.1f} s); "
             f"{n_computed} of {n_cells} cells computed now, the rest resumed from `cells.jsonl`.",
             f"Model options (every TaskMP / factor): {json.dumps(cfg['model'], sort_keys=True)}; "
             f"best experts/pairs labelled by the `{cfg['criterion']}` error; demonstrations "
             f"{json.dumps(cfg['demos'], sort_keys=True)}.",
             "", "MSE = squared task-variable error summed over its dimensions, averaged over points "
             "(the thesis's measure); `results.csv` also has `constraint_mse` (whole via "
             "constraint).", "", body, "",
             "Files: `results.csv` (one row per task × method × components × trial × split), "
             "`config.json`, `cells.jsonl` (resumable store), PNG figures, `run.rrd` "
             "(`rerun run.rrd`), `run.mcap` (Foxglove, `mcap cat --json run.mcap`).", ""]
    (run_dir / "summary.md").write_text("\n".join(lines))
