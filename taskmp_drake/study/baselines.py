"""The baselines of :mod:`taskmp_drake.baselines` as study cells, the near-jump split of every
test row, and the per-trial selection of K -- shared by any study that lists baselines.

* :func:`cells` / :func:`cell`: one cell per (task, trial, baseline) on train, validation (the
  baselines that tune, tune on it) and test; rows carry ``fit_seconds``, ``choose_us_per_query``
  and ``fk_per_query`` like the TaskMP methods, ``n_components`` empty.
* :func:`jump_mask`: a test point is *near a jump* when one of its :data:`JUMP_NEIGHBOURS`
  nearest training demonstrations (standardised x) has a via posture more than :data:`JUMP_RAD`
  away (Euclidean, radians) from the test point's own demonstrated posture -- the posture map
  changes branch between them (Task1's mirror branches), so a smooth regressor averaging across
  the neighbours leaves both branches.
  :func:`rows_for` adds ``mse_near_jump``, ``mse_smooth`` and ``near_jump_share`` to test rows.
* :func:`selected_k_rows`: for every (task, method, trial) of the K-swept methods the K with the
  lowest *validation* task MSE of that trial, its rows copied with ``k_selection = "validation"``
  (each trial selects on its own validation set, so intervals over trials include the selection's
  variability).
"""

import copy
import hashlib
import json

import numpy as np

from taskmp_drake.baselines import BASELINES, DEMO_WEIGHT_FIT, BaselineContext, fit_baseline
from taskmp_drake.evaluation import task_errors
from taskmp_drake.study import evaluate as E
from taskmp_drake.study.data import cell_data

#: Posture distance (radians, Euclidean) between a test demo and one of its nearest training
#: demos above which the test point counts as near a jump of the posture map.
JUMP_RAD = 1.0
#: Training neighbours (in standardised x) a test point's posture is compared with.
JUMP_NEIGHBOURS = 5


def jump_mask(X_train, q_train, X_test, q_test, threshold=JUMP_RAD, n_neighbours=JUMP_NEIGHBOURS):
    """(n_test,) bool: one of the ``n_neighbours`` nearest training points (x standardised by the
    training set) has a via posture more than ``threshold`` radians from the test point's own."""
    mean, scale = X_train.mean(axis=0), X_train.std(axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    a, b = (X_test - mean) / scale, (X_train - mean) / scale
    d2 = np.sum(a * a, axis=1)[:, None] - 2 * a @ b.T + np.sum(b * b, axis=1)[None, :]
    k = min(int(n_neighbours), len(X_train))
    nn = np.argpartition(d2, k - 1, axis=1)[:, :k]  # (n_test, k)
    dist = np.linalg.norm(q_train[nn] - q_test[:, None, :], axis=2)
    return np.any(dist > threshold, axis=1)


def rows_for(method, task, basis, predict, data, trial, extras, mask):
    """:func:`taskmp_drake.study.evaluate.rows_for` plus the near-jump split of the test row."""
    out = {}

    def keep(X):
        W = predict(X)
        out[id(X)] = W
        return W

    rows = E.rows_for(method, task, basis, keep, data, trial, extras)
    for r in rows:
        if r["split"] == "test" and mask is not None:
            X = data["test"]
            err = np.sum(task_errors(task, basis, out[id(X)], X), axis=1)
            r["near_jump_share"] = float(np.mean(mask))
            r["mse_near_jump"] = float(np.mean(err[mask])) if mask.any() else None
            r["mse_smooth"] = float(np.mean(err[~mask])) if (~mask).any() else None
    return rows


def test_mask(sets, n_used=None):
    """The near-jump mask of a cell's test set against its (first ``n_used``) training demos."""
    tr, te = sets["train"], sets["test"]
    n = len(tr.X) if n_used is None else n_used
    return jump_mask(tr.X[:n], tr.q_v[:n], te.X, te.q_v)


def methods_option():
    """The ``baseline_methods`` field of a study that runs baselines (default: all of them)."""
    from taskmp_drake.study.config import option

    return option(list(BASELINES), "baselines from outside the thesis (taskmp_drake.baselines) "
                  "beside the TaskMP methods", "strs", choices=lambda: tuple(BASELINES),
                  metavar="BASELINE")


#: The pseudo-method of the test demonstrations' own weights (the representation floor).
FLOOR = "demo-weights"


def cells(cfg, names, tasks=None, **extra):
    """One cell per (task, trial, baseline name), plus one :data:`FLOOR` cell per (task, trial);
    ``extra`` is added to every cell."""
    out = []
    for task in (cfg.tasks if tasks is None else tasks):
        for t in range(cfg.trials):
            for name in [FLOOR] + [n for n in names if n != FLOOR]:
                out.append({**cfg.cell_params(task, t, None, ("train", "validation", "test")),
                            "baseline": name, **extra})
    return out


#: Rows of the baseline cells this process computed, by :func:`_cell_key` (what determines
#: them). The single and combination studies fit the same baselines on the same Task1 sets; the
#: second reuses the rows -- the fit and choose times measured when they were computed included
#: -- instead of fitting again. Never written; results are identical either way.
_COMPUTED = {}


def _cell_key(p, sets, n_used):
    """SHA-256 of a baseline cell's inputs: the baseline, trial and seeds its models draw from,
    the demonstration options and task, and every array it reads."""
    task = sets["train"].task
    h = hashlib.sha256(json.dumps(
        {"baseline": p["baseline"], "trial": p["trial"], "model_seed": p["model_seed"],
         "test_seed": p["test_seed"], "demos": p["demos"], "n_used": int(n_used),
         "task": task.config() if hasattr(task, "config") else task.name},
        sort_keys=True, default=str).encode())
    for split in ("train", "validation", "test"):
        for a in (sets[split].X, sets[split].W, sets[split].q_v):
            h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    return h.hexdigest()


def cell(p, run=None):
    """Fit baseline ``p["baseline"]`` on train (tuning on validation), rows on validation and
    test, reading the sets from ``run.cache_dir`` (``run`` a
    :class:`~taskmp_drake.study.context.RunContext`; None: the demos default folder); the :data:`FLOOR` cell gives the rows of the validation and test demonstrations' own
    weights (the representation floor). A cell whose inputs this process already computed
    (:data:`_COMPUTED`) returns a copy of those rows."""
    sets, Xtr, Wtr = cell_data(p, ("train", "validation", "test"), run)
    key = _cell_key(p, sets, len(Xtr))
    if key not in _COMPUTED:
        _COMPUTED[key] = _cell(p, sets, Xtr, Wtr)
    return copy.deepcopy(_COMPUTED[key])


def _cell(p, sets, Xtr, Wtr):
    task, basis = sets["train"].task, sets["train"].basis
    name = p["baseline"]
    data = {"validation": sets["validation"].X, "test": sets["test"].X}
    mask = test_mask(sets, p.get("n_used"))
    if name == FLOOR:
        own = {id(data["validation"]): sets["validation"].W, id(data["test"]): sets["test"].W}
        return rows_for(FLOOR, task, basis, lambda X: own[id(X)], data, p["trial"],
                        {"fit_seconds": 0.0, "fk_per_query": 0, "uses_fk": False}, mask)
    # models draw from the training seed; the solver of "online" gets the test set's own seed
    ctx = BaselineContext(task, basis, random_state=p["model_seed"], solver_seed=p["test_seed"],
                          n_times=p["demos"]["n_times"],
                          weight_fit=p["demos"].get("weight_fit", DEMO_WEIGHT_FIT))
    est, seconds = fit_baseline(name, ctx, Xtr, Wtr, sets["validation"].X, sets["validation"].W)
    info = {"fit_seconds": seconds, "fk_per_query": BASELINES[name].fk_per_query,
            "uses_fk": BASELINES[name].uses_fk,
            "baseline_info": json.dumps(getattr(est, "info", {}), sort_keys=True)}
    return rows_for(name, task, basis, est.predict, data, p["trial"], info, mask)


def selected(method):
    """Method name of ``method``'s rows at the K chosen per trial on validation (a name of its
    own, so no filter of the K-swept tables matches them)."""
    return f"{method}@val-K"


def selected_k_rows(rows, methods, group=("task",)):
    """Rows of the K chosen per (group, method, trial) on that trial's validation MSE.

    Returns copies (without artefacts) of every split's row at the chosen K, with method
    :func:`selected` and ``k_selection = "validation"``. Ties: the smaller K."""
    best = {}
    for r in rows:
        if r.get("method") in methods and r.get("split") == "validation" \
                and r.get("n_components") is not None and not r.get("k_selection"):
            key = tuple(r.get(g) for g in group) + (r["method"], r["trial"])
            cand = (r["mse"], r["n_components"])
            if key not in best or cand < best[key]:
                best[key] = cand
    out = []
    for r in rows:
        if r.get("method") in methods and r.get("n_components") is not None \
                and not r.get("k_selection"):
            key = tuple(r.get(g) for g in group) + (r["method"], r["trial"])
            if key in best and best[key][1] == r["n_components"]:
                out.append({**{k: v for k, v in r.items() if k != "artefacts"},
                            "method": selected(r["method"]), "k_selection": "validation"})
    return out


# ---------------------------------------------------------------------------- report


def floor_table(title, where):
    """The representation floor: test-cycle task MSE of the test demonstrations' own weights."""
    from taskmp_drake.study.tables import table

    return table(title, {**where, "split": "test", "method": FLOOR}, [("demo weights", {})],
                 [("mean [95 % CI]", {}, "mean_ci"), ("median", {}, "median"),
                  ("trials", {}, "n")], row_label="weights")


def method_rows(taskmp, baselines, taskmp_where=None):
    """Row specs (label, filter) of an every-method table: the TaskMP methods at the K chosen per
    trial on validation (``taskmp_where`` added to their filter), the baselines, the floor."""
    extra = dict(taskmp_where or {})
    out = [(f"{m} (K chosen per trial)", {"method": selected(m), **extra}) for m in taskmp]
    return out + [(b, {"method": b}) for b in baselines] + [(FLOOR + " (floor)", {"method": FLOOR})]


def method_table(title, where, rows):
    """Every method side by side: test MSE [95 % CI], median, fit seconds, microseconds and FK
    evaluations per query, the chosen K, and the near-jump split."""
    from taskmp_drake.study.tables import table

    cols = [("test MSE mean [95 % CI]", {}, "mean_ci"), ("median", {}, "median"),
            ("fit s", {}, "mean", "fit_seconds"),
            ("µs / query", {}, "median", "choose_us_per_query"),
            ("FK / query", {}, "mean", "fk_per_query"),
            ("K (mean)", {}, "mean", "n_components"),
            ("MSE near a jump", {}, "mean", "mse_near_jump"),
            ("MSE elsewhere", {}, "mean", "mse_smooth"),
            ("share near a jump", {}, "mean", "near_jump_share")]
    return table(title, {**where, "split": "test"}, rows, cols, row_label="method")


def equal_information_claims(where, no_fk, fk, baselines):
    """Claims at equal information, as ``(text, a, b)`` lists for :func:`.tables.claims_table`:

    * no forward kinematics at query time: each TaskMP method of ``no_fk`` (K chosen per trial)
      against each baseline without FK;
    * with forward kinematics: each ``(method, fk per query)`` of ``fk`` against each baseline with
      FK, the budgets named in the claim.
    """
    w = {**where, "split": "test"}
    out = []
    for m in no_fk:
        for b in baselines:
            if not BASELINES[b].uses_fk:
                out.append((f"no FK at query time: {m} below {b}",
                            {**w, "method": selected(m)}, {**w, "method": b}))
    for m, budget in fk:
        for b in baselines:
            if BASELINES[b].uses_fk and BASELINES[b].fk_per_query is not None:
                out.append((f"with FK: {m} ({budget} FK / query) below {b} "
                            f"({BASELINES[b].fk_per_query} FK + Jacobian / query)",
                            {**w, "method": selected(m)}, {**w, "method": b}))
    return out


def claims_tables(task, claims):
    """The claims at equal information on every test point, then split by the near-jump mask."""
    from taskmp_drake.study.tables import claims_table

    if not claims:
        return []
    out = [claims_table(f"{task}: claims at equal information (paired trials, K chosen per trial "
                        "on validation)", claims)]
    for value, part in (("mse_near_jump", "near a jump"), ("mse_smooth", "elsewhere")):
        out.append(claims_table(f"{task}: the same claims on the test points {part} (near a "
                                f"jump: one of the {JUMP_NEIGHBOURS} nearest training demos' "
                                f"postures > {JUMP_RAD:g} rad away)", claims, value=value))
    return out


def floor_rows(cfg):
    """:data:`FLOOR` test rows of a study without floor cells, from the test sets it declares
    (``cfg.dataset_specs()``): one row per (task key, trial); ``[]`` when it declares none."""
    from taskmp_drake.study.data import load_demos

    specs = set(cfg.dataset_specs())
    out = []
    for t in range(cfg.trials):
        seed = cfg.seeds(t)["test_seed"]
        for task in cfg.task_keys():
            if (task, cfg.n_test, seed, "test") not in specs:
                continue
            te = load_demos(task, cfg.n_test, seed, cfg.demo_options())
            rows = E.rows_for(FLOOR, te.task, te.basis, lambda X, W=te.W: W, {"test": te.X}, t,
                              {"fit_seconds": 0.0, "fk_per_query": 0})
            out += [{**{k: v for k, v in r.items() if k != "artefacts"}, "study": cfg.STUDY,
                     "task": task, "trial": t, "test_seed": seed} for r in rows]
    return out


def floor_section(cfg, rows):
    """A summary section with the floor table of every task key of ``rows``."""
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    return {"title": "Representation floor", "text": [],
            "tables": [floor_table(f"{task}: representation floor, test-cycle task MSE of the test "
                                   f"demonstrations' own weights ({cfg.weight_fit} fit)",
                                   {"task": task}) for task in tasks]}
