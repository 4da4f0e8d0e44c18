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

Adding a study = one module + one entry in :data:`STUDIES`. The module provides:

``NAME``                    the study's name
``Config``                  a dataclass subclass of :class:`.config.StudyConfig` (fields declared
                            with :func:`.config.option`; the CLI is generated from them), and a
                            preset file ``presets/<name>.json`` (``{"full": {}, "quick": {...}}``)
``CHOICES``                 tuple of :class:`.selection.Choice` (may be empty)
``selection_cells(cfg)``    cells fitting on train and evaluating on validation only
``selection_cell(p, cache_dir)``  -> rows with ``split = "validation"``
``cells(cfg, chosen)``      the final cells, with the chosen hyper-parameters
``cell(p, cache_dir)``      -> rows (one per method x split)
``report(cfg, run_dir, rows, log)``  -> (figures, sections); a section is ``{"title", "text":
                            [...], "tables": [spec, ...]}`` with specs from :mod:`.tables`

Gates come from ``taskmp_drake.gates.GATES`` and tasks from ``taskmp_drake.tasks.TASKS`` (plus
the range variants of :mod:`.data`): adding one is one registry entry.
"""

from importlib import import_module

from taskmp_drake.study.config import NOT_GIVEN, ConfigError, build
from taskmp_drake.study.evaluate import TIMING_COLUMNS

#: Study name -> module (``taskmp_drake.study.<module>``).
STUDIES = {
    "single": "taskmp_drake.study.single",
    "combination": "taskmp_drake.study.combination",
    "expert-learning": "taskmp_drake.study.expert_learning",
    "composition": "taskmp_drake.study.composition",
}


def get(name):
    """The module of study ``name``."""
    if name not in STUDIES:
        raise ConfigError("study", f"unknown study {name!r}; expected one of "
                                   f"{', '.join(STUDIES)} (or 'all')")
    return import_module(STUDIES[name])


class _CellFunctions(dict):
    """Study name -> its cell function ``cell(params)``, imported on first use."""

    def __missing__(self, name):
        fn = get(name).cell
        self[name] = fn
        return fn


#: Study name -> cell function; the runner looks the function up here for every cell.
CELL_FUNCTIONS = _CellFunctions()


def make_config(study, quick=False, cache_dir=None, **options):
    """Validated configuration of a study from its preset plus options (field name -> value).

    Options left out or equal to :data:`NOT_GIVEN` take the preset's / field's default; ``None``
    is a value (e.g. ``reg_covar=None``: choose it on validation data). When ``n_train`` is given
    and ``sizes`` is not (combination), the size sweep is cut to ``n_train``. ``cache_dir`` (the
    demonstration cache) travels with the configuration but is not part of it.
    """
    cfg = _make_config(study, quick, **options)
    cfg._cache_dir = None if cache_dir is None else str(cache_dir)
    return cfg


def _make_config(study, quick, **options):
    if not isinstance(quick, bool):
        raise TypeError(f"quick must be a bool, got {quick!r}")
    cls = get(study).Config
    fields = cls.__dataclass_fields__
    if "sizes" in fields and options.get("n_train", NOT_GIVEN) is not NOT_GIVEN \
            and options.get("sizes", NOT_GIVEN) is NOT_GIVEN and isinstance(options["n_train"], int):
        from taskmp_drake.study.config import preset

        base = preset(study, "quick" if quick else "full").get("sizes",
                                                               fields["sizes"].default_factory())
        options["sizes"] = sorted({s for s in base if s < options["n_train"]} | {options["n_train"]})
    try:
        return build(cls, quick=quick, **options)
    except ConfigError as exc:
        # selection K the user did not choose: fall back to the smallest swept K that fits
        if exc.field != "selection_components" or \
                options.get("selection_components", NOT_GIVEN) is not NOT_GIVEN:
            raise
        comps = options.get("components", NOT_GIVEN)
        if comps is NOT_GIVEN:
            from taskmp_drake.study.config import preset

            comps = preset(study, "quick" if quick else "full").get(
                "components", fields["components"].default_factory())
        ks = comps if isinstance(comps, (list, tuple)) else [comps]
        return build(cls, quick=quick, **{**options, "selection_components": [min(ks)]})


def run_study(cfg, **kwargs):
    """Run (or resume) a study; see :func:`.runner.run`."""
    from taskmp_drake.study.runner import run

    return run(cfg, **kwargs)


def config_hash(cfg):
    from taskmp_drake.study.runner import config_hash as _h

    return _h(cfg)


def default_run_id(cfg):
    from taskmp_drake.study.runner import default_run_id as _d

    return _d(cfg)


def check_output_dir(out):
    from taskmp_drake.study.runner import check_output_dir as _c

    return _c(out)


def prepare_datasets(cfg, progress=True, n_jobs=None, cache_dir=None):
    """Generate (or load) every demonstration set of a study; returns the seconds spent."""
    from taskmp_drake.study.data import prepare

    return prepare(cfg, cache_dir if cache_dir is not None else getattr(cfg, "_cache_dir", None),
                   progress, n_jobs)


def prepare_run_dir(cfg, out="logs", run_id=None):
    from taskmp_drake.study.runner import prepare_run_dir as _p

    return _p(cfg, out, run_id)


__all__ = ["STUDIES", "CELL_FUNCTIONS", "NOT_GIVEN", "ConfigError", "TIMING_COLUMNS", "get",
           "make_config", "run_study", "config_hash", "default_run_id", "check_output_dir",
           "prepare_datasets", "prepare_run_dir"]
