"""``python -m service.cli ...``: the same as ``python -m service ...``."""

from service.cli import run

run()
