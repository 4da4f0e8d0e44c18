"""Hyper-parameter selection on validation data.

A study declares its choices (:class:`Choice`): a configuration field (``None`` there means
"select"; a value given by the user fixes it and skips the selection), the field holding the
candidate grid, and the method whose validation error decides. Its selection cells fit the models
on the training set of every trial and evaluate them on that trial's *validation* set only: the
cells are given no test seed, so they cannot read test data.

Rule (:data:`RULE`): for every task and candidate value, the median over trials of the validation
task MSE at each selection K, then the geometric mean over those K; the lowest score wins (ties:
the earlier grid value). A choice with ``after`` is made on the rows at the values already chosen
for those fields (e.g. KNN neighbours at the chosen prior). The grid, the rule and the table of
scores are written to the run folder (``selection.md``, ``selection.json``, ``selection.csv``);
a value chosen at an end of its grid is flagged there (the optimum may lie outside the grid).

Scope: a study whose configuration has ``selection_scope = "per-trial"`` applies the rule to each
trial's validation rows alone, so trial t's final cells use the values trial t chose
(``chosen[param][task][str(t)]``, read with :func:`value`): the intervals over trials then include
the selection's variability. It costs no extra fits (the selection cells are per trial anyway);
each choice is decided on one validation set instead of the median over all trials, so it is
noisier. ``"pooled"`` (and studies without the field) choose one value per task for every trial.
"""

import math
from dataclasses import dataclass

import numpy as np
from taskmp_drake.study.tables import markdown_table

RULE = ("lowest geometric mean over the selection K of the median over trials of the validation "
        "task MSE (ties: the earlier grid value)")


@dataclass(frozen=True)
class Choice:
    """One hyper-parameter chosen on validation data.

    Attributes
    ----------
    param : str
        Configuration field; ``None`` = select, a value = fixed by the user.
    grid : str
        Configuration field holding the candidates.
    method : str
        Result-row method whose validation error decides.
    after : tuple of str
        Params chosen before this one, whose chosen values filter the rows.
    """

    param: str
    grid: str
    method: str
    after: tuple = ()


def candidates(cfg, choice):
    """The values a choice tries: the given value alone, else the grid."""
    given = getattr(cfg, choice.param)
    return [given] if given is not None else list(getattr(cfg, choice.grid))


def value(chosen, param, task, trial):
    """The value of ``param`` for ``task`` that trial ``trial``'s cells use (pooled or per trial)."""
    v = chosen[param][task]
    return v[str(trial)] if isinstance(v, dict) else v


def _validation_only(rows):
    bad = {r.get("split") for r in rows} - {"validation"}
    if bad:
        raise ValueError(f"selection got rows of split(s) {sorted(bad)}; it reads validation only")


def scope_option():
    """The ``selection_scope`` field of a study that selects per trial (default) or pooled."""
    from taskmp_drake.study.config import option

    return option("per-trial", "choose the hyper-parameters on each trial's own validation set "
                  "(per-trial: the intervals include the selection's variability) or once on all "
                  "trials (pooled)", "str", choices=("per-trial", "pooled"))


def per_trial(cfg):
    return getattr(cfg, "selection_scope", "pooled") == "per-trial"


def choose(cfg, choices, rows):
    """Apply :data:`RULE` (per trial when ``cfg.selection_scope == "per-trial"``)."""
    _validation_only(rows)
    if not per_trial(cfg):
        return choose_pooled(cfg, choices, rows)
    chosen, table = {ch.param: {task: {} for task in cfg.tasks} for ch in choices}, []
    for t in sorted({r["trial"] for r in rows}):
        c, tab = choose_pooled(cfg, choices, [r for r in rows if r["trial"] == t])
        for param, per_task in c.items():
            for task, v in per_task.items():
                chosen[param][task][str(t)] = v
        table += [{**row, "trial": t} for row in tab]
    return chosen, table


def choose_pooled(cfg, choices, rows):
    """Apply :data:`RULE` to all trials' rows together; return ``(chosen, table)``.

    Parameters
    ----------
    rows : list of dict
        Validation rows of the selection cells (``split == "validation"``; anything else raises).

    Returns
    -------
    chosen : dict
        ``{param: {task: value}}``.
    table : list of dict
        One row per (param, task, candidate): score, trials, chosen flag.
    """
    _validation_only(rows)
    chosen, table = {}, []
    for ch in choices:
        chosen[ch.param] = {}
        for task in cfg.tasks:
            scores = {}
            for v in candidates(cfg, ch):
                sel = [r for r in rows if r["task"] == task and r["method"] == ch.method
                       and r[ch.param] == v
                       and all(r[a] == chosen[a][task] for a in ch.after)]
                per_k = {}
                for r in sel:
                    per_k.setdefault(r["n_components"], []).append(r["mse"])
                if not per_k:
                    continue
                meds = [float(np.median(x)) for x in per_k.values()]
                score = float(np.exp(np.mean(np.log(np.maximum(meds, 1e-300)))))
                scores[v] = (score, min(len(x) for x in per_k.values()), sorted(per_k))
            if not scores:
                raise ValueError(f"no validation rows for {ch.param} on {task}")
            best = min(scores, key=lambda v: (scores[v][0], candidates(cfg, ch).index(v)))
            chosen[ch.param][task] = best
            edge = at_grid_edge(best, candidates(cfg, ch))
            for v, (score, n, ks) in scores.items():
                table.append({"param": ch.param, "task": task, "value": v, "method": ch.method,
                              "components": ks, "trials": n, "score": score,
                              "chosen": v == best, "at_grid_edge": v == best and edge,
                              "fixed_by_user": getattr(cfg, ch.param) is not None})
    return chosen, table


def at_grid_edge(value, grid):
    """Whether ``value`` is the first or last of a grid of two or more candidates."""
    return len(grid) > 1 and value in (grid[0], grid[-1])


def edge_note(chosen, grids):
    """One markdown line naming the choices made at an end of their grid ('' if none).

    ``chosen``: ``{param: {task: value}}``; ``grids``: ``{param: list}`` (as in ``selection.json``)."""
    edges = []
    for param, per_task in chosen.items():
        by_value = {}
        for task, v in per_task.items():
            per = v if isinstance(v, dict) else {None: v}  # per trial, or one value
            at = [t for t, x in per.items() if at_grid_edge(x, grids.get(param, []))]
            for x in dict.fromkeys(per[t] for t in at):
                n = sum(per[t] == x for t in at)
                by_value.setdefault(x, []).append(
                    task if None in per else f"{task} ({n} of {len(per)} trials)")
        for x, tasks in by_value.items():
            where = ", ".join(tasks) if len(tasks) <= 3 else f"{len(tasks)} of {len(per_task)} units"
            edges.append(f"`{param}` = {x!r} for {where}")
    return ("> Chosen at an end of its grid (the best value may lie outside it): "
            + "; ".join(edges) + ".") if edges else ""


def markdown(cfg, choices, table):
    """The selection table as markdown (for ``selection.md`` and the summary)."""

    lines = [f"Rule: {RULE}.", ""]
    for ch in choices:
        given = getattr(cfg, ch.param)
        lines.append(f"- `{ch.param}`: " + (f"fixed to {given!r} by the user (not selected)"
                     if given is not None else f"grid {candidates(cfg, ch)}, decided by the "
                     f"`{ch.method}` rows" + (f" at the chosen {', '.join(ch.after)}"
                                              if ch.after else "")))
    chosen = {}
    for t in table:
        if t["chosen"]:
            slot = chosen.setdefault(t["param"], {})
            if "trial" in t:
                slot.setdefault(t["task"], {})[str(t["trial"])] = t["value"]
            else:
                slot[t["task"]] = t["value"]
    note = edge_note(chosen, {ch.param: candidates(cfg, ch) for ch in choices})
    if per_trial(cfg):
        lines.append("- scope: each trial chooses on its own validation set (the rows carry "
                     "their trial); its final cells use its own choice")
    if note:
        lines += ["", note]
    lines += ["", markdown_table(
        ["parameter", "task", "value", "at K", "trials", "score (validation MSE)", "chosen"],
        [[t["param"], t["task"], str(t["value"]), " ".join(map(str, t["components"])),
          str(t["trials"]) if "trial" not in t else f"trial {t['trial']}", t["score"],
          "**yes**" if t["chosen"] else ""] for t in table])]
    return "\n".join(lines)


def finite(x):
    return x is not None and math.isfinite(x)


def prior_and_knn_cells(cfg, choices):
    """Selection cells of a study choosing (covariance prior, KNN neighbours): one cell per
    (task, prior on the grid of ``choices[0]``, selection K, trial), on train and validation only;
    each cell evaluates every neighbour count of ``choices[1]``'s grid."""
    out = []
    for task in cfg.tasks:
        for v in candidates(cfg, choices[0]):
            for K in cfg.selection_components:
                for t in range(cfg.trials):
                    out.append({**cfg.cell_params(task, t, K, ("train", "validation")),
                                "model": cfg.model_options(v), "reg_covar": v,
                                "knn_grid": candidates(cfg, choices[1])})
    return out


def with_knn_grid(rows, method, source, train, p, data, info, cache):
    """``rows`` plus the validation rows of the KNN gate over ``source`` for every neighbour count
    of the cell's grid (``p["knn_grid"]``, column ``knn_neighbors``; None on the other rows).

    ``train`` is the cell's (X, W, task, basis); ``cache`` the cell's training error table."""
    from taskmp_drake.gates import fit_gate
    from taskmp_drake.study import evaluate as E
    from taskmp_drake.study.context import gate_config

    Xtr, Wtr, task, basis = train
    for k in p["knn_grid"]:
        gate, _ = fit_gate("knn", source, Xtr, Wtr, gate_config(p, knn_neighbors=k), task, basis,
                           cache)
        for r in E.rows_for(method, task, basis, E.gate_predict(source, gate), data, p["trial"],
                            info):
            rows.append({**r, "knn_neighbors": k})
    for r in rows:
        r.setdefault("knn_neighbors", None)
    return rows
