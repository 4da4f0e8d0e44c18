"""``taskmp study``: options generated from the study configurations.

Every option of every registered study's ``Config`` (fields with ``cli=True``) becomes
``--field-name``; its help is the field's help, its default is read from the code (the field's
default and the ``quick`` preset), so the help cannot drift. An option a study does not have is
refused for that study (ignored for ``all``). Options not passed stay :data:`NOT_GIVEN` (the
preset applies); ``none`` is an explicit value where a field allows it. Every invalid argument
ends the command with exit status 2 and one line naming the option, before any work.
"""

import argparse
import contextlib
import dataclasses
import math
import sys

from taskmp_drake.study import NOT_GIVEN, STUDIES, ConfigError, get, make_config, run_study
from taskmp_drake.study.config import _choices, preset
from taskmp_drake.cli import configure_process
from taskmp_drake.fileio import LockedError
from taskmp_drake.sweep import SchedulerUnreachableError, add_sweep_arguments

ALL = "all"


def _names():
    return tuple(STUDIES) + (ALL,)


def _none_or(parse):
    def f(text):
        if text.lower() == "none":
            return None
        return parse(text)
    f.__name__ = parse.__name__
    return f


def _pca(text):
    if text.lower() == "none":
        return None
    if text == "rank":
        return "rank"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, 'rank' or 'none', got {text!r}")


def _fmt_default(v):
    if isinstance(v, list):
        return " ".join(str(x) for x in v)
    if v is None:
        return "none"
    return str(v)


def _options():
    """Option name -> (field metadata, {study: (full-preset value, quick value)}) over all studies."""
    out = {}
    for name in STUDIES:
        cls = get(name).Config
        quick, full = preset(name, "quick"), preset(name, "full")
        for f in dataclasses.fields(cls):
            if not f.metadata.get("cli", True):
                continue
            default = f.default_factory() if f.default_factory is not dataclasses.MISSING \
                else f.default
            default = full.get(f.name, default)  # what a run without --quick uses
            entry = out.setdefault(f.name, (f.metadata, {}))
            entry[1][name] = (default, quick.get(f.name, default))
    return out


def _help(md, per_study, fixed):
    text = md["help"]
    studies = [fixed] if fixed else list(per_study)
    vals = {s: per_study[s] for s in studies if s in per_study}
    if not vals:
        return argparse.SUPPRESS
    defaults = {_fmt_default(d) for d, _ in vals.values()}
    quicks = {_fmt_default(q) for _, q in vals.values()}
    if len(defaults) == 1:
        d = f"default {defaults.pop()}"
    else:
        d = "default " + "; ".join(f"{s} {_fmt_default(v[0])}" for s, v in vals.items())
    if len(quicks) == 1:
        q = quicks.pop()
        d += "" if q in (None, d.split("default ", 1)[1]) else f"; quick {q}"
    else:
        d += "; quick " + "; ".join(f"{s} {_fmt_default(v[1])}" for s, v in vals.items())
    only = "" if fixed or len(vals) == len(STUDIES) else f"{', '.join(vals)} only: "
    choices = _choices(md) if md["kind"] in ("str", "strs") else None
    if choices and md.get("metavar"):
        text += f"; of {', '.join(choices)}"
    return f"{only}{text} ({d})".replace("%", "%%")


def add_arguments(parser, study=None):
    """Options of ``taskmp study``; with ``study`` given (``studies/*.py``) NAME is fixed."""

    if study is None:
        parser.add_argument("name", metavar="NAME", choices=_names(),
                            help=f"study to run: {', '.join(_names())}")
    elif study not in _names():
        raise ValueError(f"unknown study {study!r}; expected one of {', '.join(_names())}")
    else:
        parser.set_defaults(name=study)
    parser.add_argument("--quick", action="store_true",
                        help="small preset (few components, 2 trials, fewer points); runs in "
                             "this process (--jobs 1) unless --jobs is given: for runs this "
                             "small a worker pool costs more CPU than it saves")
    for name, (md, per_study) in _options().items():
        if study not in (None, ALL) and study not in per_study:
            continue
        flag = "--" + name.replace("_", "-")
        kind = md["kind"]
        kw = {"default": NOT_GIVEN, "help": _help(md, per_study, study if study != ALL else None),
              "dest": name}
        if md.get("metavar"):
            kw["metavar"] = md["metavar"]
        scalar = {"int": int, "ints": int, "float": float, "floats": float, "str": str,
                  "strs": str}.get(kind)
        if kind == "pca":
            kw["type"] = _pca
        elif kind == "bool":
            kw["action"] = argparse.BooleanOptionalAction
        else:
            kw["type"] = _none_or(scalar) if md["nullable"] else scalar
        if kind in ("ints", "floats", "strs"):
            kw["nargs"] = "+"
        choices = _choices(md)
        if choices is not None and kind in ("str", "strs"):
            kw["choices"] = choices
        parser.add_argument(flag, **kw)
    parser.add_argument("--out", default="logs", metavar="DIR",
                        help="root of the run folders (default logs)")
    parser.add_argument("--run-id", default=None, metavar="ID",
                        help="run folder name (default <preset>-<config hash>: reruns resume)")
    parser.add_argument("--report-only", action="store_true",
                        help="compute nothing: write results.csv, figures and summary.md from "
                             "the cells an interrupted run finished")
    parser.add_argument("--cache-dir", default=None, metavar="DIR",
                        help="demonstration cache (default $TASKMP_CACHE_DIR, else the user "
                             "cache directory; not part of the run's identity)")
    add_sweep_arguments(parser)
    return parser


def configs(args):
    """The validated configurations the arguments ask for (one per study), before any work."""
    names = tuple(STUDIES) if args.name == ALL else (args.name,)
    opts = _options()
    given = {k: getattr(args, k) for k in opts if getattr(args, k, NOT_GIVEN) is not NOT_GIVEN}
    out = []
    for name in names:
        fields = get(name).Config.__dataclass_fields__
        mine = {}
        for k, v in given.items():
            if k in fields:
                mine[k] = v
            elif args.name != ALL:
                studies = [s for s in STUDIES if name != s and k in get(s).Config.__dataclass_fields__]
                raise ConfigError(k, f"applies to the {' and '.join(studies)} study only")

        out.append(make_config(name, quick=args.quick, **mine))
    return out


def _error(exc):
    if isinstance(exc, ConfigError):
        if exc.field in ("study",):
            return exc.message
        return f"argument --{exc.field.replace('_', '-')}: {exc.message}"
    return str(exc)


def _fail(exc):
    """One line on stderr, exit status 2 (as argparse's own errors)."""
    print(f"taskmp study: error: {_error(exc)}", file=sys.stderr)
    raise SystemExit(2)


def quick_jobs(args):
    """``--jobs`` as given; a ``--quick`` run without ``--jobs`` runs in this process (1).

    Every sweep of a study starts its own worker pool, and each worker imports the package
    (~1.5 CPU s) before its first cell: on a quick run the pools cost more CPU than they save
    (``benchmarks/MEASUREMENTS.md``, "Quick run"). The run's results do not depend on it."""
    if args.quick and args.jobs is None and args.scheduler is None:
        return 1
    return args.jobs


def run(args):
    """Run the study (or all of them); print where the results are. Returns 0; a bad argument or
    a refused run folder ends it with one line on stderr and ``SystemExit(2)``."""
    # the runner (and through it the estimators) loads only when a study runs, not for --help
    from taskmp_drake.study.runner import check_output_dir, check_run_id, check_scheduler

    try:
        cfgs = configs(args)
        if args.jobs is not None and args.jobs < 1 and args.jobs != -1:
            raise ConfigError("jobs", f"expected >= 1 (or -1 for all cores), got {args.jobs}")
        if not (math.isfinite(args.connect_timeout) and args.connect_timeout > 0):
            raise ConfigError("connect_timeout", f"expected a positive number of seconds, got "
                                                 f"{args.connect_timeout}")
        if args.run_id is not None:
            try:
                check_run_id(args.run_id)
            except ValueError as exc:
                raise ConfigError("run_id", str(exc)) from None
        try:
            check_output_dir(args.out)
        except ValueError as exc:
            raise ConfigError("out", str(exc)) from None
        if args.cache_dir is not None:
            try:
                check_output_dir(args.cache_dir)
            except ValueError as exc:
                raise ConfigError("cache_dir", str(exc)) from None
        check_scheduler(args.scheduler, args.connect_timeout)
    except (ValueError, TypeError, SchedulerUnreachableError) as exc:
        _fail(exc)
    from taskmp_drake import plotting

    # a quick run is a smoke run: its figures are drafts (same files, half the CPU)
    with plotting.draft() if args.quick else contextlib.nullcontext():
        return _run_all(args, cfgs)


def _run_all(args, cfgs):
    total = 0.0
    n_jobs = quick_jobs(args)
    for cfg in cfgs:
        try:
            res = run_study(cfg, out=args.out, run_id=args.run_id, n_jobs=n_jobs,
                            scheduler=args.scheduler, progress=not args.no_progress,
                            connect_timeout=args.connect_timeout, cache_dir=args.cache_dir,
                            report_only=args.report_only)
        except (ValueError, LockedError, SchedulerUnreachableError) as exc:
            _fail(exc)
        total += res["seconds"]
        print(f"{cfg.STUDY}: {res['n_computed']} of {res['n_cells']} cells computed, "
              f"{res['seconds']:.1f} s (datasets prepared before the cells {res['data_seconds']:.1f} s) -> {res['run_dir']}")
        print(f"  summary: {res['run_dir'] / 'summary.md'}")
    if len(cfgs) > 1:
        print(f"all studies: {total:.1f} s")
    return 0


DESCRIPTION = CLI_DESCRIPTION = """Run a study of Sec. 6 and write logs/<study>/<run-id>/ (results.csv, selection, figures,
run.rrd, run.mcap, summary.md).

Studies: single (Fig. 13, 14), combination (Fig. 15, 16 and the training-size check),
expert-learning (Fig. 17, 18), composition (separately trained primitives), or all (each in turn). Every trial has train, validation and test
sets from disjoint seeds; unfixed hyper-parameters (none) are chosen on validation data; test data
is read only for the final numbers. --quick is a small preset for a first look. Rerunning the
same command resumes: finished cells are skipped. Examples: `taskmp study all --quick`;
`taskmp study single --tasks task2 --components 10 20 50`;
`taskmp study expert-learning --n-train 100 --pca 10`.
"""


def main(argv=None, study=None, description=None):
    """Entry point of ``python -m taskmp_drake.cli.study NAME ...`` and of ``studies/*.py``."""
    parser = argparse.ArgumentParser(
        prog="taskmp study" if study is None else None,
        description=DESCRIPTION if description is None else description,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser, study=study)
    args = parser.parse_args(argv)

    configure_process()  # an entry point: pin BLAS, headless matplotlib (the import pins nothing)
    return run(args)


def script_main(study, description, run_if=None):
    """The ``main(argv=None)`` of a study script ``studies/NAME.py``: ``taskmp study NAME`` with
    NAME fixed and the script's docstring as its ``--help`` description.

    With ``run_if="__main__"`` (the script's ``__name__`` when it is run, not imported) it is
    called at once and the process exits with its status.
    """
    if study not in STUDIES:
        raise ValueError(f"unknown study {study!r}; expected one of {', '.join(STUDIES)}")

    def script(argv=None):
        return main(argv, study=study, description=description)

    script.__doc__ = f"Run ``taskmp study {study}`` with the options ``argv``."
    if run_if == "__main__":
        raise SystemExit(script())
    return script


if __name__ == "__main__":
    sys.exit(main())
