"""``python -m taskmp_drake``: the same as the ``taskmp`` command."""

import sys

from taskmp_drake.cli import main

if __name__ == "__main__":
    sys.exit(main())
