"""``python -m octoolbox ...``: the ``octoolbox`` console script (:func:`octoolbox.cli.main`)."""

import sys

from .cli import main

sys.exit(main())
