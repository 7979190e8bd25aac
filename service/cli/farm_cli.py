"""The farm controls' options of the client commands: ``brass submit --name --label
--requires`` and ``brass jobs --label --since``. Values are checked here by the
server's own rules (:mod:`jobs.routing`), so a bad one is a usage error before
anything is sent."""

from __future__ import annotations

import argparse
import re
from datetime import UTC, datetime, timedelta

from jobs import routing

__all__ = ["add_list_options", "add_submit_options", "list_options", "since", "submit_options"]

_UNITS = {"s": 1, "m": 60, "h": 3600, "d": 86400}
_DURATION = re.compile(r"([0-9]+(?:\.[0-9]+)?)([smhd])")


def _checked(parse, what: str):
    def check(value: str):
        try:
            return parse(value, what=what)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    return check


def since(value: str) -> datetime:
    """``--since``: a duration back from now (``90s``, ``10m``, ``2h``, ``1d``) or an
    ISO 8601 time (UTC when it has no offset)."""
    if m := _DURATION.fullmatch(value.strip()):
        return datetime.now(UTC) - timedelta(seconds=float(m[1]) * _UNITS[m[2]])
    try:
        when = datetime.fromisoformat(value.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{value!r} is neither a duration (30s, 10m, 2h, 1d) nor an ISO 8601 time"
        ) from None
    return when if when.tzinfo else when.replace(tzinfo=UTC)


def _add_label_option(p: argparse.ArgumentParser, help: str) -> None:
    p.add_argument(
        "--label",
        action="append",
        type=_checked(routing.parse_labels, "--label"),
        metavar="KEY=VALUE",
        help=help,
    )


def _labels(args: argparse.Namespace) -> dict[str, str]:
    return {k: v for d in args.label or () for k, v in d.items()}


def add_submit_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--name", type=_checked(routing.check_name, "--name"), help="a name for the job")
    _add_label_option(p, "a label (repeat for several)")
    p.add_argument(
        "--requires",
        action="append",
        type=_checked(routing.parse_tags, "--requires"),
        metavar="TAGS",
        help="tags a worker must carry to run the job (comma-separated or repeated, e.g. fp64)",
    )


def submit_options(args: argparse.Namespace) -> dict:
    """``Client.submit``'s ``name``, ``labels`` and ``requires`` from the options."""
    requires = sorted({t for tags in args.requires or () for t in tags})
    return {"name": args.name, "labels": _labels(args), "requires": requires}


def add_list_options(p: argparse.ArgumentParser) -> None:
    _add_label_option(p, "only jobs with this label (repeat: all of them)")
    p.add_argument(
        "--since", type=since, metavar="WHEN", help="only jobs created since (10m, 2h, 1d, or ISO)"
    )


def list_options(args: argparse.Namespace) -> dict:
    """``Client.jobs``' ``label`` and ``created_after`` from the options."""
    return {"label": _labels(args) or None, "created_after": args.since}
