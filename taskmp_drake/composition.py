"""Composition of separately trained TaskMPs (Sec. 4, 6): single vs split vs independent training.

The thesis's central claim is reuse: primitives that solve sub-tasks separately solve every
combination of them as a product. This module runs that claim end to end, for the two composed
tasks of ``tasks.SUB_TASKS`` (Task1: y_11 and y_ee, M = 2; Task3: y_7, y_14 and y_ee, M = 3):

``"single"``
    One TaskMP trained on demonstrations of the *combined* task, with the same total number of
    demonstrations as the independent product (M n) and M K components (the product's trained
    components). Methods: its own gating, a KNN gate over best-expert labels, the best-expert
    oracle.
``"split"``
    The product of M TaskMPs all trained on the same n combined demonstrations, each on its own
    column of x (``ProductTaskMP.fit_split``), as in the thesis's Sec. 6.2.
``"independent"``
    The product of M TaskMPs, factor m trained only on its own n sub-task demonstrations
    (``subtask_demos`` under a variability model, factor m's own seed;
    ``ProductTaskMP.fit_independent``). No combined demonstration is read on this path: the
    gates are labelled by the test cycle (every tuple's predicted posture through forward
    kinematics) at *sampled* combined tasks x (:func:`gate_labels`). The re-learned Gaussian gate
    needs weights w, i.e. combined demonstrations; it is reported separately as method
    ``"gaussian+combined"`` with ``uses_combined_demos = True``.

Gates over the K^M tuples (the product is an expert source for ``taskmp_drake.gates``):
``product-of-gatings`` (Eq. 42), ``knn`` and ``discriminative`` (trained on the tuple errors at
the sampled x), ``verified`` (the discriminative gate's top 5 tuples checked by the test cycle at
the query x), ``best-pair`` (the oracle over all tuples) and, where allowed, ``gaussian``.
Tuple errors are computed in batches, all n x P means through one FK call per chunk
(``gates.pair_errors``).

Data access of a cell goes through one ``load`` callable (:func:`make_loader`), so a test can hand
the independent path a loader that refuses combined demonstrations. A cell evaluates the splits it
is asked for (``p["splits"]``): the study's selection cells ask for ``validation`` only and are
given no test seed (``taskmp_drake.study.composition`` runs these cells under the studies'
protocol).
"""

import time

import numpy as np

from taskmp_drake.tasks import SUB_TASKS, make_task
from taskmp_drake import gates as G
from taskmp_drake.demos import generate_demos
from taskmp_drake.evaluation import evaluate
from taskmp_drake.gates import pair_errors
from taskmp_drake.product import ProductTaskMP
from taskmp_drake.subtask_demos import subtask_demos
from taskmp_drake.taskmp import TaskMP

__all__ = ["MODES", "COMBINED", "METHODS", "ORACLE_METHODS", "LABELLED_METHODS", "SPLITS",
           "trial_seeds", "make_loader", "gate_labels", "product_gates", "composition_cell"]

MODES = ("single", "split", "independent")
#: Combined task of each number of factors.
COMBINED = {2: "task1", 3: "task3"}
#: Methods per mode (gate names; ``single/...`` for the single TaskMP).
METHODS = {
    "single": ("single/gating", "single/knn", "single/best-expert"),
    "split": ("product-of-gatings", "gaussian", "knn", "discriminative", "verified", "best-pair"),
    "independent": ("product-of-gatings", "gaussian+combined", "knn", "discriminative", "verified",
                    "best-pair"),
}
#: Gates that see the test-cycle error at the query x (not deployable without checking).
ORACLE_METHODS = ("best-pair", "single/best-expert")
#: Gates trained on the tuple errors at sampled combined tasks (they need :func:`gate_labels`).
LABELLED_METHODS = ("knn", "discriminative", "verified", "single/knn")
SPLITS = ("train", "validation", "test")
KNN_OPTIONS = {"n_neighbors": 5, "weights": "distance"}
VERIFIED_CANDIDATES = 5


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
    ``load("sub", combined_name, factor, variability, n, seed)`` -> DemoSet of a sub-task.
    """

    opts = dict(demos or {})

    def load(kind, *args):
        if kind == "combined":
            name, n, seed = args
            return generate_demos(make_task(name), n, seed, cache_dir=cache_dir, n_jobs=n_jobs,
                                  progress=progress, **opts)
        if kind == "sub":
            combined, factor, variability, n, seed = args
            return subtask_demos(combined, factor, variability, n, seed, cache_dir=cache_dir,
                                 n_jobs=n_jobs, progress=progress, **opts)
        raise ValueError(f"unknown dataset kind {kind!r}; expected 'combined' or 'sub'")

    return load


def gate_labels(product, task, basis, X, criterion="constraint"):
    """Tuple errors at combined tasks X: the gates' training labels, from FK only (no demos).

    Parameters
    ----------
    product : ProductTaskMP
    task : Task
        The combined task.
    basis : promp.Basis
    X : ndarray, shape (n, dx)
        Sampled combined task variables.

    Returns
    -------
    errors : ndarray, shape (n, P)
    """

    return pair_errors(product, X, task, basis, criterion=criterion)


def product_gates(product, names, task, basis, X_gate, errors, seed, criterion="constraint",
                  W_gaussian=None, X_gaussian=None):
    """Fitted gates by name (see the module docstring); ``gaussian`` needs (X_gaussian, W_gaussian)."""

    out = {}
    for name in names:
        if name == "product-of-gatings":
            out[name] = G.ProductOfGatingsGate().fit(product)
        elif name in ("gaussian", "gaussian+combined"):
            if W_gaussian is None:
                raise ValueError(f"gate {name!r} needs demonstrations (X, W) of the combined task")
            out[name] = G.GaussianGate(random_state=seed).fit(product, X_gaussian, W_gaussian)
        elif name == "knn":
            opts = {**KNN_OPTIONS, "n_neighbors": min(KNN_OPTIONS["n_neighbors"], len(X_gate))}
            out[name] = G.KNNGate(**opts).fit(product, X_gate, errors=errors)
        elif name == "discriminative":
            out[name] = G.DiscriminativeGate(random_state=seed).fit(product, X_gate, errors=errors)
        elif name == "verified":
            inner = G.DiscriminativeGate(random_state=seed)
            out[name] = G.VerifiedGate(inner, VERIFIED_CANDIDATES, task, basis, criterion).fit(
                product, X_gate, errors=errors)
        elif name == "best-pair":
            out[name] = G.OracleGate(task, basis, criterion=criterion).fit(product)
        else:
            raise ValueError(f"unknown gate {name!r}")
    return out


def _error_rows(method, task, basis, preds, data, extras):
    rows = []
    for split, X in data.items():
        _, te, ce = evaluate(task, basis, preds[split], X)
        per_point = te.sum(axis=1)
        rows.append({"method": method, "split": split, "mse": float(per_point.mean()),
                     "constraint_mse": float(ce.sum(axis=1).mean()),
                     "median_se": float(np.median(per_point)), "n_points": int(len(X)), **extras})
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
        sampled or labelled either.
    load : callable
        As :func:`make_loader` returns.

    Returns
    -------
    rows : list of dict
        One per method x split (``train`` = the points the gates were labelled on / the model
        was trained on, ``validation``, ``test``) of the splits asked for.
    """

    mode, M, n, K = p["mode"], p["n_factors"], p["n"], p["n_components"]
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    combined = p.get("combined") or COMBINED.get(M)  # e.g. "spatial-pose" (2 factors, 3-D each)
    if combined is None or len(SUB_TASKS.get(combined, ())) != M:
        raise ValueError(f"n_factors must be one of {sorted(COMBINED)}, got {M!r}")
    task = make_task(combined)
    s = p["seeds"]
    splits = tuple(p.get("splits", SPLITS))
    bad = set(splits) - set(SPLITS)
    if bad or not splits:
        raise ValueError(f"splits must be a non-empty subset of {SPLITS}, got {splits!r}")
    data = {k: task.sample(p[f"n_{k}"], s[k]) for k in ("validation", "test") if k in splits}
    methods = [m for m in p["methods"] if m in METHODS[mode]]
    labelled = "train" in splits or bool(set(methods) & set(LABELLED_METHODS))
    crit = p["criterion"]
    extras = {"mode": mode, "n_factors": M, "variability": p["variability"] if mode == "independent"
              else "none", "n_per_primitive": n, "n_components": K, "trial": p["trial"]}
    t0 = time.perf_counter()
    if mode == "single":
        D = load("combined", combined, M * p["n_max"], s["combined"])
        Xtr, Wtr = D.X[: M * n], D.W[: M * n]
        basis = D.basis
        model = TaskMP(n_components=M * K, random_state=s["model"], **p["model"]).fit(Xtr, Wtr)
        extras.update(n_total_demos=M * n, trained_components=M * K, uses_combined_demos=True,
                      fit_seconds=time.perf_counter() - t0)
        if "train" in splits:
            data = {"train": Xtr, **data}
        src = G.as_expert_source(model)
        rows = []
        errors = None
        for method in methods:
            if method == "single/gating":
                preds = {k: model.predict(X) for k, X in data.items()}
            else:
                if method == "single/knn":
                    if errors is None:
                        errors = G.pair_errors(model, Xtr, task, basis, criterion=crit)
                    gate = G.KNNGate(**{**KNN_OPTIONS, "n_neighbors": min(5, len(Xtr))}).fit(
                        model, Xtr, errors=errors)
                else:
                    gate = G.OracleGate(task, basis, criterion=crit).fit(model)
                preds = {k: src.pair_means(X, np.asarray(gate.choose(X))) for k, X in data.items()}
            rows += _error_rows(method, task, basis, preds, data, extras)
        return rows

    Xg_w = Wg_w = None
    if mode == "split":
        D = load("combined", combined, M * p["n_max"], s["combined"])
        Xtr, Wtr = D.X[:n], D.W[:n]
        basis = D.basis
        names = list(task.variable_names)  # each factor on its sub-task's columns of x
        split = [[names.index(v) for v in make_task(sub).variable_names] for sub in SUB_TASKS[combined]]
        product = ProductTaskMP.fit_split(Xtr, Wtr, n_components=[K] * M, split=split,
                                          random_state=s["model"],
                                          **p["model"])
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
    if labelled:
        t1 = time.perf_counter()
        X_gate = task.sample(p["n_gate"], s["gate"])
        errors = gate_labels(product, task, basis, X_gate, crit)
        extras["label_seconds"] = time.perf_counter() - t1
    if "train" in splits:
        data = {"train": X_gate, **data}
    rows = []
    for name, gate in product_gates(product, methods, task, basis, X_gate, errors, s["model"], crit,
                                    Wg_w, Xg_w).items():
        preds = {k: product.pair_means(X, np.asarray(gate.choose(X))) for k, X in data.items()}
        flag = {"uses_combined_demos": True} if name == "gaussian+combined" else {}
        rows += _error_rows(name, task, basis, preds, data, {**extras, **flag})
    return rows
