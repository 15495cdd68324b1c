"""``python -m services.impctl``: the same as the ``impctl`` console script."""

import sys

from services.impctl.cli import main

if __name__ == "__main__":
    sys.exit(main())
