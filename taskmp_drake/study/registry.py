"""The registry of studies: name -> module, imported on first use, and their configurations.

Study modules import the study package's shared modules (config, data, runner, ...), and the
runner looks cell functions up here by study name, so the registry imports study modules lazily
by name (:func:`importlib.import_module`) -- the one place where a study is named.

Adding a study is one module (its ``Config``, ``CHOICES``, ``selection_cells``, ``selection_cell``,
``cells``, ``cell`` and ``report``; see the package docstring) plus one call::

    from taskmp_drake.study.registry import STUDIES

    STUDIES.register("my-study", "my_package.my_study")
"""

from importlib import import_module

from taskmp_drake.registry import Registry
from taskmp_drake.study.config import NOT_GIVEN, ConfigError, build, preset

#: Study name -> its module's import name (a :class:`~taskmp_drake.registry.Registry`).
STUDIES = Registry("study", {
    "single": "taskmp_drake.study.single",
    "combination": "taskmp_drake.study.combination",
    "expert-learning": "taskmp_drake.study.expert_learning",
    "composition": "taskmp_drake.study.composition",
    "blending": "taskmp_drake.study.blending",
})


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


def make_config(study, quick=False, **options):
    """Validated configuration of a study from its preset plus options (field name -> value).

    Options left out or equal to :data:`NOT_GIVEN` take the preset's / field's default; ``None``
    is a value (e.g. ``reg_covar=None``: choose it on validation data). When ``n_train`` is given
    and ``sizes`` is not (combination), the size sweep is cut to ``n_train``.

    The demonstration cache is not part of a configuration: it belongs to the run
    (``run_study(cfg, cache_dir=...)``, reaching the cells in their
    :class:`~taskmp_drake.study.context.RunContext`); ``cache_dir`` here is a TypeError.
    """
    if "cache_dir" in options:
        raise TypeError("make_config() takes no cache_dir: the demonstration cache belongs to "
                        "the run; pass it to run_study(cfg, cache_dir=...) "
                        "(taskmp_drake.study.runner.run)")
    return _make_config(study, quick, **options)


def _make_config(study, quick, **options):
    if not isinstance(quick, bool):
        raise TypeError(f"quick must be a bool, got {quick!r}")
    cls = get(study).Config
    fields = cls.__dataclass_fields__
    if "sizes" in fields and options.get("n_train", NOT_GIVEN) is not NOT_GIVEN \
            and options.get("sizes", NOT_GIVEN) is NOT_GIVEN and isinstance(options["n_train"], int):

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

            comps = preset(study, "quick" if quick else "full").get(
                "components", fields["components"].default_factory())
        ks = comps if isinstance(comps, (list, tuple)) else [comps]
        return build(cls, quick=quick, **{**options, "selection_components": [min(ks)]})
