"""``python -m warpmuscle.cli`` runs the ``warpmuscle`` command line."""

import sys

from . import main

sys.exit(main())
