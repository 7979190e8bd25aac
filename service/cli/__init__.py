"""The ``brass`` command line: one module per command group.

- :mod:`service.cli.local`: ``render``, ``devices``, ``schema`` (this machine's renderer)
- :mod:`service.cli.server`: ``serve``, ``worker`` (the service's processes)
- :mod:`service.cli.client`: ``submit``, ``get``, ``cancel``, ``retry``, ``jobs``, ``workers``
  (over the HTTP API, on :class:`brass.Client`)
- :mod:`service.cli.progress`: the progress bar (rich) or plain lines
- :mod:`service.cli.common`: exit codes, error output and settings they share

Exit codes: 0 success, 1 a failed render or job or an unreachable device or
server, 2 a bad scene, argument or setting (named, never a traceback).
"""

from __future__ import annotations

import argparse

from service.cli import client, local, server
from service.cli.common import EXIT_USAGE, UsageError, fail

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="brass", description="Brass: a Phong ray tracer on OpenCL"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in (local, server, client):
        group.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except UsageError as exc:
        return fail(EXIT_USAGE, str(exc))
