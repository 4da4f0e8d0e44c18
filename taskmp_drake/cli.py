"""The ``taskmp`` command line.

Each sub-command lives in the module that owns its concept; that module provides
``add_arguments(parser)`` and ``run(args) -> int``. This file only lists them, so adding a
command is one line here and nothing else.
"""

import argparse
import sys
from importlib import import_module

# sub-command -> (module, one-line help)
COMMANDS = {
    "demo": ("taskmp_drake.quickdemo", "fit a ProMP to sampled arm trajectories and print it"),
    "demos": ("taskmp_drake.demos", "generate optimal via-point demonstrations for a task"),
    "study": ("taskmp_drake.study_cli", "run a study (single, combination, expert-learning)"),
}


def build_parser():
    parser = argparse.ArgumentParser(prog="taskmp", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        try:
            module = import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise
            continue  # a command whose module is not written yet is simply not offered
        p = sub.add_parser(name, help=help_text, description=module.__doc__)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 0
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
