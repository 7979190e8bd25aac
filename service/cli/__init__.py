"""The ``brass`` command line: one module per command group.

- :mod:`service.cli.local`: ``render``, ``devices``, ``schema`` (this machine's renderer)
- :mod:`service.cli.server`: ``serve``, ``worker`` (the service's processes)
- :mod:`service.cli.client`: ``submit``, ``get``, ``cancel``, ``retry``, ``jobs``, ``workers``
  (over the HTTP API, on :class:`brass.Client`)
- :mod:`service.cli.progress`: the progress bar (rich) or plain lines
- :mod:`service.cli.common`: exit codes, error output and settings they share

Exit codes: 0 success, 1 a failed render or job or an unreachable device or
server, 2 a bad scene, argument or setting (named, never a traceback).

``main`` imports only the group module of the command given (``brass render``
loads neither the server's nor the client's modules); ``brass --help`` and an
unknown command load every group, so argparse can list them all.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from service.cli.common import EXIT_USAGE, UsageError, fail

__all__ = ["COMMANDS", "GROUPS", "build_parser", "main"]

# The command groups in the order ``brass --help`` lists them.
GROUPS = ("local", "server", "client")

# command -> the group module that registers it (tests check this against register()).
COMMANDS = {
    "render": "local",
    "devices": "local",
    "schema": "local",
    "serve": "server",
    "worker": "server",
    "submit": "client",
    "get": "client",
    "cancel": "client",
    "retry": "client",
    "jobs": "client",
    "workers": "client",
}


def build_parser(groups: tuple[str, ...] = GROUPS) -> argparse.ArgumentParser:
    """The ``brass`` parser with the subcommands of ``groups`` (default: all)."""
    parser = argparse.ArgumentParser(
        prog="brass", description="Brass: a Phong ray tracer on OpenCL"
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in groups:
        importlib.import_module(f"service.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # The command is the first argument: ``brass`` has no options of its own but -h.
    group = COMMANDS.get(argv[0]) if argv else None
    args = build_parser((group,) if group else GROUPS).parse_args(argv)
    try:
        return args.func(args)
    except UsageError as exc:
        return fail(EXIT_USAGE, str(exc))
