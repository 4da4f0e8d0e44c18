"""``python -m taskmp_drake.cli``: the ``taskmp`` command (as ``python -m taskmp_drake``)."""

import sys

from taskmp_drake.cli import main

if __name__ == "__main__":
    sys.exit(main())
