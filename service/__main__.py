"""``python -m service ...``: the ``brass`` command line."""

import sys

from service.cli import main

sys.exit(main())
