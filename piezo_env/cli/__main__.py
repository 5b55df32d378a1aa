"""``python -m piezo_env.cli``: the same as the ``piezo-lab`` console script."""

import sys

from .app import main

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
