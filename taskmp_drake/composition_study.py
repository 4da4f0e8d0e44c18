"""``taskmp study composition``: separately trained TaskMPs composed, against split and single.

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

Run folder ``<out>/composition/<run-id>/``: ``config.json``, ``cells.jsonl`` (resumable),
``results.csv`` (columns ``mode``, ``n_factors``, ``variability``, ``method``, ``split``, ``mse``
and every cell parameter), ``composition_error_vs_demos.png``, ``run.rrd``, ``run.mcap``,
``summary.md``.
"""

import copy
import hashlib
import json
import math
import time
from pathlib import Path

import numpy as np

from taskmp_drake.composition import COMBINED, METHODS, ORACLE_METHODS, MODES, composition_cell, make_loader, trial_seeds
from taskmp_drake.subtask_demos import VARIABILITY

FAILURE_THRESHOLD = 0.01
N_BOOTSTRAP = 2000

#: TaskMP options of every model: the studies' setting (standardised x and w, relative prior
#: 3e-2, see the combination study).
MODEL = {"ridge": 1e-6, "reg_covar": 3e-2, "standardize": True, "tol": 1e-5, "max_iter": 200,
         "n_init": 1}

PRESETS = {
    "full": {"n_factors": [2, 3], "sizes": [50, 100, 200, 500], "components": [2, 3, 4, 5],
             "variability": list(VARIABILITY), "modes": list(MODES), "trials": 5,
             "n_gate": 500, "n_validation": 100, "n_test": 100},
    "quick": {"n_factors": [2, 3], "sizes": [25, 50], "components": [2, 3],
              "variability": list(VARIABILITY), "modes": list(MODES), "trials": 1,
              "n_gate": 100, "n_validation": 30, "n_test": 40},
}
DEMOS = {"n_basis": 10, "n_times": 100}


# ------------------------------------------------------------------------------ configuration
def _ints(name, v, minimum=1):
    if not isinstance(v, (list, tuple)) or not v:
        raise TypeError(f"{name} must be a non-empty list of integers, got {v!r}")
    for x in v:
        if isinstance(x, bool) or not isinstance(x, (int, np.integer)) or x < minimum:
            raise ValueError(f"{name} must hold integers >= {minimum}, got {x!r}")
    if len(set(v)) != len(v):
        raise ValueError(f"{name} has duplicates: {list(v)}")
    return sorted(int(x) for x in v)


def make_config(quick=False, seed=0, cache_dir=None, **overrides):
    """Validated configuration (JSON-able) from a preset plus overrides (any preset key, ``model``)."""
    if not isinstance(quick, bool):
        raise TypeError(f"quick must be a bool, got {quick!r}")
    cfg = copy.deepcopy(PRESETS["quick" if quick else "full"])
    cfg["model"] = dict(MODEL)
    cfg["demos"] = dict(DEMOS)
    cfg["criterion"] = "constraint"
    for k, v in overrides.items():
        if v is None:
            continue
        if k not in cfg:
            raise ValueError(f"unknown option {k!r} for the composition study; known: {sorted(cfg)}")
        if k == "model":
            unknown = set(v) - set(MODEL)
            if unknown:
                raise ValueError(f"unknown model option(s) {sorted(unknown)}")
            cfg[k].update(v)
        else:
            cfg[k] = v
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    cfg.update(study="composition", preset="quick" if quick else "full", seed=int(seed),
               cache_dir=None if cache_dir is None else str(Path(cache_dir).resolve()))
    return validate_config(cfg)


def validate_config(cfg):
    """Check a configuration; return it normalised (plain JSON)."""
    cfg["n_factors"] = _ints("n_factors", cfg["n_factors"])
    bad = [m for m in cfg["n_factors"] if m not in COMBINED]
    if bad:
        raise ValueError(f"n_factors must be among {sorted(COMBINED)}, got {bad}")
    cfg["sizes"] = _ints("sizes", cfg["sizes"], minimum=2)
    cfg["components"] = _ints("components", cfg["components"])
    for key in ("trials", "n_gate", "n_validation", "n_test"):
        v = cfg[key]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{key} must be a positive integer, got {v!r}")
    for v in cfg["variability"]:
        if v not in VARIABILITY:
            raise ValueError(f"unknown variability {v!r}; expected some of {VARIABILITY}")
    for m in cfg["modes"]:
        if m not in MODES:
            raise ValueError(f"unknown mode {m!r}; expected some of {MODES}")
    if max(cfg["components"]) > min(cfg["sizes"]):
        raise ValueError(f"components up to {max(cfg['components'])} exceed the smallest training "
                         f"set ({min(cfg['sizes'])} demonstrations per primitive)")
    if cfg["criterion"] not in ("constraint", "task"):
        raise ValueError(f"criterion must be 'constraint' or 'task', got {cfg['criterion']!r}")
    return json.loads(json.dumps(cfg))


def config_hash(cfg):
    ident = {k: v for k, v in cfg.items() if k != "cache_dir"}
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()


def make_cells(cfg):
    """Every cell: trial x n_factors x mode(/variability) x size x K."""
    cells = []
    n_max = max(cfg["sizes"])
    for t in range(cfg["trials"]):
        s = trial_seeds(cfg["seed"], t)
        for M in cfg["n_factors"]:
            variants = [(m, "none") for m in cfg["modes"] if m != "independent"]
            if "independent" in cfg["modes"]:
                variants += [("independent", v) for v in cfg["variability"]]
            for mode, var in variants:
                for n in cfg["sizes"]:
                    for K in cfg["components"]:
                        cells.append({
                            "mode": mode, "n_factors": M, "variability": var, "n": n,
                            "n_max": n_max, "n_components": K, "methods": list(METHODS[mode]),
                            "model": cfg["model"], "criterion": cfg["criterion"],
                            "n_gate": cfg["n_gate"], "n_validation": cfg["n_validation"],
                            "n_test": cfg["n_test"], "seeds": s, "trial": t,
                            "demos": cfg["demos"], "cache_dir": cfg["cache_dir"]})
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


def cell(p):
    """Sweep entry point (module level, picklable): :func:`composition.composition_cell`."""
    rows = composition_cell(p, make_loader(p["cache_dir"], p["demos"]))
    for r in rows:
        errs = r.pop("_errors")
        if r["split"] == "test":
            r["test_errors"] = np.asarray(errs, dtype=float)
    return rows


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
                errs = np.concatenate([np.asarray(r["test_errors"], float) for r in test])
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
        variants = [(m, "none") for m in cfg["modes"] if m != "independent"]
        if "independent" in cfg["modes"]:
            variants += [("independent", v) for v in cfg["variability"]]
        for mode, var in variants:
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
def prepare_datasets(cfg, progress=True, n_jobs=1):
    """Generate (or load) every dataset the cells read, in this process; returns seconds."""
    from tqdm.auto import tqdm

    start = time.perf_counter()
    load = make_loader(cfg["cache_dir"], cfg["demos"], n_jobs=n_jobs)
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


def run_study(cfg, out="logs", run_id=None, n_jobs=1, progress=True):
    """Run (or resume) the composition study; write every artefact of its run folder.

    Returns
    -------
    result : dict
        ``run_dir``, ``rows``, ``table`` (from :func:`summarise`), ``seconds``, ``files``.
    """
    from taskmp_drake import plotting
    from taskmp_drake.fileio import FolderLock, atomic_write
    from taskmp_drake.runlog import RunLog
    from taskmp_drake.sweep import run_sweep, write_csv

    start = time.perf_counter()
    cfg = validate_config(dict(cfg))
    run_id = run_id or f"{cfg['preset']}-{config_hash(cfg)[:8]}"
    run_dir = Path(out) / "composition" / run_id
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg_path = run_dir / "config.json"
    ident = {k: v for k, v in cfg.items() if k != "cache_dir"}
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        if {k: v for k, v in old.items() if k != "cache_dir"} != ident:
            raise ValueError(f"{str(run_dir)!r} holds a run of a different configuration; pass "
                             "another run id")
    atomic_write(cfg_path, json.dumps(cfg, indent=2, sort_keys=True) + "\n")
    data_seconds = prepare_datasets(cfg, progress=progress)
    # one run per folder: a second one is refused before it touches the logs or the store
    with FolderLock(run_dir), RunLog(run_dir, f"composition-{run_dir.name}") as log:
        log.log_json("/config", cfg)

        def on_result(_cell, rows):
            for r in rows:
                log.log_json("/results", {k: v for k, v in r.items()
                                          if not isinstance(v, (dict, list, np.ndarray))})

        rows = run_sweep(cell, make_cells(cfg), run_dir / "cells.jsonl", n_jobs=n_jobs,
                         progress=progress, on_result=on_result)
        first = ("mode", "n_factors", "variability", "method", "split", "mse", "constraint_mse",
                 "n_per_primitive", "n_total_demos", "n_components", "trial")
        skip = ("test_errors", "seeds", "methods", "model", "demos", "n", "cache_dir")
        flat = [{**{k: r.get(k) for k in first},
                 **{k: v for k, v in r.items() if k not in skip and k not in first}} for r in rows]
        write_csv(flat, run_dir / "results.csv")
        table = summarise(cfg, rows)
        panels = []
        for M in cfg["n_factors"]:
            curves = _curves(cfg, table, M)
            panels.append({"curves": curves, "title": f"{COMBINED[M]}: {M} sub-tasks",
                           "error_bars": False, "xlabel": "demonstrations per primitive"})
            for c in curves:
                log.log_scalars(f"curves/{COMBINED[M]}/{c['label'].replace(' ', '_')}",
                                c["x"].astype(int), c["mean"], timeline="n_per_primitive",
                                names=[c["label"]])
        plotting.figure_curves(run_dir / "composition_error_vs_demos.png", panels,
                               title="test MSE (validation-selected gate and K) vs demonstrations "
                                     "per primitive", xlabel="demonstrations per primitive")
        body = summary_markdown(cfg, table)
        log.log_json("/summary", {"markdown": body})
    seconds = time.perf_counter() - start
    lines = [f"# composition study — run `{run_dir.name}`", "",
             f"Preset `{cfg['preset']}`, {cfg['trials']} trial(s), sizes {cfg['sizes']}, components "
             f"{cfg['components']}, seed {cfg['seed']}, config sha256 {config_hash(cfg)[:12]}.",
             f"Wall time {seconds:.1f} s (datasets {data_seconds:.1f} s), shared machine.", "",
             "MSE: squared task-variable error summed over its dimensions, mean over test points. "
             "Gates labelled by the `" + cfg["criterion"] + "` error at sampled combined tasks.",
             "", body, ""]
    atomic_write(run_dir / "summary.md", "\n".join(lines))
    return {"run_dir": run_dir, "rows": rows, "table": table, "seconds": seconds,
            "files": sorted(p.name for p in run_dir.iterdir())}
