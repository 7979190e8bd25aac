"""``python -m service ...``: the ``brass`` command line."""

from service.cli import run

run()
