"""Shared pieces of study cells: fitting a TaskMP, building registered gates, error rows (and
the optimality rows of conditioned methods, :func:`optimality_rows`).

Errors: every test cycle (predicted w -> q(t_v) -> forward kinematics -> achieved task) reports
the *task* MSE (``mse``: squared error of the task variable summed over its dimensions, averaged
over points -- the thesis's measure) and the *constraint* MSE (``constraint_mse``: the whole via
constraint summed over its rows, for Task1 including both points' distances from x = x_c).
"""

import time

import numpy as np
from taskmp_drake._lazy import LazyModule
from taskmp_drake.evaluation import evaluate, via_postures
from taskmp_drake.optimality import optimality_summary

# estimators load when a cell runs, so the study configuration (--help) stays import-light
G = LazyModule("taskmp_drake.gates")

#: Largest task squared error of a point that counts as solved (``optimality_rows``).
SOLVED_TOL = 1e-10
#: Cell columns that are timings (not part of a row's identity when comparing runs).
TIMING_COLUMNS = ("fit_seconds", "eval_seconds", "choose_seconds", "choose_us_per_query")


def error_row(te, ce):
    row = {"mse": float(np.mean(np.sum(te, axis=1))),
           "constraint_mse": float(np.mean(np.sum(ce, axis=1))), "n_points": int(te.shape[0])}
    for d in range(te.shape[1]):
        row[f"mse_dim{d}"] = float(np.mean(te[:, d]))
    return row


def rows_for(method, task, basis, predict, data, trial, extras=None, n_examples=3):
    """Rows (one per split of ``data``) of one method.

    ``predict(X) -> W`` gives the method's weights; ``data`` maps split -> X. The time of
    ``predict`` on each split is ``choose_seconds`` (for gates: choosing the pair and taking its
    mean) and ``choose_us_per_query`` per point. Trial 0's test row carries ``artefacts``
    (per-point errors, achieved task, example weights) for the run logs.
    """

    rows = []
    for split, X in data.items():
        t0 = time.perf_counter()
        W = predict(X)
        t1 = time.perf_counter()
        ach, te, ce = evaluate(task, basis, W, X)
        row = {"method": method, "split": split, **error_row(te, ce),
               "choose_seconds": t1 - t0, "choose_us_per_query": 1e6 * (t1 - t0) / len(X),
               "eval_seconds": time.perf_counter() - t1}
        if extras:
            row.update(extras)
        if split == "test" and trial == 0:
            row["artefacts"] = {"errors": np.sum(te, axis=1), "achieved": ach,
                                "example_weights": W[:n_examples]}
        rows.append(row)
    return rows


def fit_taskmp(model_options, n_components, seed, X, W):
    t0 = time.perf_counter()
    from taskmp_drake.taskmp import TaskMP

    model = TaskMP(n_components=n_components, random_state=seed, **model_options).fit(X, W)
    return model, fit_info(model, time.perf_counter() - t0)


def fit_info(model, seconds):
    return {"fit_seconds": seconds, "n_iter": int(getattr(model, "n_iter_", -1)),
            "converged": bool(getattr(model, "converged_", False)),
            "n_components_fitted": int(getattr(model, "n_components_", -1))}


def gate_predict(source, gate):
    src = G.as_expert_source(source)
    return lambda X: src.pair_means(X, np.asarray(gate.choose(X)))


def optimality_rows(method, task, basis, predict, data, refs, extras, solved_tol=SOLVED_TOL):
    """Rows of one method on every split: errors, optimality against the reference (where one
    exists), microseconds (wall and this process's CPU) and FK evaluations per query.

    ``predict(X)`` -> (W (n, dw), fk (n,) FK evaluations per point) or (W, fk, q_v): a method
    whose trajectory is ``s(t) q_v`` (local IK, the full solver) is scored at its own via
    posture, not at the basis fit's. ``refs`` maps a split to its reference DemoSet (the
    combined task's optimal demonstrations at the same points; ``cost_ratio_*`` and
    ``branch_ok``, :func:`taskmp_drake.optimality.optimality_summary`); ``solved`` is the share
    of points with task squared error <= ``solved_tol``."""
    rows = []
    for split, X in data.items():
        t0, c0 = time.perf_counter(), time.process_time()
        W, fk, *q = predict(X)
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        q = q[0] if q else via_postures(task, basis, W)
        achieved = task.achieved(q)
        te, ce = (X - achieved) ** 2, task.constraint_error(q, X)
        per_point = te.sum(axis=1)
        row = {"method": method, "split": split, **error_row(te, ce),
               "median_se": float(np.median(per_point)),
               "solved": float(np.mean(per_point <= solved_tol)),
               "us_per_query": 1e6 * seconds / len(X), "cpu_us_per_query": 1e6 * cpu / len(X),
               "fk_per_query": float(np.mean(fk)),
               **extras}
        ref = refs.get(split)
        if ref is not None:
            row.update(optimality_summary(basis, W, q, ref.W, ref.q_v, task.n_links))
        rows.append(row)
    return rows
