"""Typed study configurations: every default written once, validated in one place.

A study's configuration is a frozen-by-convention dataclass: :class:`StudyConfig` holds what every
study shares (protocol, model and demonstration options), each study module subclasses it with its
own fields. Every field is declared with :func:`option`, whose metadata (help text, kind, choices,
minimum) drives both the validation here and the generated command line (``cli.study``), so the
help cannot drift from the code.

"Not given" and an explicit ``None`` are different things: :data:`NOT_GIVEN` marks an option the
user did not pass (the preset's or the field's default applies), while ``None`` is a value (e.g.
``reg_covar=None`` = choose the prior on validation data, ``pca=None`` = no projection).

Seeds: trial t of base seed s draws its training set from seed ``1000 s + 3 t + 1``, its
validation set from ``1000 s + 3 t + 2`` and its test set from ``1000 s + 3 t + 3``; models (the
k-means of EM) use the training seed. The three lists are disjoint by construction and recorded in
``config.json`` as ``"seeds": {"train": [...], "validation": [...], "test": [...]}``.
"""

import dataclasses
import hashlib
import json
import math
import numbers
from dataclasses import dataclass, field
from importlib import resources
from taskmp_drake.study.data import task_names


class _NotGiven:
    __slots__ = ()

    def __repr__(self):
        return "NOT_GIVEN"

    def __bool__(self):
        return False


#: An option the user did not pass (distinct from an explicit None).
NOT_GIVEN = _NotGiven()

MAX_TRIALS = 333  # 3 t + 3 < 1000: the seed blocks of two base seeds never overlap
MAX_SEED = 2**32 - 1  # numpy's RandomState (scikit-learn's random_state) takes seeds below 2**32


class ConfigError(ValueError):
    """A bad configuration value; ``field`` names the option (``--field-name`` on the CLI)."""

    def __init__(self, field_name, message):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name
        self.message = message


def option(default, help, kind, *, choices=None, minimum=None, nullable=False, cli=True,
           metavar=None, positive=False):
    """A configuration field.

    Parameters
    ----------
    default
        The one place the default is written (lists are copied per instance).
    help : str
        One sentence for the CLI help and the docs.
    kind : {"int", "float", "bool", "str", "ints", "floats", "strs", "pca", "dict"}
    choices : tuple or callable, optional
        Allowed values (for "str"/"strs"); a callable is read at validation time, so registries
        (``tasks.TASKS``, ``gates.GATES``) can grow after import.
    minimum : number, optional
    nullable : bool
        ``None`` is an allowed value (``none`` on the CLI).
    cli : bool
        Offer it as a command-line option.
    """
    md = {"help": help, "kind": kind, "choices": choices, "minimum": minimum,
          "nullable": nullable, "cli": cli, "metavar": metavar, "positive": positive}
    if isinstance(default, (list, dict)):
        value = json.loads(json.dumps(default))
        return field(default_factory=lambda: json.loads(json.dumps(value)), metadata=md)
    return field(default=default, metadata=md)


def _choices(md):
    c = md["choices"]
    return tuple(c() if callable(c) else c) if c is not None else None


def _is_int(v):
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_real(v):
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def check_value(name, value, md):
    """Validate and normalise one field value from its metadata; raise :class:`ConfigError`."""
    kind, minimum = md["kind"], md["minimum"]
    if value is None:
        if md["nullable"]:
            return None
        raise ConfigError(name, "must not be none")
    if kind in ("int", "float"):
        ok = _is_int(value) if kind == "int" else _is_real(value)
        if not ok:
            raise ConfigError(name, f"expected {'an integer' if kind == 'int' else 'a number'}, "
                                    f"got {value!r}")
        if kind == "float" and not math.isfinite(value):
            raise ConfigError(name, f"expected a finite number, got {value!r}")
        if minimum is not None and value < minimum:
            raise ConfigError(name, f"expected a value >= {minimum:g}, got {value!r}")
        if md.get("positive") and not value > 0:
            raise ConfigError(name, f"expected a value > 0, got {value!r}")
        return int(value) if kind == "int" else float(value)
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(name, f"expected true or false, got {value!r}")
        return value
    if kind == "str":
        choices = _choices(md)
        if not isinstance(value, str) or (choices is not None and value not in choices):
            raise ConfigError(name, f"expected one of {', '.join(choices)}, got {value!r}"
                              if choices else f"expected a string, got {value!r}")
        return value
    if kind in ("ints", "floats", "strs"):
        if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
            value = [value]
        out = list(value)
        if not out:
            raise ConfigError(name, "expected at least one value")
        scalar = {"ints": "int", "floats": "float", "strs": "str"}[kind]
        out = [check_value(name, v, {**md, "kind": scalar, "nullable": False}) for v in out]
        if len(set(out)) != len(out):
            raise ConfigError(name, f"has duplicates: {out}")
        return sorted(out) if kind in ("ints", "floats") else out
    if kind == "pca":
        if value == "rank" or (_is_int(value) and value >= 1):
            return value if value == "rank" else int(value)
        raise ConfigError(name, f"expected a positive integer, 'rank' or none, got {value!r}")
    if kind == "dict":
        if not isinstance(value, dict):
            raise ConfigError(name, f"expected a mapping, got {value!r}")
        return json.loads(json.dumps(value))
    raise AssertionError(f"unknown option kind {kind!r}")


@dataclass(frozen=True)
class ModelConfig:
    """Options of every TaskMP of a study (``reg_covar`` as selected on validation or given).

    A cell's parameters hold :meth:`options` (the dict its key hashes); a cell rebuilds the typed
    object with :meth:`from_options`."""

    ridge: float
    reg_covar: float
    standardize: bool
    tol: float
    max_iter: int
    n_init: int

    def options(self):
        """Keyword arguments of ``TaskMP`` / ``ProductTaskMP.fit_split`` (a cell's ``"model"``)."""
        return {"ridge": self.ridge, "reg_covar": float(self.reg_covar),
                "standardize": self.standardize, "tol": self.tol, "max_iter": self.max_iter,
                "n_init": self.n_init}

    @classmethod
    def from_options(cls, options):
        return cls(**options)


@dataclass(frozen=True)
class DemoConfig:
    """Options of every demonstration set of a study; ``arm`` the spatial tasks' arm
    (:meth:`StudyConfig.model_spec`) or None (each task's own)."""

    n_basis: int
    n_times: int
    weight_fit: str
    arm: dict | None = None

    def options(self):
        """A cell's ``"demos"``: the arm only when given, so cell keys and caches stay as they
        were without one."""
        out = {"n_basis": self.n_basis, "n_times": self.n_times, "weight_fit": self.weight_fit}
        if self.arm is not None:
            out["arm"] = self.arm
        return out

    @classmethod
    def from_options(cls, options):
        return cls(**options)


def _task_choices():
    return task_names()


@dataclass
class StudyConfig:
    """Options every study shares: protocol, models, demonstrations.

    Subclasses (one per study module) add their own fields, set ``STUDY`` and override
    :meth:`check` for cross-field rules.
    """

    STUDY = None  # study name, set by subclasses

    trials: int = option(10, "trials (independent train / validation / test draws)", "int",
                         minimum=1)
    n_train: int = option(500, "training points per trial", "int", minimum=2)
    n_validation: int = option(100, "validation points per trial (hyper-parameter selection)",
                               "int", minimum=1)
    n_test: int = option(100, "test points per trial (final numbers only)", "int", minimum=1)
    components: list = option([1, 2, 3, 5, 7, 10, 15, 20, 30, 40, 50, 70, 90, 110],
                              "numbers of components (per factor / expert set for the products)",
                              "ints", minimum=1, metavar="K")
    tasks: list = option(["task1"], "tasks to run", "strs", choices=_task_choices, metavar="TASK")
    seed: int = option(0, "base seed (train / validation / test seeds derive from it)", "int",
                       minimum=0)
    criterion: str = option("constraint", "error that labels best experts / pairs: the whole via "
                            "constraint or the task variable only (thesis)", "str",
                            choices=("constraint", "task"))
    reg_covar: float = option(None, "covariance prior of every model (relative: models "
                              "standardise x and w); none = chosen on validation data from "
                              "--reg-covar-grid", "float", positive=True, nullable=True)
    reg_covar_grid: list = option([1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 1e-1], "candidate priors for the validation "
                                  "selection", "floats", positive=True)
    ridge: float = option(1e-6, "ridge of the TaskMP's expert regressions", "float", minimum=0.0)
    standardize: bool = option(True, "models standardise x and w", "bool", cli=False)
    tol: float = option(1e-5, "EM tolerance of every TaskMP", "float", minimum=0.0)
    max_iter: int = option(200, "EM iteration cap of every TaskMP", "int", minimum=1)
    n_init: int = option(1, "EM restarts of every TaskMP", "int", minimum=1)
    n_basis: int = option(10, "ProMP basis functions per joint", "int", minimum=1)
    n_times: int = option(100, "time samples of each demonstration", "int", minimum=2)
    model: str = option(None, "the arm of the spatial tasks: a .urdf / .sdf file or a shipped "
                        "model (iiwa14, ur5e); none = each task's own arm", "str", nullable=True,
                        metavar="FILE")
    ee_frame: str = option(None, "end-effector frame of --model (none = the shipped model's, "
                           "else 'ee')", "str", nullable=True, metavar="F")
    weight_fit: str = option("via-exact", "demonstration weight fit: the ridge fit constrained to "
                             "reproduce the via posture exactly, or the thesis's plain ridge fit "
                             "(Eq. 6; its basis stores the via posture as 0.999 q_v)", "str",
                             choices=("via-exact", "ridge"))

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is NOT_GIVEN:
                raise ConfigError(f.name, "internal: NOT_GIVEN reached the configuration")
            setattr(self, f.name, check_value(f.name, value, f.metadata))
        if self.trials > MAX_TRIALS:
            raise ConfigError("trials", f"expected at most {MAX_TRIALS} (seed blocks), got "
                                        f"{self.trials}")
        if max(self.seeds(self.trials - 1).values()) > MAX_SEED:
            raise ConfigError("seed", f"expected at most {(MAX_SEED - 3 * self.trials) // 1000} "
                                      f"(derived seeds must be below 2**32), got {self.seed}")
        self.check()

    # ---- study-specific rules
    def check(self):
        """Cross-field rules of the study (subclasses extend); raise :class:`ConfigError`."""
        self._check_model()
        bad = [k for k in self.components if k > self.n_train]
        if bad:
            raise ConfigError("components", f"{bad} exceed the {self.n_train} training points "
                                            "(a TaskMP needs K <= n_train)")

    def _check_model(self):
        """--model / --ee-frame: an existing file or a shipped model, spatial registry tasks only."""
        if self.model is None:
            if self.ee_frame is not None:
                raise ConfigError("ee_frame", "needs --model")
            return
        from taskmp_drake.arms import SPATIAL_MODELS

        if self.model not in SPATIAL_MODELS:
            from pathlib import Path

            path = Path(self.model).expanduser()
            if not path.is_file():
                raise ConfigError("model", f"no such file {self.model!r} (and not a shipped "
                                           f"model: {', '.join(SPATIAL_MODELS)})")
            self.model = str(path.resolve())
        from taskmp_drake.tasks import SPATIAL_TASKS

        bad = [t for t in self.task_keys() if t not in SPATIAL_TASKS]
        if bad:
            raise ConfigError("model", f"applies to the spatial registry tasks "
                                       f"({', '.join(sorted(SPATIAL_TASKS))}) only; the task keys "
                                       f"{bad} are not (a range variant has the iiwa14's box)")

    def model_spec(self):
        """The arm of the spatial tasks as a JSON-able dict (None: each task's own arm): the
        shipped name or the absolute file path, its SHA-256 for a file, and the frame."""
        if self.model is None:
            return None
        spec = {"model": self.model, "ee_frame": self.ee_frame}
        if self.model.lower().endswith((".urdf", ".sdf")):
            import hashlib
            from pathlib import Path

            spec["model_sha256"] = hashlib.sha256(Path(self.model).read_bytes()).hexdigest()
        return spec

    # ---- derived values
    def seeds(self, trial):
        """``{"train_seed", "validation_seed", "test_seed", "model_seed"}`` of a trial."""
        base = 1000 * self.seed + 3 * trial
        return {"train_seed": base + 1, "validation_seed": base + 2, "test_seed": base + 3,
                "model_seed": base + 1}

    def seed_lists(self):
        s = [self.seeds(t) for t in range(self.trials)]
        return {"train": [x["train_seed"] for x in s],
                "validation": [x["validation_seed"] for x in s],
                "test": [x["test_seed"] for x in s]}

    def cell_params(self, task, trial, K, splits):
        """The parameters every cell of a study shares: task, trial, K, the trial's model seed,
        demonstration options, criterion, and the seed and size of each split the cell reads
        (a selection cell gets no test seed)."""
        s = self.seeds(trial)
        p = {"study": self.STUDY, "task": task, "trial": trial, "n_components": K,
             "model_seed": s["model_seed"], "demos": self.demo_options(),
             "criterion": self.criterion}
        for split in splits:
            p[f"{split}_seed"] = s[f"{split}_seed"]
            p[f"n_{split}"] = getattr(self, f"n_{split}")
        return p

    def model_config(self, reg_covar):
        """The typed options of every TaskMP (:class:`ModelConfig`, ``reg_covar`` as selected or
        given)."""
        return ModelConfig(ridge=self.ridge, reg_covar=reg_covar, standardize=self.standardize,
                           tol=self.tol, max_iter=self.max_iter, n_init=self.n_init)

    def model_options(self, reg_covar):
        """Keyword arguments of every TaskMP (``model_config(reg_covar).options()``)."""
        return self.model_config(reg_covar).options()

    def demo_config(self):
        """The typed options of every demonstration set (:class:`DemoConfig`); with --model also
        the arm (:meth:`model_spec`), so cell keys and caches differ by model."""
        return DemoConfig(n_basis=self.n_basis, n_times=self.n_times, weight_fit=self.weight_fit,
                          arm=None if self.model is None else self.model_spec())

    def demo_options(self):
        """Options of every demonstration set (``demo_config().options()``)."""
        return self.demo_config().options()

    #: fields left out of :meth:`to_json` (config.json, the run id) while None, so runs without
    #: them keep their identity
    _OMIT_WHEN_NONE = ("model", "ee_frame")

    def fields(self):
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @property
    def preset(self):
        return getattr(self, "_preset", "full")

    def to_json(self):
        """The JSON of ``config.json`` (study, preset, every field, seed lists)."""
        fields = {k: v for k, v in self.fields().items()
                  if not (k in self._OMIT_WHEN_NONE and v is None)}
        return {"study": self.STUDY, "preset": self.preset, **fields, "seeds": self.seed_lists()}

    @classmethod
    def from_json(cls, data):
        """Rebuild a configuration from :meth:`to_json` output (validated again)."""
        known = {f.name for f in dataclasses.fields(cls)}
        cfg = cls(**{k: v for k, v in data.items() if k in known})
        cfg._preset = data.get("preset", "full")
        return cfg

    def dataset_specs(self):
        """Every (task key, n, seed, split) the study reads, in a fixed order."""
        out = []
        for t in range(self.trials):
            s = self.seeds(t)
            for task in self.task_keys():
                for split in ("train", "validation", "test"):
                    n = getattr(self, f"n_{split}")
                    out.append((task, n, s[f"{split}_seed"], split))
        return list(dict.fromkeys(out))

    def task_keys(self):
        """Task keys whose datasets the study reads (subclasses add range variants)."""
        return list(self.tasks)


def config_hash(cfg_json):
    """sha256 of a configuration's canonical JSON (the cache folder is never part of it)."""
    return hashlib.sha256(json.dumps(cfg_json, sort_keys=True).encode()).hexdigest()


def preset(study, name):
    """The preset ``name`` of a study (from ``presets/<study>.json``): field -> value overrides."""
    text = resources.files("taskmp_drake.study").joinpath("presets", f"{study}.json").read_text()
    presets = json.loads(text)
    if name not in presets:
        raise ConfigError("preset", f"expected one of {', '.join(sorted(presets))}, got {name!r}")
    return dict(presets[name])


def thesis(study):
    """The thesis's reference numbers and sentences of a study (``presets/thesis.json``)."""
    text = resources.files("taskmp_drake.study").joinpath("presets", "thesis.json").read_text()
    return json.loads(text).get(study, {})


def build(cls, quick=False, **given):
    """A validated configuration of ``cls`` from its preset plus the options given.

    Values equal to :data:`NOT_GIVEN` are ignored (the preset / default applies); ``None`` is a
    value. Unknown option names raise :class:`ConfigError`.
    """
    known = {f.name for f in dataclasses.fields(cls)}
    given = {k: v for k, v in given.items() if v is not NOT_GIVEN}
    unknown = sorted(set(given) - known)
    if unknown:
        raise ConfigError(unknown[0], f"unknown option for the {cls.STUDY} study; known: "
                                      f"{', '.join(sorted(known))}")
    values = preset(cls.STUDY, "quick" if quick else "full")
    values.update(given)
    cfg = cls(**values)
    cfg._preset = "quick" if quick else "full"
    return cfg
