"""``python -m rephoto.cli``: the same as the ``rephoto`` console script."""

import sys

from rephoto.cli import main

sys.exit(main())
