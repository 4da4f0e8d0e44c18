"""Run a study: folder, lock, configuration, selection, data, sweep, CSV, logs, summary.

The runner knows no study by name: it reads everything from the study's module (see the package
docstring for the interface) through :func:`taskmp_drake.study.get`.
"""

import csv
import io
import json
import time
import warnings
from functools import partial
from pathlib import Path

from taskmp_drake import __version__
from taskmp_drake._paths import git_commit
from taskmp_drake.fileio import FolderLock, atomic_write, check_writable_dir
from taskmp_drake.study import baselines, config as C, data, logs, selection, tables
from taskmp_drake.runlog import RunLog
from taskmp_drake.study.context import RunContext
from taskmp_drake.study.registry import CELL_FUNCTIONS, get
from taskmp_drake.sweep import Cell, connect, read_store, run_sweep


def config_hash(cfg):
    return C.config_hash(cfg.to_json())


def default_run_id(cfg):
    """``<preset>-<sha256[:8]>``: the same command maps to the same run folder (resume)."""
    return f"{cfg.preset}-{config_hash(cfg)[:8]}"


def check_output_dir(out):
    """Create ``out`` if needed and check it is a writable folder (ValueError otherwise)."""
    return check_writable_dir(out)


def check_run_id(run_id):
    if not isinstance(run_id, str) or not run_id or "/" in run_id or run_id in (".", "..") \
            or run_id.startswith("."):
        raise ValueError(f"run id must be a non-empty folder name without '/' or a leading '.', "
                         f"got {run_id!r}")
    return run_id


def check_scheduler(scheduler, connect_timeout=5.0):
    """Contact a Dask scheduler address once (before any work).

    Raises :class:`~taskmp_drake.study.config.ConfigError` (field ``scheduler``) for a bad
    address, a missing ``distributed`` package or an unreachable scheduler.
    """
    if scheduler is None:
        return
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise C.ConfigError("scheduler", "running on Dask needs the 'distributed' package "
                                         "(pip install distributed)") from None
    if scheduler == "local":
        return

    if not isinstance(scheduler, str) or "://" not in scheduler:
        raise C.ConfigError("scheduler", f"expected an address like 'tcp://host:8786' or "
                                         f"'local', got {scheduler!r}")
    try:
        parts = connect(scheduler, 1, connect_timeout)
    except (ConnectionError, OSError, TimeoutError, ImportError) as exc:
        raise C.ConfigError("scheduler", str(exc).splitlines()[0]) from None
    for close in parts[-1]:
        close()


def call_cell(kind, study, run, p):
    """Run one cell of ``study`` in this process: ``kind`` "cell" (``CELL_FUNCTIONS``) or
    "selection" (the module's ``selection_cell``), called ``fn(p, run=run)`` with the run context
    ``run`` (a :class:`~taskmp_drake.study.context.RunContext`)."""
    if not isinstance(run, RunContext):
        raise TypeError(f"expected a RunContext, got {type(run).__name__}")
    fn = CELL_FUNCTIONS[study] if kind == "cell" else get(study).selection_cell
    return fn(p, run=run)


def run_dir_of(cfg, out="logs", run_id=None):
    return Path(out) / cfg.STUDY / check_run_id(default_run_id(cfg) if run_id is None else run_id)


def write_config(cfg, run_dir):
    """Write ``config.json`` (or check the one there); the caller holds the folder's lock.

    Refuses a folder of another configuration, and an empty or corrupt ``config.json`` with
    advice that keeps the finished cells.
    """
    path = run_dir / "config.json"
    want = cfg.to_json()
    if path.exists():
        try:
            old = json.loads(path.read_text())
            if not isinstance(old, dict):
                raise ValueError("not an object")
        except ValueError:
            n = 0
            store = run_dir / "cells.jsonl"
            if store.exists():
                n = sum(1 for line in store.read_bytes().split(b"\n") if line.strip())
            raise ValueError(
                f"{path} is empty or not valid JSON; the {n} finished cell(s) in cells.jsonl are "
                "kept: restore config.json (from a backup or by rerunning with --run-id NEW and "
                "copying that run's config.json here if the options are the same), or start a "
                "new run with another --run-id") from None
        if old != want:
            raise ValueError(f"{str(run_dir)!r} holds a run of a different configuration; pass "
                             "another --run-id to start a new run (this folder is left as it is)")
        return path
    atomic_write(path, json.dumps(want, indent=2, sort_keys=True) + "\n")
    return path


def code_identity():
    """The code computing cells now: ``taskmp_drake <version>`` plus the git commit in a checkout."""
    commit = git_commit()
    return f"taskmp_drake {__version__}" + ("" if commit is None else f" @ {commit[:12]}")


#: The identity recorded for cells a folder held before it had a ``code.json``.
UNKNOWN_CODE = "unknown (cells computed before code.json was kept)"


def record_code(run_dir, computes=True, now=None):
    """Every code identity that computed cells of ``run_dir`` (``code.json``), with this
    invocation's (``now``, default :func:`code_identity`) appended when it ``computes`` (a
    ``--report-only`` run computes nothing).

    Finished cells are resumed by their parameters only, so a folder whose cells were computed by
    other code would silently mix results: the caller warns about it and the summary lists every
    identity (start a new ``--run-id`` to recompute everything with the current code).
    """
    path = run_dir / "code.json"
    store = run_dir / "cells.jsonl"
    seen = [UNKNOWN_CODE] if not path.exists() and store.exists() and store.stat().st_size else []
    if path.exists():
        try:
            seen = json.loads(path.read_text())
            if not (isinstance(seen, list) and all(isinstance(x, str) for x in seen)):
                raise ValueError("not a list of strings")
        except ValueError as exc:
            raise ValueError(f"{path} is not valid ({exc}); delete it to continue (it only "
                             "records which code computed the cells)") from None
    now = code_identity() if now is None else now
    if computes and now not in seen:
        seen = seen + [now]
        atomic_write(path, json.dumps(seen, indent=1) + "\n")
    return seen


def prepare_run_dir(cfg, out="logs", run_id=None):
    """``<out>/<study>/<run-id>/`` with ``config.json`` (taking and releasing the folder lock)."""
    run_dir = check_output_dir(run_dir_of(cfg, check_output_dir(out), run_id))
    with FolderLock(run_dir):
        write_config(cfg, run_dir)
    return run_dir


def csv_text(rows):
    """CSV of rows (dicts); columns are all keys in first-seen order, lists/dicts as JSON."""
    columns = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(columns)
    for r in rows:
        w.writerow(["" if r.get(c) is None else json.dumps(r[c]) if isinstance(r.get(c), (list, dict))
                    else r[c] for c in columns])
    return buf.getvalue()


def _chosen_fixed(cfg, choices):
    return {ch.param: {t: getattr(cfg, ch.param) for t in cfg.tasks} for ch in choices}


def run_context(cache_dir=None, n_jobs=None):
    """The :class:`~taskmp_drake.study.context.RunContext` of a run: ``cache_dir`` resolved to an
    absolute folder (None: the demos default)."""
    return RunContext(cache_dir=None if cache_dir is None else str(Path(cache_dir).resolve()),
                      n_jobs=n_jobs)


def run(cfg, out="logs", run_id=None, n_jobs=None, scheduler=None, progress=False,
        connect_timeout=5.0, cache_dir=None, report_only=False):
    """Run (or resume) a study and write every artefact of its run folder.

    Parameters
    ----------
    cfg : StudyConfig
        From :func:`taskmp_drake.study.make_config`.
    out : str or Path
        Root of the run folders (default ``logs``).
    run_id : str, optional
        Default ``<preset>-<config hash>`` (so the same command resumes the same run).
    n_jobs, scheduler, progress, connect_timeout
        As :func:`taskmp_drake.sweep.run_sweep`.
    cache_dir : str or Path, optional
        Demonstration cache (default ``$TASKMP_CACHE_DIR`` or ``logs/cache``); not part of the
        run's identity. It reaches the cells in their :class:`~.context.RunContext`.
    report_only : bool
        Compute nothing: write ``results.csv``, the figures and ``summary.md`` from the cells
        finished so far (an interrupted run; needs its finished selection). The summary says how
        many cells it holds.

    Returns
    -------
    result : dict
        ``run_dir``, ``rows`` (with artefacts), ``chosen``, ``n_cells``, ``n_computed``,
        ``seconds``, ``data_seconds``, ``files``.
    """

    start = time.perf_counter()
    module = get(cfg.STUDY)
    check_scheduler(scheduler, connect_timeout)
    ctx = run_context(cache_dir, n_jobs)
    run_dir = check_output_dir(run_dir_of(cfg, check_output_dir(out), run_id))
    # the folder lock guards every store in the folder: the stores take no lock of their own
    sweep = dict(n_jobs=n_jobs, scheduler=scheduler, progress=progress,
                 connect_timeout=connect_timeout, lock=False)
    with FolderLock(run_dir):  # held for the whole run, before anything in the folder is touched
        write_config(cfg, run_dir)
        codes = _record_code(run_dir, report_only)
        sel = _selection_phase(cfg, module, run_dir, ctx, sweep, progress, report_only)
        final = _final_phase(cfg, module, run_dir, ctx, sel["chosen"], sweep, progress,
                             report_only)
        seconds = time.perf_counter() - start
        cells, sections = final["cells"], final["sections"]
        specs = [t for s in sections for t in s["tables"]]
        atomic_write(run_dir / "tables.json", json.dumps(specs, indent=1) + "\n")
        atomic_write(run_dir / "summary.md", summary(
            cfg, run_dir, sections, final["table"], sel["md"], sel["chosen"], seconds,
            sel["data_seconds"] + final["data_seconds"], len(cells), len(final["computed"]),
            final["n_done"], codes))
    return {"run_dir": run_dir, "rows": final["rows"], "chosen": sel["chosen"],
            "n_cells": len(cells), "n_computed": len(final["computed"]), "seconds": seconds,
            "data_seconds": sel["data_seconds"] + final["data_seconds"],
            "files": sorted(p.name for p in run_dir.iterdir())}


def _record_code(run_dir, report_only):
    """:func:`record_code`, warning when finished cells were computed by other code."""
    now = code_identity()
    codes = record_code(run_dir, computes=not report_only, now=now)
    others = [c for c in codes if c != now]
    if others and not report_only:
        warnings.warn(f"{run_dir}: finished cells were computed by other code "
                      f"({', '.join(others)}) than this invocation ({now}); they are "
                      "resumed as they are -- pass another --run-id to recompute everything",
                      stacklevel=3)
    return codes


def _selection_phase(cfg, module, run_dir, ctx, sweep, progress, report_only):
    """Selection on validation data (no test seed reaches these cells): the chosen values, the
    selection's markdown and the seconds spent preparing train and validation sets."""
    choices = module.CHOICES
    data_seconds = 0.0 if report_only else data.prepare(cfg, ctx.cache_dir, progress,
                                                          ctx.n_jobs, ("train", "validation"))
    if report_only:
        path = run_dir / "selection.json"
        if not path.exists():
            raise ValueError(f"{run_dir} has no finished selection (selection.json): nothing "
                             "to report; run without --report-only")
        saved = json.loads(path.read_text())
        chosen, sel_table = saved["chosen"], saved["table"]
    elif all(getattr(cfg, ch.param) is not None for ch in choices):
        chosen, sel_table = _chosen_fixed(cfg, choices), []
    else:
        sel_rows = run_sweep(partial(call_cell, "selection", cfg.STUDY, ctx),
                             module.selection_cells(cfg, run=ctx),
                             run_dir / "selection.jsonl", **sweep)
        sel_rows = logs.strip_artefacts(sel_rows)
        chosen, sel_table = selection.choose(cfg, choices, sel_rows)
        atomic_write(run_dir / "selection.csv", csv_text(sel_rows))
    sel_md = selection.markdown(cfg, choices, sel_table) if sel_table else \
        "Every selected hyper-parameter was given: " + ", ".join(
            f"`{ch.param}` = {getattr(cfg, ch.param)!r}" for ch in choices)
    if not report_only:
        atomic_write(run_dir / "selection.json", json.dumps(
            {"rule": selection.RULE, "grids": {ch.param: selection.candidates(cfg, ch)
                                               for ch in choices},
             "chosen": chosen, "table": sel_table}, indent=2, sort_keys=True) + "\n")
        atomic_write(run_dir / "selection.md", f"# Selection on validation data\n\n{sel_md}\n")
    return {"chosen": chosen, "md": sel_md, "data_seconds": data_seconds}


def _final_phase(cfg, module, run_dir, ctx, chosen, sweep, progress, report_only):
    """The final cells (train, validation, test), their log, ``results.csv`` and the study's
    report (figures and sections)."""
    data_seconds = 0.0 if report_only else data.prepare(cfg, ctx.cache_dir, progress,
                                                          ctx.n_jobs, ("test",))
    cells = module.cells(cfg, chosen, run=ctx)
    store = run_dir / "cells.jsonl"
    finished = read_store(store)
    computed = []
    with RunLog(run_dir, f"{cfg.STUDY}-{run_dir.name}") as log:
        log.log_json("/config", cfg.to_json())
        for rec in finished.values():  # cells of earlier runs go to the new log first
            logs.cell(log, [{**rec["params"], **r} for r in rec["rows"]])

        def on_result(cell, rows):
            computed.append(cell.key)
            logs.cell(log, rows)

        if report_only:
            keys = [Cell(c).key for c in cells]
            rows = [{**finished[k]["params"], **r} for k in keys if k in finished
                    for r in finished[k]["rows"]]
        else:
            rows = run_sweep(partial(call_cell, "cell", cfg.STUDY, ctx), cells, store,
                             on_result=on_result, **sweep)
        rows, floor = _derived_and_floor(cfg, module, cells, rows, log)
        table = logs.strip_artefacts(rows)
        atomic_write(run_dir / "results.csv", csv_text(table))
        _figures, sections = module.report(cfg, run_dir, rows, log, run=ctx)
        if floor:
            sections = sections + [baselines.floor_section(cfg, floor)]
    n_done = len(cells) if not report_only else sum(Cell(c).key in finished for c in cells)
    return {"cells": cells, "rows": rows, "table": table, "sections": sections,
            "computed": computed, "n_done": n_done, "data_seconds": data_seconds}


def _derived_and_floor(cfg, module, cells, rows, log):
    """The rows plus those a study derives from its cells (e.g. the K chosen per trial on
    validation) and the representation floor's (from its floor cells, else -- a study without
    them -- from the test sets it declares); returns (rows, floor rows)."""
    derived = getattr(module, "derived_rows", None)
    if derived is not None:
        extra = derived(cfg, rows)
        logs.cell(log, extra)
        rows = rows + extra
    floor = [] if any(c.get("baseline") == baselines.FLOOR for c in cells) \
        else baselines.floor_rows(cfg)
    if floor:
        logs.cell(log, floor)
        rows = rows + floor
    return rows, floor


def summary(cfg, run_dir, sections, rows, sel_md, chosen, seconds, data_seconds, n_cells,
            n_computed, n_done=None, codes=()):
    """summary.md: configuration, seeds, selection, wall time, then every table of the study.

    ``codes``: the code identities that computed the folder's cells (:func:`record_code`)."""
    seeds = cfg.seed_lists()
    lines = [f"# {cfg.STUDY} study — run `{run_dir.name}`", "",
             f"Preset `{cfg.preset}`: {cfg.n_train} training / {cfg.n_validation} validation / "
             f"{cfg.n_test} test points, {cfg.trials} trial(s), components {cfg.components}, base "
             f"seed {cfg.seed}, config sha256 {config_hash(cfg)[:12]}.",
             f"Seeds (disjoint): train {_short(seeds['train'])}, validation "
             f"{_short(seeds['validation'])}, test {_short(seeds['test'])}. Test data is read "
             "only by the final cells.",
             f"Wall time of this invocation: {seconds:.1f} s (datasets prepared before the cells "
             f"{data_seconds:.1f} s, demonstrations a study generates inside its cells count as "
             f"cell time; shared machine); {n_computed} of {n_cells} final cells computed now, the rest "
             "resumed from `cells.jsonl`.",
             f"Chosen on validation data: {json.dumps(chosen, sort_keys=True)}.",
             "Code: " + "; ".join(f"`{c}`" for c in codes)
             + " (every code that computed cells of this folder, `code.json`)."]
    if n_done is not None and n_done < n_cells:
        lines.append(f"> Interrupted run: {n_done} of {n_cells} final cells finished; the tables "
                     "hold only their trials (cells not run are missing, not zero).")
    lines += [
             "", "MSE = squared task-variable error summed over its dimensions, averaged over points "
             "(the thesis's measure). Each table names its split; every number is rebuilt from "
             "`results.csv` by the spec of the same title in `tables.json`. Statistics over "
             "trials: mean, median, 95 % percentile-bootstrap interval of the mean, failure rate "
             "= share of trials above 10x the cell's median. Claims compare paired trials by the "
             "geometric mean of the error ratio: *holds* / *fails* when its 95 % interval "
             "excludes 1, else *not resolved*. Lines starting \"Thesis:\" are the thesis's.",
             "", "## Selection on validation data", "", sel_md, ""]
    for s in sections:
        lines += [f"## {s['title']}", ""]
        for t in s.get("text", []):
            lines += [t, ""]
        for t in s["tables"]:
            lines += [tables.render(t, rows), ""]
    figures = sorted(Path(run_dir).glob("*.png"))
    if figures:  # embedded, so the summary reads on its own
        lines += ["## Figures", ""] + [f"![{f.stem}]({f.name})" for f in figures] + [""]
    lines += ["Files: `results.csv` (one row per cell × method × split), `config.json`, "
              "`selection.{md,json,csv}`, `cells.jsonl` (resumable store), `tables.json`, PNG "
              "figures, `run.rrd` (`rerun run.rrd`), `run.mcap` (`taskmp logs <run folder>`, `--topic T` for one topic).", ""]
    return "\n".join(lines)


def _short(xs):
    return str(xs) if len(xs) <= 4 else f"[{xs[0]}, {xs[1]}, …, {xs[-1]}]"
