"""House metrics of the package: modules over 700 lines and functions over 100 lines.

    python tools/house_metrics.py            # lists the offenders, exit 1 if any
    python tools/house_metrics.py --all      # every module's line count

A function's length counts its whole body including the docstring (``end_lineno - lineno + 1``
of the ``def``), nested functions inside it included.
"""

import ast
import sys
from pathlib import Path

MAX_MODULE_LINES = 700
MAX_FUNCTION_LINES = 100
ROOT = Path(__file__).resolve().parents[1] / "taskmp_drake"


def offenders(root=ROOT):
    modules, functions = [], []
    for path in sorted(root.rglob("*.py")):
        text = path.read_text()
        n = len(text.splitlines())
        rel = str(path.relative_to(root.parent))
        if n > MAX_MODULE_LINES:
            modules.append((n, rel))
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    functions.append((length, f"{rel}:{node.lineno} {node.name}"))
    return sorted(modules, reverse=True), sorted(functions, reverse=True)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if "--all" in argv:
        for path in sorted(ROOT.rglob("*.py")):
            print(len(path.read_text().splitlines()), path.relative_to(ROOT.parent))
    modules, functions = offenders()
    for n, rel in modules:
        print(f"module over {MAX_MODULE_LINES} lines: {rel} ({n})")
    for n, where in functions:
        print(f"function over {MAX_FUNCTION_LINES} lines: {where} ({n})")
    print(f"{len(modules)} modules over {MAX_MODULE_LINES}, {len(functions)} functions over "
          f"{MAX_FUNCTION_LINES}")
    return 1 if modules or functions else 0


if __name__ == "__main__":
    sys.exit(main())
