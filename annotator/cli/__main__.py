"""``python -m annotator.cli``: the same as the ``annotate`` command."""

import sys

from annotator.cli import main

sys.exit(main())
