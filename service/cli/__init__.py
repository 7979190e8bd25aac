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
unknown command load every group, so argparse can list them all. ``run`` is the
process's entry point (the ``brass`` script, ``python -m service``).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys

from service.cli.common import EXIT_USAGE, UsageError, fail

__all__ = ["COMMANDS", "GROUPS", "build_parser", "main", "run"]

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
    "priority": "client",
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


def run() -> None:
    """``brass``'s process: ``main`` on ``sys.argv``, then exit with its status.

    After a command of the ``local`` group (render, devices, schema) the process ends
    at once (``os._exit``, after flushing stdout and stderr) instead of through the
    interpreter's teardown of numpy, pyopencl and PoCL, which took longer than the
    rest of the exit (``docs/benchmarks.md``, "``brass render`` whole process").
    Nothing is left to do then: the image is written, fsynced and renamed into place,
    and those commands hold no other resource. The other commands exit normally.

    Those commands also run with pydantic's plugins off (``PYDANTIC_DISABLE_PLUGINS``,
    unless the environment sets it): looking for plugins reads the metadata of
    every installed distribution when the first scene model is built."""
    local = bool(sys.argv[1:]) and COMMANDS.get(sys.argv[1]) == "local"
    if local:
        os.environ.setdefault("PYDANTIC_DISABLE_PLUGINS", "__all__")
    code = main()
    if local:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError, ValueError):  # a closed pipe or stream
                stream.flush()
        os._exit(code)
    sys.exit(code)
