"""``python -m quadtune``: the command line (:func:`quadtune.app.cli.main`)."""

import sys

from quadtune.app.cli import main

if __name__ == "__main__":
    sys.exit(main())
