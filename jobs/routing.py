"""Which worker may run which job: tags, requirements, names and labels.

A worker carries *tags* (``brass worker --tags fp64,big``, plus ``fp64`` when its
OpenCL device has ``cl_khr_fp64``); a job may *require* tags (``?requires=fp64``). A
worker claims only jobs whose every required tag is among its own
(:func:`claimable_clause`). A queued job that no live worker can run says so
(:func:`waiting_reason`): the API shows it as the job's ``waiting``.

Storage: a tag set is one string, the tags sorted, deduplicated and each followed and
preceded by a comma (``",big,fp64,"``; the empty set is ``""``). Tags cannot hold a
comma (:data:`TAG`), so "every tag of the job is among the worker's" is, in plain SQL
on SQLite and PostgreSQL alike: removing each of the worker's tags (``",t,"`` ->
``","``) from the job's string leaves ``","``. The tags are bound parameters, never
SQL text.

Labels are ``key=value`` pairs (a JSON object column); names are free text up to
:data:`MAX_NAME` characters. The limits below bound what a submission may store.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from datetime import UTC, datetime, timedelta, timezone

import sqlalchemy as sa

from jobs.schema import jobs as jobs_t
from jobs.schema import workers as workers_t
from jobs.tags import MAX_TAGS, TAG, _items, parse_tags

__all__ = [
    "FP64",
    "MAX_LABELS",
    "MAX_NAME",
    "MAX_TAGS",
    "check_name",
    "claimable_clause",
    "device_tags",
    "encode_tags",
    "job_columns",
    "decode_tags",
    "label_clause",
    "live_tag_sets",
    "parse_labels",
    "parse_tags",
    "parse_time",
    "waiting_reason",
]

LABEL_VALUE = re.compile(r"[A-Za-z0-9_.:/@+-]{0,64}")
"""A label value: up to 64 of letters, digits and ``_ . : / @ + -`` (no comma, no space)."""
# The same rules as OpenAPI patterns (the API's query parameters declare them).
TAG_PATTERN = "^" + TAG.pattern + "$"
LABEL_PATTERN = "^" + TAG.pattern + "=" + LABEL_VALUE.pattern + "$"
NAME_PATTERN = "^[^\\x00-\\x1f\\x7f]*$"
MAX_LABELS = 16
MAX_NAME = 200
FP64 = "fp64"
"""The tag a worker adds by itself when its device computes in double precision."""


def encode_tags(tags: Iterable[str]) -> str:
    """The stored form of a (valid) tag set: ``",a,b,"``, or ``""`` for none."""
    tags = sorted(set(tags))
    return f",{','.join(tags)}," if tags else ""


def decode_tags(stored: str | None) -> tuple[str, ...]:
    return tuple(t for t in (stored or "").split(",") if t)


def claimable_clause(worker_tags: Iterable[str]) -> sa.ColumnElement[bool]:
    """The jobs a worker carrying ``worker_tags`` may run: those whose every required
    tag is among them (a job requiring nothing: any worker). ``worker_tags`` must be
    valid tags (:func:`parse_tags`)."""
    requires = jobs_t.c.requires
    rest = requires
    for tag in sorted(set(worker_tags)):
        rest = sa.func.replace(rest, sa.literal(f",{tag},"), sa.literal(","))
    if rest is requires:
        return requires == ""
    return sa.or_(requires == "", rest == ",")


def device_tags(device) -> tuple[str, ...]:
    """The tags a worker adds for its OpenCL device (a ``pyopencl.Device``): ``fp64``
    when the device has ``cl_khr_fp64``."""
    extensions = getattr(device, "extensions", "") or ""
    return (FP64,) if "cl_khr_fp64" in extensions.split() else ()


def parse_labels(
    pairs: str | Iterable[str] | None, *, what: str = "labels", split: bool = True
) -> dict[str, str]:
    """``k=v`` pairs (in one string or several; each comma-separated unless ``split`` is
    False: then each value is one pair exactly) as a dict; a key given twice keeps its
    last value. ``ValueError`` naming the bad pair and the rule."""
    if pairs is None:
        return {}
    if isinstance(pairs, str):
        pairs = [pairs]
    out: dict[str, str] = {}
    for pair in _items(pairs, split):
        key, eq, value = pair.partition("=")
        if not eq or not TAG.fullmatch(key):
            raise ValueError(
                f"{what}: {pair[:40]!r} is not key=value with a key of 1 to 32 of "
                "a-z 0-9 _ . - (e.g. shot=sq010)"
            )
        if not LABEL_VALUE.fullmatch(value):
            raise ValueError(
                f"{what}: the value of {key!r} may have up to 64 of A-Z a-z 0-9 _ . : / @ + -"
            )
        out[key] = value
    if len(out) > MAX_LABELS:
        raise ValueError(f"{what}: {len(out)} labels, at most {MAX_LABELS}")
    return out


def check_name(name: str | None, *, what: str = "name") -> str | None:
    """A job's name: any text up to MAX_NAME characters without control characters."""
    if name is None:
        return None
    if len(name) > MAX_NAME:
        raise ValueError(f"{what}: {len(name)} characters, at most {MAX_NAME}")
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        raise ValueError(f"{what}: control characters (newlines, tabs, ...) are not allowed")
    return name


def job_columns(
    name: str | None, labels: Mapping[str, str] | None, requires: Iterable[str]
) -> dict:
    """A new job row's farm columns (valid values: :func:`check_name`,
    :func:`parse_labels`, :func:`parse_tags`)."""
    return {"name": name, "labels": dict(labels or {}), "requires": encode_tags(requires)}


def label_clause(labels: Mapping[str, str]) -> sa.ColumnElement[bool]:
    """Jobs carrying every ``key=value`` of ``labels`` (valid ones: :func:`parse_labels`)."""
    return sa.and_(
        sa.true(), *(jobs_t.c.labels[k].as_string() == v for k, v in sorted(labels.items()))
    )


_RFC3339 = re.compile(
    r"([0-9]{4})-([0-9]{2})-([0-9]{2})[Tt]([0-9]{2}):([0-9]{2}):([0-9]{2})(\.[0-9]+)?"
    r"([Zz]|[+-][0-9]{2}:[0-9]{2})"
)


def parse_time(text: str, *, what: str = "time") -> datetime:
    """An RFC 3339 time (``2026-12-15T10:00:00Z``, an offset or Z required) as an aware
    UTC datetime. A leap second counts as :59; times beyond Python's years 1 to 9999
    are clamped to them. ``ValueError`` naming ``what`` for anything else."""
    m = _RFC3339.fullmatch(text)
    try:
        if m is None:
            raise ValueError
        year, month, day, hour, minute, second = (int(g) for g in m.groups()[:6])
        micro = int((m[7] or ".0")[1:7].ljust(6, "0"))
        zone = UTC
        if m[8] not in ("Z", "z"):
            sign = -1 if m[8][0] == "-" else 1
            hours, minutes = int(m[8][1:3]), int(m[8][4:6])
            zone = timezone(sign * timedelta(hours=hours, minutes=minutes))
        local = datetime(max(year, 1), month, day, hour, minute, min(second, 59), micro, zone)
    except ValueError:
        raise ValueError(
            f"{what}: {text[:40]!r} is not an RFC 3339 time such as 2026-12-15T10:00:00Z"
        ) from None
    try:
        return local.astimezone(UTC)
    except OverflowError:
        return datetime.min.replace(tzinfo=UTC) if year < 5000 else datetime.max.replace(tzinfo=UTC)


def live_tag_sets(conn, now: datetime) -> list[tuple[str, ...]]:
    """The tag sets of the workers alive at ``now`` (``active``, their lease not run
    out), each set once."""
    rows = conn.execute(
        sa.select(workers_t.c.tags)
        .where(workers_t.c.state == "active", workers_t.c.lease_expires_at >= now)
        .distinct()
    ).scalars()
    return [decode_tags(s) for s in rows]


def waiting_reason(requires: Iterable[str], live: Iterable[Iterable[str]]) -> str | None:
    """Why no live worker can run a job requiring ``requires`` (``live``: their tag
    sets), or None if one can."""
    live = [set(tags) for tags in live]
    needed = set(requires)
    if not live:
        return "no live worker on this server: start one (brass worker, or brass serve --workers N)"
    if any(needed <= tags for tags in live):
        return None
    missing = min((needed - tags for tags in live), key=lambda m: (len(m), sorted(m)))
    return (
        f"no live worker carries tag(s) {', '.join(sorted(missing))} "
        f"(the job requires {', '.join(sorted(needed))}): start one with "
        f"brass worker --tags {','.join(sorted(needed))}"
    )
