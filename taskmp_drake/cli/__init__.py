"""The ``taskmp`` command line (also ``python -m taskmp_drake``).

Each sub-command has its module (``taskmp_drake.cli.<command>``); that module provides
``add_arguments(parser)`` and ``run(args) -> int``, and may set ``CLI_DESCRIPTION`` (plain text)
for its ``--help`` page. This file lists them, so adding a command is one line here.

The command owns its process, so unlike ``import taskmp_drake`` it may configure it: BLAS is
pinned (one thread, or ``$TASKMP_BLAS_THREADS``; workers inherit it) and matplotlib gets the
headless Agg backend before any figure is drawn. Expected failures — bad arguments (``ValueError``,
``TypeError``), file-system errors (``OSError``, e.g. a full disk or a read-only folder, and the
sweep's ``StoreWriteError``) and a busy run folder (:class:`taskmp_drake.fileio.LockedError`) —
end with ONE line on stderr and exit status 2; ``--debug`` shows the traceback instead. Anything
else is a bug and keeps its traceback.
"""

import argparse
import os
import sys
from importlib import import_module
from taskmp_drake import __version__
from taskmp_drake._threads import pin_blas_threads
from taskmp_drake.fileio import LockedError

# sub-command -> (module, one-line help)
COMMANDS = {
    "demo": ("taskmp_drake.cli.demo",
             "fit a ProMP to sampled 7-joint trajectories (no Drake), condition it, print it"),
    "demos": ("taskmp_drake.cli.demos", "generate optimal via-point demonstrations for a task"),
    "study": ("taskmp_drake.cli.study", "run a study: single, combination, expert-learning, composition or all"),
    "logs": ("taskmp_drake.cli.logs", "summarise a run's logs (MCAP topics, Rerun entities)"),
}

DESCRIPTION = (
    "Task-dependent probabilistic movement primitives (TaskMPs) on Drake: generate optimal "
    "demonstrations, fit and combine models, and run the studies of the thesis 'Combination of "
    "Movement Primitives for Robotics'. Run 'taskmp COMMAND --help' for a command's options."
)

EXIT_USAGE = 2  # argparse's own status for bad arguments; used for every expected failure
EXIT_TERMINATED = 128 + 15  # the shell's status for a process ended by SIGTERM


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is, like Ctrl-C: every cleanup path that handles an
    interrupt (workers cancelled, logs closed without promoting, finished cells kept) runs."""


def _raise_terminated(signum, frame):
    raise Terminated()


def _install_sigterm():
    """SIGTERM behaves like SIGINT (main thread only; a host's own handler is replaced only by
    the command, never on import)."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_terminated)


def _version():
    return __version__


ALL = object()  # build_parser(ALL): every command's full parser


def command_of(argv):
    """The sub-command ``argv`` asks for (its first non-option word), or None."""
    for word in argv:
        if word == "--":
            return None
        if not word.startswith("-"):
            return word if word in COMMANDS else None
    return None


def build_parser(command=ALL):
    """The argument parser; ``command`` (a name, None or :data:`ALL`) is the one sub-command whose
    module is imported and whose options are added (the others are listed by name and help
    only), so ``taskmp --help`` and ``taskmp COMMAND --help`` load no heavy module they do not
    need. The default builds every command in full."""
    parser = argparse.ArgumentParser(prog="taskmp", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"taskmp_drake {_version()}",
                        help="print the package version and exit")
    parser.add_argument("--debug", action="store_true",
                        help="show the full traceback of an error instead of one line")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        if command is not ALL and name != command:
            sub.add_parser(name, help=help_text)  # listed only; never run unbuilt
            continue
        module = import_module(module_name)
        description = getattr(module, "CLI_DESCRIPTION", None) or help_text[0].upper() + help_text[1:] + "."
        p = sub.add_parser(name, help=help_text, description=description,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def configure_process():
    """What an entry point (not the library) decides: BLAS threads and a headless backend."""

    pin_blas_threads()
    os.environ["MPLBACKEND"] = "Agg"  # read by matplotlib at import: figures are files, no display
    if "matplotlib" in sys.modules:  # already imported by a host (python -m inside a session)
        sys.modules["matplotlib"].use("Agg")


def _expected():
    """The exception types that end a command with one line (the sweep's only if it was loaded)."""
    sweep = sys.modules.get("taskmp_drake.sweep")
    extra = (sweep.StoreWriteError,) if sweep is not None else ()
    return (ValueError, TypeError, OSError, LockedError) + extra


def _one_line(exc):
    """``<Type>: <message>`` on one line (multi-line messages are joined)."""
    text = " ".join(str(exc).split()) or repr(exc)
    if isinstance(exc, OSError) and exc.filename is not None and str(exc.filename) not in text:
        text = f"{text}: {exc.filename}"
    return f"{type(exc).__name__}: {text}"


def main(argv=None):
    """Run ``taskmp``; returns the exit status (0 success, 2 expected failure, 130 interrupted,
    143 terminated by SIGTERM)."""

    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv  # known before parsing, so parser-building errors obey it too
    try:
        parser = build_parser(command_of(argv))
        args = parser.parse_args(argv)
        if not getattr(args, "command", None):
            parser.print_help()
            return 0
        configure_process()
        _install_sigterm()
        return int(args._run(args) or 0)
    except Terminated:
        if debug:
            raise
        print("taskmp: terminated (SIGTERM); run the same command again to resume", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        if debug:
            raise
        print("taskmp: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if debug or not isinstance(exc, _expected()):
            raise
        print(f"taskmp: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
