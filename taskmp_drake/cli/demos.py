"""``taskmp demos``: generate (or load) a demonstration set from the command line.

Only the argument parsing is imported for ``taskmp demos --help``; the solver is imported inside
:func:`run`.
"""

import os
import time
from pathlib import Path

import numpy as np

from taskmp_drake.fileio import available_memory, check_writable_dir

def _int_at_least(minimum):
    """argparse type: an integer >= minimum (argparse names the option in its one-line error)."""
    import argparse

    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value

    parse.__name__ = f"integer >= {minimum}"
    return parse


def _folder(text):
    """argparse type: a folder path that is not an existing non-folder (created when needed)."""
    import argparse

    if not text:
        raise argparse.ArgumentTypeError("expected a folder path, got an empty string")
    path = Path(text).expanduser()
    for parent in (path, *path.parents):  # the first existing ancestor must be a folder
        if parent.exists() or parent.is_symlink():
            if not parent.is_dir():
                raise argparse.ArgumentTypeError(
                    f"expected a folder, but {str(parent)!r} exists and is not a folder")
            break
    return path


def add_arguments(parser):
    """Arguments of ``taskmp demos``; every value is checked here, before any work starts."""
    from taskmp_drake.demos import POLISH_MODES
    from taskmp_drake.tasks import SPATIAL_KINDS, TASKS

    parser.add_argument("--task", required=True, choices=sorted(TASKS) + sorted(SPATIAL_KINDS),
                        help="task to demonstrate (a name of the task registry tasks.TASKS; "
                             "pose, position, orientation: the spatial tasks, e.g. with --model)")
    parser.add_argument("--model", default=None, metavar="FILE",
                        help="the arm: a .urdf or .sdf file (a serial chain of revolute joints "
                             "with limits) or a shipped model (iiwa14, ur5e); spatial tasks only; "
                             "default the task's own arm")
    parser.add_argument("--ee-frame", default=None, metavar="F",
                        help="end-effector frame of --model (default: the shipped model's, else "
                             "'ee')")
    parser.add_argument("--n", type=_int_at_least(1), required=True,
                        help="number of demonstrations (>= 1)")
    parser.add_argument("--seed", type=_int_at_least(0), default=0, help="random seed (>= 0)")
    parser.add_argument("--out", type=_folder, default=None, help="directory to write the .npz into")
    parser.add_argument("--n-starts", type=_int_at_least(1), default=None,
                        help="random starts per demonstration (>= 1; default max(8, n - m) rounded "
                             "up to even, n joints, m constraint rows)")
    parser.add_argument("--n-basis", type=_int_at_least(1), default=10,
                        help="basis functions per joint (>= 1)")
    parser.add_argument("--n-jobs", type=_int_at_least(1), default=os.cpu_count() or 1,
                        help="worker processes (>= 1)")
    parser.add_argument("--polish", choices=POLISH_MODES, default="certify",
                        help="Drake step after the numpy solve: certify (Drake-plant check of every "
                             "demo, SNOPT where the Newton-KKT certificate fails), snopt (SNOPT "
                             "polish of every demo and the check), verify (the check only), none")
    parser.add_argument("--cache-dir", type=_folder, default=None,
                        help="cache folder (default $TASKMP_CACHE_DIR, else the user cache "
                             "directory)")
    parser.add_argument("--no-cache", action="store_true", help="always recompute")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args):
    """Generate (or load) a demo set, print a summary, optionally write it to ``--out``."""
    check_demo_count(args.n)
    if args.out:
        check_writable_dir(args.out)  # before the work, not after it
    from taskmp_drake import demos as D  # the solver, imported only for a run
    from taskmp_drake.tasks import SPATIAL_KINDS

    t0 = time.perf_counter()
    task = args.task
    if args.model is not None or args.ee_frame is not None or task in SPATIAL_KINDS:
        from taskmp_drake.tasks import task_on_model

        task = task_on_model(args.task, args.model, args.ee_frame)
    demos = D.generate_demos(
        task, args.n, args.seed, n_basis=args.n_basis, n_starts=args.n_starts,
        n_jobs=args.n_jobs, cache_dir=args.cache_dir, progress=not args.quiet, polish=args.polish,
        use_cache=not args.no_cache,
    )
    wall = time.perf_counter() - t0
    print(summary(demos))
    print(f"wall time {wall:.2f} s (includes cache load/save)")
    if args.out:
        out = Path(args.out) / f"demos_{args.task}_n{args.n}_seed{args.seed}.npz"
        try:
            demos.save(out)
        except OSError as exc:
            raise SystemExit(f"taskmp demos: error: cannot write {out}: "
                             f"{exc.strerror or exc}") from None
        print(f"wrote {out}")
    return 0


#: a lower bound on the bytes one demonstration holds (2 joints, 100 times: Q and its weights)
_MIN_DEMO_BYTES = 8 * (100 * 2 + 2 * 2 + 8)


def check_demo_count(n, available=None):
    """ValueError when ``n`` demonstrations cannot fit in the available memory (lower bound)."""
    available = available_memory() if available is None else available
    need = int(n) * _MIN_DEMO_BYTES
    if need > available:
        raise ValueError(f"--n {n} needs at least {need / 2**30:.3g} GiB for the demonstrations; "
                         f"{available / 2**30:.3g} GiB of memory are available")


def summary(demos):
    """A few lines describing a :class:`DemoSet`."""
    from taskmp_drake.arm_models import SPATIAL_MODELS

    meta = demos.metadata
    c = demos.costs
    lines = [
        f"task {meta['task']['name']} ({meta['arm']['n_links']} links), n = {len(demos)}, "
        f"seed {meta['seed']}",
        f"failures replaced: {meta['failures']['n_replaced']}",
        f"cost int|q''|^2: min {c.min():.4g}  median {np.median(c):.4g}  max {c.max():.4g}",
        f"warm-start passes improved {100 * meta['warm_start']['improved_fraction']:.1f} % of demos "
        f"(per pass: {meta['warm_start']['passes']})",
        f"generation time {meta['timings']['total']:.2f} s "
        f"({1e3 * meta['timings']['per_demo']:.2f} ms per demo)",
    ]
    if meta["task"].get("model") not in (None, "iiwa14"):
        lines.insert(1, f"arm {meta['task']['model']} (end-effector frame "
                        f"{meta['task'].get('ee_frame', SPATIAL_MODELS.get(meta['task']['model'], {}).get('ee_frame', 'ee'))}"
                        f"), rest posture {np.round(meta['task'].get('q_rest', [0.0] * demos.q_v.shape[1]), 4).tolist()}")
    if meta["task"]["name"] == "task1":
        rho = np.corrcoef(demos.X.T)[0, 1]
        lines.append(f"correlation of y_11 and y_ee: {rho:+.3f}; std {demos.X.std(axis=0).round(3).tolist()}")
    return "\n".join(lines)
