"""Run a study of Sec. 6 and write logs/<study>/<run-id>/ (results.csv, figures, run.rrd, run.mcap,
summary.md).

Studies: single (Fig. 13, 14), combination (Fig. 15, 16 and the training-size check),
expert-learning (Fig. 17, 18), or all (the three in turn). Defaults are the thesis's (500
training / 100 test points, 5 trials, its component ranges); --quick is a small preset for a first
look (all three in about a minute on 2 cores, demonstrations included). Rerunning the same command
resumes: finished cells are skipped. Examples: `taskmp study all --quick`;
`taskmp study single --tasks task2 --components 10 20 50`;
`taskmp study combination --scheduler tcp://host:8786`.
"""

import argparse
import sys

from taskmp_drake import study as S

NAMES = S.STUDIES + ("all",)


def add_arguments(parser, study=None):
    """Options of ``taskmp study``; with ``study`` given (the scripts in ``studies/``) the NAME
    argument is fixed to it instead of being asked for."""
    from taskmp_drake.sweep import add_sweep_arguments

    if study is None:
        parser.add_argument("name", metavar="NAME", choices=NAMES,
                            help=f"study to run: {', '.join(NAMES)}")
    elif study not in NAMES:
        raise ValueError(f"unknown study {study!r}; expected one of {', '.join(NAMES)}")
    else:
        parser.set_defaults(name=study)
    parser.add_argument("--quick", action="store_true",
                        help="small preset (few components, 1 trial, fewer points)")
    parser.add_argument("--trials", type=int, default=None, help="trials (default 5; quick 1)")
    parser.add_argument("--n-train", type=int, default=None,
                        help="training points (default 500; quick 100)")
    parser.add_argument("--n-test", type=int, default=None,
                        help="test points (default 100; quick 40)")
    parser.add_argument("--components", type=int, nargs="+", default=None, metavar="K",
                        help="numbers of components (per factor for the product studies)")
    parser.add_argument("--tasks", nargs="+", choices=("task1", "task2"), default=None,
                        help="single: tasks to run (default task1 task2)")
    parser.add_argument("--solvers", nargs="+", choices=("convex", "cholesky"), default=None,
                        help="expert-learning: M-step solvers (default convex cholesky; quick "
                             "cholesky)")
    parser.add_argument("--pca", default=None, metavar="P",
                        help="expert-learning: weight dimension, an int, 'rank' or 'none' "
                             "(default 10 as the thesis; quick 5)")
    parser.add_argument("--sizes", type=int, nargs="+", default=None, metavar="N",
                        help="combination: training-set sizes of the size sweep (default 50 100 "
                             "200 300 500; at most --n-train)")
    parser.add_argument("--size-components", type=int, default=None, metavar="K",
                        help="combination: components per factor in the size sweep (default 5)")
    parser.add_argument("--reg-covar", type=float, default=None, metavar="C",
                        help="covariance prior of every TaskMP / factor / gmr (default 1e-2, relative: the models standardise x and w)")
    parser.add_argument("--criterion", choices=("constraint", "task"), default="constraint",
                        help="error that labels best experts/pairs (oracle, KNN, discriminative): "
                             "the whole via constraint (default) or the task variable only (thesis)")
    parser.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    parser.add_argument("--out", default="logs", metavar="DIR",
                        help="root of the run folders (default logs)")
    parser.add_argument("--run-id", default=None, metavar="ID",
                        help="run folder name (default <preset>-<config hash>: reruns resume)")
    parser.add_argument("--cache-dir", default=None, metavar="DIR",
                        help="demonstration cache (default $TASKMP_CACHE_DIR or logs/cache)")
    add_sweep_arguments(parser)
    return parser


def _pca(text):
    if text.lower() == "none":
        return None
    if text == "rank":
        return "rank"
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"--pca must be an integer, 'rank' or 'none', got {text!r}") from None


def configs(args):
    """The validated configurations the arguments ask for (one per study), before any work."""
    names = S.STUDIES if args.name == "all" else (args.name,)
    out = []
    for name in names:
        extra = {}
        if name == "combination":
            if args.sizes is not None:
                extra["sizes"] = args.sizes
            if args.size_components is not None:
                extra["size_components"] = args.size_components
        elif args.name != "all" and (args.sizes is not None or args.size_components is not None):
            raise ValueError("--sizes and --size-components apply to the combination study only")
        if name == "expert-learning":
            if args.solvers is not None:
                extra["solvers"] = args.solvers
            if args.pca is not None:
                extra["pca"] = _pca(args.pca)
        elif args.name != "all" and (args.solvers is not None or args.pca is not None):
            raise ValueError("--solvers and --pca apply to the expert-learning study only")
        if args.tasks is not None:
            if name == "single":
                extra["tasks"] = args.tasks
            elif args.name != "all":
                raise ValueError("--tasks applies to the single study only (the others are Task1)")
        if args.reg_covar is not None:
            extra["model"] = {"reg_covar": args.reg_covar}
        out.append(S.make_config(name, quick=args.quick, trials=args.trials, n_train=args.n_train,
                                 n_test=args.n_test, components=args.components, seed=args.seed,
                                 cache_dir=args.cache_dir, criterion=args.criterion, **extra))
    return out


def run(args):
    """Run the study (or all of them); print where the results are. Returns an exit code."""
    from taskmp_drake.sweep import SchedulerUnreachableError

    try:
        cfgs = configs(args)
        if args.jobs is not None and args.jobs < 1 and args.jobs != -1:
            raise ValueError(f"--jobs must be >= 1 (or -1 for all cores), got {args.jobs}")
        S.check_output_dir(args.out)
        S.check_scheduler(args.scheduler, args.connect_timeout)
    except (ValueError, TypeError, SchedulerUnreachableError) as exc:
        print(f"taskmp study: error: {exc}", file=sys.stderr)
        return 2
    total = 0.0
    for cfg in cfgs:
        try:
            res = S.run_study(cfg, out=args.out, run_id=args.run_id, n_jobs=args.jobs,
                              scheduler=args.scheduler, progress=not args.no_progress,
                              connect_timeout=args.connect_timeout)
        except (ValueError, SchedulerUnreachableError) as exc:
            print(f"taskmp study: error: {exc}", file=sys.stderr)
            return 2
        total += res["seconds"]
        print(f"{cfg['study']}: {res['n_computed']} of {res['n_cells']} cells computed, "
              f"{res['seconds']:.1f} s (datasets {res['data_seconds']:.1f} s) -> {res['run_dir']}")
        print(f"  summary: {res['run_dir'] / 'summary.md'}")
    if len(cfgs) > 1:
        print(f"all studies: {total:.1f} s")
    return 0


def main(argv=None, study=None, description=None):
    """Entry point of ``python -m taskmp_drake.study_cli NAME ...`` and of ``studies/*.py``.

    Parameters
    ----------
    argv : list of str, optional
    study : str, optional
        Fix the study (the scripts in ``studies/`` do); then NAME is not asked for.
    description : str, optional
        Help text (a script's module docstring); default this module's.
    """
    parser = argparse.ArgumentParser(
        prog="taskmp study" if study is None else None,
        description=__doc__ if description is None else description,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(parser, study=study)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
