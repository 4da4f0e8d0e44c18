"""Studies of Sec. 6 of the thesis: configurations, selection, sweeps, tables, logs, summaries.

Studies (``taskmp study NAME``, ``studies/NAME.py``):

* ``single`` -- one TaskMP, error vs number of components on Task1 and Task2 (Fig. 13, 14);
* ``combination`` -- product of two TaskMPs on Task1 with every registered gate, against a single
  TaskMP and gmr (Fig. 15, 16), and the "fewer components, less data" size sweep;
* ``expert-learning`` -- the learned product of mixtures vs its initialisation (Fig. 17, 18);
* ``composition`` -- separately trained TaskMPs composed (independent mode) against split training
  and a single TaskMP at equal total demonstrations, on 2 and 3 sub-tasks (issue 11).

Protocol. Every trial has three disjoint splits -- train, validation, test -- from their own seeds
(``config.StudyConfig``), recorded in ``config.json`` as ``"seeds": {"train": [...],
"validation": [...], "test": [...]}``. Hyper-parameters a study does not fix (``None`` in its
configuration: the covariance prior, KNN neighbours) are chosen on validation data by the rule
of :mod:`.selection`; the cells doing so get no test seed. Test data is read only by the final
cells. Every reported number is a statistic over trials (:mod:`.stats`); every table of
``summary.md`` is a spec in ``tables.json`` that rebuilds it from ``results.csv``.

Each run writes ``<out>/<study>/<run-id>/`` (the run id defaults to ``<preset>-<sha256[:8]>`` of
the configuration; the demonstration cache is not part of it), guarded for its whole life by one
``fileio.FolderLock``: ``config.json``, ``selection.{md,json,csv}``, ``selection.jsonl`` and
``cells.jsonl`` (resumable stores), ``results.csv`` (``split`` in train / validation / test),
``tables.json``, figures, ``run.rrd``, ``run.mcap`` and ``summary.md``.

Adding a study = one module + one entry in :data:`.registry.STUDIES`. The module provides:

``NAME``                    the study's name
``Config``                  a dataclass subclass of :class:`.config.StudyConfig` (fields declared
                            with :func:`.config.option`; the CLI is generated from them), and a
                            preset file ``presets/<name>.json`` (``{"full": {}, "quick": {...}}``)
``CHOICES``                 tuple of :class:`.selection.Choice` (may be empty)
``selection_cells(cfg, run)``  cells fitting on train and evaluating on validation only
``selection_cell(p, run)``  -> rows with ``split = "validation"``
``cells(cfg, chosen, run)``  the final cells, with the chosen hyper-parameters
``cell(p, run)``            -> rows (one per method x split)
``report(cfg, run_dir, rows, log, run)``  -> (figures, sections); a section is ``{"title",
                            "text": [...], "tables": [spec, ...]}`` with specs from :mod:`.tables`

The runner calls every one of them with ``run=`` the run's
:class:`~.context.RunContext` (demonstration cache folder, jobs; ``None`` when called directly:
the demos default folder); a cell's data come from ``data.cell_data(p, splits, run)``.

Gates come from ``taskmp_drake.gates.GATES`` and tasks from ``taskmp_drake.tasks.TASKS`` (plus
the range variants of :mod:`.data`): adding one is one registry entry.
"""
from taskmp_drake.study.config import NOT_GIVEN, ConfigError
from taskmp_drake.study.registry import CELL_FUNCTIONS, STUDIES, get, make_config

# The runner, data and evaluation modules (demonstrations, estimators, logs) load on first use,
# so that reading configurations -- ``taskmp study --help`` -- imports none of them.
_LAZY = {"TIMING_COLUMNS": "taskmp_drake.study.evaluate",
         **{name: "taskmp_drake.study.runner" for name in
            ("check_output_dir", "config_hash", "default_run_id", "prepare_run_dir", "run")}}


def __getattr__(name):
    if name in _LAZY:
        from importlib import import_module

        value = getattr(import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def run_study(cfg, **kwargs):
    """Run (or resume) a study; see :func:`.runner.run`."""
    from taskmp_drake.study.runner import run

    return run(cfg, **kwargs)


def prepare_datasets(cfg, progress=False, n_jobs=None, cache_dir=None):
    """Generate (or load) every demonstration set of a study; returns the seconds spent."""
    from taskmp_drake.study.data import prepare

    return prepare(cfg, cache_dir, progress, n_jobs)


__all__ = ["STUDIES", "CELL_FUNCTIONS", "NOT_GIVEN", "ConfigError", "TIMING_COLUMNS", "get",
           "make_config", "run_study", "config_hash", "default_run_id", "check_output_dir",
           "prepare_datasets", "prepare_run_dir"]
