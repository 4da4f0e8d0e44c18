"""The composition study's cell: a model of one mode trained, gated and evaluated (issues 11, 20).

Modes (the data each reads):

``"single"``
    One TaskMP trained on demonstrations of the *combined* task, with the same total number of
    demonstrations as the independent product (M n) and M K components (the product's trained
    components). Methods: its own gating, a KNN gate over best-expert labels, the best-expert
    gate (every expert checked by the test cycle).
``"split"``
    The product of M TaskMPs all trained on the same n combined demonstrations, each on its own
    column of x (``ProductTaskMP.fit_split``), as in the thesis's Sec. 6.2.
``"independent"``
    The product of M TaskMPs, factor m trained only on its own n sub-task demonstrations
    (``subtask_demos`` under a demonstrator model, factor m's own seed;
    ``ProductTaskMP.fit_independent``). No combined demonstration is read on this path: the
    gates are labelled by the test cycle at *sampled* combined tasks x
    (``composition.gate_labels``). The re-learned Gaussian gate needs weights w, i.e. combined
    demonstrations; it is reported separately as method ``"gaussian+combined"`` with
    ``uses_combined_demos = True``.
``"reference"``
    No model: a local IK solve from the rest posture and the full demonstration solver online.

Data access of a cell goes through one ``load`` callable (:func:`make_loader`), so a test can hand
the independent path a loader that refuses combined demonstrations. A cell evaluates the splits it
is asked for (``p["splits"]``): the study's selection cells ask for ``validation`` only and are
given no test seed. Rows: ``taskmp_drake.study.evaluate.optimality_rows``.
"""

import time

import numpy as np

from taskmp_drake import conditioning as CD
from taskmp_drake.composition import (CONDITIONING, KNN_OPTIONS, G, GatingGate,
                                      conditioned_predict, factor_alone_suffixes, factor_method,
                                      gate_fk, gate_labels, product_gates)
from taskmp_drake.demos import via_limits
from taskmp_drake.optimality import posture_weights
from taskmp_drake.study.data import load_demos
from taskmp_drake.study.evaluate import optimality_rows
from taskmp_drake.subtask_demos import subtask_demos
from taskmp_drake.tasks import SUB_TASKS, make_task

__all__ = ["MODES", "COMBINED", "METHODS", "ORACLE_METHODS", "LABELLED_METHODS", "SPLITS",
           "trial_seeds", "make_loader", "composition_cell"]

MODES = ("single", "split", "independent", "reference")
#: Combined task of each number of factors.
COMBINED = {2: "task1", 3: "task3"}
#: Methods per mode (gate names; ``single/...`` for the single TaskMP).
METHODS = {
    "single": ("single/gating", "single/knn", "single/best-expert"),
    "split": ("product-of-gatings", "gaussian", "knn", "discriminative", "verified", "best-pair"),
    "independent": ("product-of-gatings", "gaussian+combined", "knn", "discriminative", "verified",
                    "best-pair"),
    # no model: a local IK solve from the rest posture and the full demonstration solver online
    "reference": ("local-ik", "full-solver"),
}
#: Gates that check every tuple by the test cycle at the query x (deployable with FK at query
#: time: P forward-kinematics evaluations per query; never chosen as the best non-oracle gate).
ORACLE_METHODS = ("best-pair", "single/best-expert")
#: Gates trained on the tuple errors at sampled combined tasks (``composition.gate_labels``).
LABELLED_METHODS = ("knn", "discriminative", "verified", "single/knn")
SPLITS = ("train", "validation", "test")


def trial_seeds(seed, trial):
    """Seeds of one trial, all distinct across roles and trials (trial < 50): the combined
    training set, the M <= 3 sub-task sets, the sampled gate tasks, the model, the validation
    and the test tasks."""
    base = 100_000 + seed * 1000 + 20 * trial
    return {"combined": base + 1, "sub": [base + 2, base + 3, base + 4], "gate": base + 5,
            "model": base + 6, "validation": base + 7, "test": base + 8}


def make_loader(cache_dir=None, demos=None, n_jobs=1, progress=False):
    """The default ``load(kind, ...)`` of a cell, reading the demonstration cache.

    ``load("combined", task_name, n, seed)`` -> DemoSet of the combined task;
    ``load("sub", combined_name, factor, variability, n, seed)`` -> DemoSet of a sub-task;
    ``load("reference", combined_name, n, seed)`` -> the combined task's optimal demonstrations
    at the evaluation points ``task.sample(n, seed)`` (the denominator of ``cost_ratio`` and the
    "full solver" row; evaluation only, never training data). The combined and reference sets
    are the studies' shared ``study.data.load_demos`` sets (the same cache files as every study's
    sets of that task, n and seed).
    """

    opts = dict(demos or {})

    def load(kind, *args):
        if kind in ("combined", "reference"):
            name, n, seed = args
            return load_demos(name, n, seed, opts, cache_dir=cache_dir, progress=progress,
                              n_jobs=n_jobs)
        if kind == "sub":
            combined, factor, variability, n, seed = args
            return subtask_demos(combined, factor, variability, n, seed, cache_dir=cache_dir,
                                 n_jobs=n_jobs, progress=progress, **opts)
        raise ValueError(f"unknown dataset kind {kind!r}; expected 'combined', 'sub' or "
                         "'reference'")

    return load


def _evaluated(data):
    """The splits a conditioned or factor-alone method is scored on: validation and test (the
    gate-label points of ``train`` would only repeat the conditioning's cost)."""
    return {k: X for k, X in data.items() if k != "train"}


def _methods_of(names, conditioning):
    """Base methods and their conditioned variants, in order."""
    out = []
    for m in names:
        out.append(m)
        out += [m + suffix for suffix in conditioning]
    return out


def _reference_rows(p, task, data, refs, extras):
    """Rows of the model-free methods (mode ``reference``)."""
    rows = []
    some = next(iter(refs.values()))
    basis = some.basis
    limits = via_limits(task)
    for method in p["methods"]:
        if method == "local-ik":
            def predict(X):
                q, info = CD.local_ik(task, X, np.zeros((len(X), task.n_links)), limits=limits)
                return posture_weights(basis, task.via_time, q), info["fk_evaluations"], q
            rows += optimality_rows(method, task, basis, predict, data, refs, extras)
        elif method == "full-solver":
            for split, X in data.items():
                ref = refs[split]
                r = optimality_rows(method, task, basis,
                             lambda X, ref=ref: (ref.W, np.zeros(len(X)), ref.q_v),
                             {split: X}, refs, extras)[0]
                # its time per query is the solver's own (wall, when the set was generated)
                r["us_per_query"] = 1e6 * float(ref.metadata["timings"]["per_demo"])
                r["cpu_us_per_query"] = r["fk_per_query"] = float("nan")  # not measured here
                rows.append(r)
        else:
            raise ValueError(f"unknown reference method {method!r}")
    return rows


def composition_cell(p, load):
    """One cell: a model of ``p["mode"]`` trained, gated and evaluated on every split.

    Parameters
    ----------
    p : dict
        ``mode``, ``n_factors`` (2 or 3), optionally ``combined`` (a task of ``tasks.SUB_TASKS``
        with n_factors sub-tasks, e.g. ``"spatial-pose"``; default ``COMBINED[n_factors]``),
        ``variability`` (independent mode; else ``"none"``),
        ``n`` (demonstrations per primitive), ``n_max`` (the size of the cached sets, smaller
        sizes are their prefixes), ``n_components`` (K per factor), ``methods``, ``model``
        (TaskMP options), ``criterion``, ``n_gate``, ``n_validation``, ``n_test``, ``seeds``
        (from :func:`trial_seeds`), ``trial``; optionally ``splits`` (default :data:`SPLITS`),
        the splits evaluated: a cell without ``"test"`` needs no ``seeds["test"]`` nor
        ``n_test`` and samples no test task (the selection cells of the study); without
        ``"train"`` and without a labelled gate (:data:`LABELLED_METHODS`) no gate task is
        sampled or labelled either. Optionally ``conditioning`` (suffixes of
        :data:`CONDITIONING`: every gate's prediction also conditioned on the combined task),
        ``factor_alone`` (bool: the product modes add ``factor<m>+cond`` per factor, and
        ``factor<m>+cond-top3`` beside a many-candidate variant of ``conditioning``,
        ``composition.factor_alone_suffixes``) and
        ``optimality`` (bool: the validation and test points are the reference sets'
        ``load("reference", ...)``, and rows get ``cost_ratio_*`` and ``branch_ok``).
    load : callable
        As :func:`make_loader` returns.

    Returns
    -------
    rows : list of dict
        One per method x split (``train`` = the points the gates were labelled on / the model
        was trained on, ``validation``, ``test``) of the splits asked for. Every row has
        ``mse``, ``constraint_mse``, ``median_se``, ``solved`` (share of points with task
        squared error <= ``study.evaluate.SOLVED_TOL``), ``us_per_query``,
        ``cpu_us_per_query`` and ``fk_per_query``; with
        ``optimality`` the validation and test rows also ``cost_ratio_median``,
        ``cost_ratio_p95``, ``cost_ratio_mean`` and ``branch_ok`` (``taskmp_drake.optimality``).
    """
    mode, M, n, K = p["mode"], p["n_factors"], p["n"], p["n_components"]
    combined, task, splits, conditioning = _checked(p)
    s = p["seeds"]
    refs = {}
    if p.get("optimality") or mode == "reference":
        refs = {k: load("reference", combined, p[f"n_{k}"], s[k]) for k in ("validation", "test")
                if k in splits}
        data = {k: d.X for k, d in refs.items()}
    else:
        data = {k: task.sample(p[f"n_{k}"], s[k]) for k in ("validation", "test") if k in splits}
    methods = [m for m in p["methods"] if m in METHODS[mode]]
    limits = via_limits(task)
    extras = {"mode": mode, "n_factors": M, "combined": combined,
              "variability": p["variability"] if mode == "independent" else "none",
              "n_per_primitive": n, "n_components": K, "trial": p["trial"]}
    if mode == "reference":
        return _reference_rows({**p, "methods": methods}, task, data, refs,
                               {**extras, "uses_combined_demos": False, "n_total_demos": 0})
    if mode == "single":
        source, covs, basis, gates, Xtr = _single_model(p, load, task, combined, methods, extras)
        if "train" in splits:
            data = {"train": Xtr, **data}
    else:
        source, covs, basis, gates, X_gate = _product_model(p, load, task, combined, methods,
                                                            splits, extras)
        if "train" in splits:
            data = {"train": X_gate, **data}
    rows = []
    for name, gate in gates.items():
        flag = {"uses_combined_demos": True} if name == "gaussian+combined" else {}
        rows += _gate_rows(name, gate, source, covs, conditioning, task, basis, data, refs,
                           {**extras, **flag}, limits)
    if p.get("factor_alone") and mode != "single":
        for m, f in enumerate(source.factors_):
            cols = source.columns_[m]
            src_m = G.as_expert_source(f)
            means = lambda X, c, src_m=src_m, cols=cols: src_m.pair_means(X[:, cols], c)  # noqa: E731
            for suffix in factor_alone_suffixes(conditioning):
                rows += optimality_rows(
                    factor_method(m, suffix), task, basis,
                    conditioned_predict(task, basis, GatingGate(f, cols), means,
                                        f.expert_covariances_, CONDITIONING[suffix], limits, 0.0),
                    _evaluated(data), refs, extras)
    return rows


def _checked(p):
    """(combined task name, task, splits, conditioning suffixes) of a cell, checked."""
    mode, M = p["mode"], p["n_factors"]
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    combined = p.get("combined") or COMBINED.get(M)  # e.g. "spatial-pose" (2 factors, 3-D each)
    if combined is None or len(SUB_TASKS.get(combined, ())) != M:
        raise ValueError(f"n_factors must be one of {sorted(COMBINED)}, got {M!r}")
    splits = tuple(p.get("splits", SPLITS))
    bad = set(splits) - set(SPLITS)
    if bad or not splits:
        raise ValueError(f"splits must be a non-empty subset of {SPLITS}, got {splits!r}")
    conditioning = tuple(p.get("conditioning", ()))
    if set(conditioning) - set(CONDITIONING):
        raise ValueError(f"conditioning must be suffixes of {list(CONDITIONING)}, got "
                         f"{conditioning!r}")
    return combined, make_task(combined), splits, conditioning


def _gate_rows(name, gate, source, covs, conditioning, task, basis, data, refs, extras, limits):
    """Rows of one gate: its plain prediction on every split, its conditioned variants on the
    validation and test splits."""
    fk0 = float(gate_fk(name, source.n_experts))
    plain = lambda X: (source.pair_means(X, np.asarray(gate.choose(X))),  # noqa: E731
                       np.full(len(X), fk0))
    rows = optimality_rows(name, task, basis, plain, data, refs, extras)
    for suffix in conditioning:
        rows += optimality_rows(name + suffix, task, basis, conditioned_predict(
            task, basis, gate, source.pair_means, covs, CONDITIONING[suffix], limits, fk0),
            _evaluated(data), refs, extras)
    return rows


def _single_model(p, load, task, combined, methods, extras):
    """One TaskMP on M n combined demonstrations and its gates (mode ``single``)."""
    from taskmp_drake.taskmp import TaskMP

    t0 = time.perf_counter()
    M, n, K, s = p["n_factors"], p["n"], p["n_components"], p["seeds"]
    D = load("combined", combined, M * p["n_max"], s["combined"])
    Xtr, Wtr = D.X[: M * n], D.W[: M * n]
    model = TaskMP(n_components=M * K, random_state=s["model"], **p["model"]).fit(Xtr, Wtr)
    extras.update(n_total_demos=M * n, trained_components=M * K, uses_combined_demos=True,
                  fit_seconds=time.perf_counter() - t0)
    gates = {}
    for method in methods:
        if method == "single/gating":
            gates[method] = GatingGate(model)
        elif method == "single/knn":
            errors = G.pair_errors(model, Xtr, task, D.basis, criterion=p["criterion"])
            gates[method] = G.KNNGate(**{**KNN_OPTIONS, "n_neighbors": min(5, len(Xtr))}).fit(
                model, Xtr, errors=errors)
        else:
            gates[method] = G.OracleGate(task, D.basis, criterion=p["criterion"]).fit(model)
    return G.as_expert_source(model), model.expert_covariances_, D.basis, gates, Xtr


def _product_model(p, load, task, combined, methods, splits, extras):
    """The product of M TaskMPs (mode ``split`` or ``independent``) and its gates."""
    from taskmp_drake.product import ProductTaskMP

    t0 = time.perf_counter()
    M, n, K, s = p["n_factors"], p["n"], p["n_components"], p["seeds"]
    Xg_w = Wg_w = None
    if p["mode"] == "split":
        D = load("combined", combined, M * p["n_max"], s["combined"])
        Xtr, Wtr = D.X[:n], D.W[:n]
        basis = D.basis
        names = list(task.variable_names)  # each factor on its sub-task's columns of x
        split = [[names.index(v) for v in make_task(sub).variable_names]
                 for sub in SUB_TASKS[combined]]
        product = ProductTaskMP.fit_split(Xtr, Wtr, n_components=[K] * M, split=split,
                                          random_state=s["model"], **p["model"])
        Xg_w, Wg_w = Xtr, Wtr
        extras.update(n_total_demos=n, uses_combined_demos=True)
    else:
        subsets = [load("sub", combined, m, p["variability"], p["n_max"], s["sub"][m])
                   for m in range(M)]
        basis = subsets[0].basis
        product = ProductTaskMP.fit_independent(
            *[(d.X[:n], d.W[:n]) for d in subsets], n_components=[K] * M,
            random_state=s["model"], **p["model"])
        extras.update(n_total_demos=M * n, uses_combined_demos=False)
        if "gaussian+combined" in methods:
            D = load("combined", combined, M * p["n_max"], s["combined"])
            Xg_w, Wg_w = D.X[:n], D.W[:n]
    extras.update(trained_components=M * K, n_tuples=product.n_experts,
                  fit_seconds=time.perf_counter() - t0)
    X_gate = errors = None
    if "train" in splits or set(methods) & set(LABELLED_METHODS):
        t1 = time.perf_counter()
        X_gate = task.sample(p["n_gate"], s["gate"])
        errors = gate_labels(product, task, basis, X_gate, p["criterion"])
        extras["label_seconds"] = time.perf_counter() - t1
    gates = product_gates(product, methods, task, basis, X_gate, errors, s["model"],
                          p["criterion"], Wg_w, Xg_w)
    return product, product.covariances_, basis, gates, X_gate
