"""``python -m service.cli ...``: the same as ``python -m service ...``."""

import sys

from service.cli import main

sys.exit(main())
