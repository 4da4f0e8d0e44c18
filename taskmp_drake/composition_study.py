"""Cells, statistics, figure and summary of ``taskmp study composition`` (``study/composition.py``).

Rows: ``mode`` in {single, split, independent} x ``variability`` (independent mode: the
demonstrator models of ``subtask_demos``; the other modes read combined demonstrations,
``variability = "none"``) x ``n_factors`` in {2 (Task1), 3 (Task3)} x demonstrations per
primitive ``n_per_primitive`` x components per factor ``n_components`` x ``method`` (gate) x
``split`` in {train, validation, test} x trial. Equal *total* demonstrations: the single TaskMP
gets ``M n`` combined demonstrations (and ``M K`` components), each independent factor ``n`` of
its own sub-task, the split product ``n`` combined ones shared by its factors.

Protocol: for every (mode, variability, n_factors, n, method) the number of components is chosen
on the *validation* tasks (their own seed), and the test error is reported at that choice only;
"best non-oracle" picks (method, K) jointly on validation among the gates that do not look at
the test-cycle error of the query (``best-pair`` / ``best-expert`` are oracles, ``verified``
checks 5 candidates at the query and is reported beside). Intervals are 95 % percentile
bootstrap intervals over test points (pooled over trials, 2000 resamples, fixed seed); ratios
between modes are paired (the same test tasks for every mode of a trial). Failure rate: the
fraction of test points whose squared task error exceeds ``FAILURE_THRESHOLD`` (0.01 m^2,
i.e. 10 cm).

The configuration ``cfg`` of these functions is a plain dict (``study.composition.Config
.study_dict()``): ``n_factors``, ``sizes``, ``components``, ``variability``, ``modes``,
``trials``, ``n_gate``, ``n_validation``, ``n_test``, ``seed``, ``criterion``, ``model``,
``demos``.
"""

import math
import time

import numpy as np

from taskmp_drake.composition import (COMBINED, METHODS, ORACLE_METHODS, composition_cell,
                                      make_loader, trial_seeds)

FAILURE_THRESHOLD = 0.01
N_BOOTSTRAP = 2000


def variants(cfg):
    """(mode, variability) pairs of a configuration: ``none`` for the modes that read combined
    demonstrations, every demonstrator model for the independent mode."""
    out = [(m, "none") for m in cfg["modes"] if m != "independent"]
    if "independent" in cfg["modes"]:
        out += [("independent", v) for v in cfg["variability"]]
    return out


def make_cells(cfg):
    """Every cell: trial x n_factors x mode(/variability) x size x K."""
    cells = []
    n_max = max(cfg["sizes"])
    for t in range(cfg["trials"]):
        s = trial_seeds(cfg["seed"], t)
        for M in cfg["n_factors"]:
            for mode, var in variants(cfg):
                for n in cfg["sizes"]:
                    for K in cfg["components"]:
                        cells.append({
                            "mode": mode, "n_factors": M, "variability": var, "n": n,
                            "n_max": n_max, "n_components": K, "methods": list(METHODS[mode]),
                            "model": cfg["model"], "criterion": cfg["criterion"],
                            "n_gate": cfg["n_gate"], "n_validation": cfg["n_validation"],
                            "n_test": cfg["n_test"], "seeds": s, "trial": t,
                            "demos": cfg["demos"]})
    return cells


def dataset_requests(cfg):
    """Every (kind, ...) the cells load, de-duplicated: generated in the parent before the sweep."""
    n_max = max(cfg["sizes"])
    out = []
    for t in range(cfg["trials"]):
        s = trial_seeds(cfg["seed"], t)
        for M in cfg["n_factors"]:
            name = COMBINED[M]
            if {"single", "split"} & set(cfg["modes"]) or "independent" in cfg["modes"]:
                out.append(("combined", name, M * n_max, s["combined"]))
            if "independent" in cfg["modes"]:
                for v in cfg["variability"]:
                    out += [("sub", name, m, v, n_max, s["sub"][m]) for m in range(M)]
    return list(dict.fromkeys(out))


def cell(p, cache_dir=None):
    """One cell (:func:`composition.composition_cell`); per-point test errors go to ``artefacts``.

    ``cache_dir`` (the demonstration cache; None: the default) is not a cell parameter.
    """
    rows = composition_cell(p, make_loader(cache_dir, p["demos"]))
    for r in rows:
        errs = r.pop("_errors")
        if r["split"] == "test":
            r["artefacts"] = {"test_errors": np.asarray(errs, dtype=float)}
    return rows


def _test_errors(row):
    art = row.get("artefacts") or {}
    return np.asarray(art["test_errors"] if "test_errors" in art else row["test_errors"], float)


# ------------------------------------------------------------------------------ statistics
def _bootstrap(values, stat=np.mean, n=N_BOOTSTRAP, seed=0):
    values = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(values), size=(n, len(values)))
    b = stat(values[idx], axis=1)
    return float(np.percentile(b, 2.5)), float(np.percentile(b, 97.5))


def _paired_ratio(a, b, n=N_BOOTSTRAP, seed=0):
    """mean(a) / mean(b) with a paired 95 % bootstrap interval over points."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), size=(n, len(a)))
    r = a[idx].mean(1) / b[idx].mean(1)
    return float(a.mean() / b.mean()), float(np.percentile(r, 2.5)), float(np.percentile(r, 97.5))


def _mean(rows, key="mse"):
    return float(np.mean([r[key] for r in rows]))


def select(rows, mode, M, variability, n, methods):
    """(method, K) with the lowest mean validation MSE over trials among ``methods``.

    Returns
    -------
    choice : dict or None
        ``method``, ``n_components``, ``validation_mse``, ``test_mse`` (mean over trials), ``test_errors``
        (per-point, pooled over trials in trial order), ``failure_rate``.
    """
    best = None
    for method in methods:
        for K in sorted({r["n_components"] for r in rows}):
            sel = [r for r in rows if r["mode"] == mode and r["n_factors"] == M
                   and r["variability"] == variability and r["n_per_primitive"] == n
                   and r["method"] == method and r["n_components"] == K]
            val = [r for r in sel if r["split"] == "validation"]
            if not val:
                continue
            v = _mean(val)
            if not math.isfinite(v):
                continue
            if best is None or v < best["validation_mse"]:
                test = sorted((r for r in sel if r["split"] == "test"), key=lambda r: r["trial"])
                errs = np.concatenate([_test_errors(r) for r in test])
                best = {"method": method, "n_components": K, "validation_mse": v,
                        "test_mse": _mean(test), "test_errors": errs,
                        "failure_rate": float(np.mean(errs > FAILURE_THRESHOLD))}
    return best


def _non_oracle(mode, with_verified=False, with_combined=False):
    out = [m for m in METHODS[mode] if m not in ORACLE_METHODS
           and (with_verified or m != "verified") and (with_combined or m != "gaussian+combined")]
    return out


def summarise(cfg, rows):
    """Selected errors per (mode, variability, n_factors, n) and the claim's comparisons."""
    table = []
    for M in cfg["n_factors"]:
        for mode, var in variants(cfg):
            for n in cfg["sizes"]:
                entry = {"n_factors": M, "mode": mode, "variability": var, "n": n}
                entry["best"] = select(rows, mode, M, var, n, _non_oracle(mode))
                entry["verified"] = select(rows, mode, M, var, n, ["verified"]) \
                    if mode != "single" else None
                oracle = "single/best-expert" if mode == "single" else "best-pair"
                entry["oracle"] = select(rows, mode, M, var, n, [oracle])
                if mode == "independent":
                    entry["gaussian+combined"] = select(rows, mode, M, var, n, ["gaussian+combined"])
                table.append(entry)
    return table


def _find(table, M, mode, var, n):
    for e in table:
        if (e["n_factors"], e["mode"], e["variability"], e["n"]) == (M, mode, var, n):
            return e
    return None


def _fmt(v):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v:.3g}"


def summary_markdown(cfg, table):
    """Tables (selected on validation) and the claim's verdicts with intervals."""
    out = ["### Test MSE at the validation-selected (method, K), 95 % bootstrap interval, failure "
           f"rate (task error > {FAILURE_THRESHOLD} m^2)", ""]
    header = "| M | mode | variability | n/primitive | total demos | best non-oracle (K) | test MSE [95 %] | fail | verified | oracle | gaussian+combined |"
    out += [header, "|" + "---|" * 11]
    for e in table:
        b = e["best"]
        if b is None:
            continue
        lo, hi = _bootstrap(b["test_errors"])
        total = e["n"] * (e["n_factors"] if e["mode"] != "split" else 1)
        g = e.get("gaussian+combined")
        out.append(f"| {e['n_factors']} | {e['mode']} | {e['variability']} | {e['n']} | {total} | "
                   f"{b['method']} ({b['n_components']}) | {_fmt(b['test_mse'])} [{_fmt(lo)}, "
                   f"{_fmt(hi)}] | {100 * b['failure_rate']:.0f} % | "
                   f"{_fmt(e['verified']['test_mse']) if e.get('verified') else '—'} | "
                   f"{_fmt(e['oracle']['test_mse']) if e.get('oracle') else '—'} | "
                   f"{_fmt(g['test_mse']) if g else '—'} |")
    out += ["", "### Claims", ""]
    n_top = max(cfg["sizes"])
    for M in cfg["n_factors"]:
        split = _find(table, M, "split", "none", n_top)
        single_all = {n: _find(table, M, "single", "none", n) for n in cfg["sizes"]}
        for var in cfg["variability"] if "independent" in cfg["modes"] else []:
            ind = _find(table, M, "independent", var, n_top)
            if split and ind and split["best"] and ind["best"]:
                r, lo, hi = _paired_ratio(ind["best"]["test_errors"], split["best"]["test_errors"])
                verdict = "met" if hi <= 2 else ("not met" if lo > 2 else "undecided")
                out.append(f"- M = {M}, {var}: independent / split at n = {n_top} per primitive = "
                           f"{r:.3g} [{lo:.3g}, {hi:.3g}] (target <= 2: {verdict})")
            wins = []
            for n in cfg["sizes"]:
                ind_n = _find(table, M, "independent", var, n)
                sg = single_all.get(n)
                if ind_n and sg and ind_n["best"] and sg["best"]:
                    r, lo, hi = _paired_ratio(ind_n["best"]["test_errors"], sg["best"]["test_errors"])
                    wins.append(f"n = {n}: {r:.3g} [{lo:.3g}, {hi:.3g}]")
            if wins:
                out.append(f"  - independent ({var}) / single at equal total demonstrations: "
                           + "; ".join(wins))
        for n in cfg["sizes"]:
            sp, sg = _find(table, M, "split", "none", n), single_all.get(n)
            if sp and sg and sp["best"] and sg["best"]:
                r, lo, hi = _paired_ratio(sp["best"]["test_errors"], sg["best"]["test_errors"])
                out.append(f"- M = {M}, n = {n}: split / single = {r:.3g} [{lo:.3g}, {hi:.3g}] "
                           f"(single has {M}x the demonstrations)")
    return "\n".join(out)


# ------------------------------------------------------------------------------ running
def prepare_datasets(cfg, cache_dir=None, progress=True, n_jobs=1):
    """Generate (or load) every dataset the cells read, in this process; returns seconds."""
    from tqdm.auto import tqdm

    start = time.perf_counter()
    load = make_loader(cache_dir, cfg["demos"], n_jobs=n_jobs)
    for req in tqdm(dataset_requests(cfg), desc="datasets", unit="set", disable=not progress):
        load(*req)
    return time.perf_counter() - start


def _curves(cfg, table, M):
    from taskmp_drake import plotting

    styles = {"single": {"color": plotting.COLOURS["single"], "linestyle": "--", "marker": "s"},
              "split": {"color": "tab:blue", "linestyle": "-", "marker": "o"}}
    var_colours = {"deterministic": "tab:red", "secondary-goal": "tab:green",
                   "nominal-posture": "tab:orange"}
    curves = []
    keys = [(m, "none") for m in cfg["modes"] if m != "independent"]
    if "independent" in cfg["modes"]:
        keys += [("independent", v) for v in cfg["variability"]]
    for mode, var in keys:
        pts = [(e["n"], e["best"]["test_mse"]) for e in table
               if e["n_factors"] == M and e["mode"] == mode and e["variability"] == var and e["best"]]
        if not pts:
            continue
        xs, ys = zip(*sorted(pts))
        label = mode if mode != "independent" else f"independent ({var})"
        style = styles.get(mode) or {"color": var_colours[var], "linestyle": "-", "marker": "^"}
        curves.append({"label": label, "x": np.array(xs, float), "mean": np.array(ys, float),
                       "std": None, "style": style})
    return curves


def figure(cfg, table, run_dir, log):
    """``composition_error_vs_demos.png`` (one panel per number of sub-tasks) and its curves in
    the run logs; returns the figure's path."""
    from taskmp_drake import plotting

    panels = []
    for M in cfg["n_factors"]:
        curves = _curves(cfg, table, M)
        panels.append({"curves": curves, "title": f"{COMBINED[M]}: {M} sub-tasks",
                       "error_bars": False, "xlabel": "demonstrations per primitive"})
        for c in curves:
            log.log_scalars(f"curves/{COMBINED[M]}/{c['label'].replace(' ', '_')}",
                            c["x"].astype(int), c["mean"], timeline="n_per_primitive",
                            names=[c["label"]])
    return plotting.figure_curves(
        run_dir / "composition_error_vs_demos.png", panels,
        title="test MSE (validation-selected gate and K) vs demonstrations per primitive",
        xlabel="demonstrations per primitive")
