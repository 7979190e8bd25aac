"""The farm controls' query parameters of ``/v1/jobs`` (submit: ``name``, ``labels``,
``requires``; list: ``label``, ``created_after``, ``created_before``) and a job's
``waiting``. The rules are :mod:`jobs.routing`'s; a refusal is a 422 naming the
parameter."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Annotated

from fastapi import Query, Request

from jobs import routing
from jobs.models import Job, JobStatus
from kernels.scene import FieldError
from service.problems import Problem

__all__ = [
    "LabelFilter",
    "LabelsQuery",
    "NameQuery",
    "RequiresQuery",
    "TimeFilter",
    "fingerprint",
    "invalid_query",
    "list_filters",
    "submit_values",
    "waiting",
]


def _each(pattern: str, most: int) -> dict:
    """The OpenAPI constraints of a repeatable parameter: each value matches
    ``pattern``, at most ``most`` of them (for the document: the check is ours, so that
    a refusal names the rule)."""
    return {"items": {"type": "string", "pattern": pattern}, "maxItems": most}


NameQuery = Annotated[
    str | None,
    Query(
        max_length=routing.MAX_NAME,
        description="a name for the job (≤ 200 characters, no control characters)",
        json_schema_extra={"pattern": routing.NAME_PATTERN},
    ),
]


def _repeated(description: str, pattern: str, most: int):
    """A repeatable query parameter whose values match ``pattern``, at most ``most``."""
    return Annotated[
        list[str] | None, Query(description=description, json_schema_extra=_each(pattern, most))
    ]


LabelsQuery = _repeated(
    "a key=value label; repeat the parameter for more (≤ 16; keys of a-z 0-9 _ . -, "
    "values of ≤ 64 of A-Z a-z 0-9 _ . : / @ + -)",
    routing.LABEL_PATTERN,
    routing.MAX_LABELS,
)
RequiresQuery = _repeated(
    "a tag a worker must carry to run the job; repeat the parameter for more (≤ 16, "
    "each 1 to 32 of a-z 0-9 _ . -)",
    routing.TAG_PATTERN,
    routing.MAX_TAGS,
)
LabelFilter = _repeated(
    "only jobs with this key=value label; repeated: all of them",
    routing.LABEL_PATTERN,
    routing.MAX_LABELS,
)
TimeFilter = Annotated[
    str | None,
    Query(
        description="an RFC 3339 time with its offset, e.g. 2026-12-15T10:00:00Z (exclusive)",
        max_length=64,
        json_schema_extra={"format": "date-time"},
    ),
]


def invalid_query(name: str, message: str) -> Problem:
    return Problem(
        422,
        message,
        type="invalid-request",
        title="Invalid request parameters",
        errors=[FieldError(f"query.{name}", message)],
    )


def _checked(name: str, parse, value, **kw):
    try:
        return parse(value, what=name, **kw)
    except ValueError as exc:
        raise invalid_query(name, str(exc)) from None


def submit_values(name: str | None, labels: list[str] | None, requires: list[str] | None) -> dict:
    """``JobStore.submit``'s ``name``, ``labels`` and ``requires`` from the query."""
    return {
        "name": _checked("name", routing.check_name, name),
        "labels": _checked("labels", routing.parse_labels, labels, split=False),
        "requires": _checked("requires", routing.parse_tags, requires, split=False),
    }


def fingerprint(values: dict) -> dict:
    """The submit values an Idempotency-Key compares (JSON-ready, empty ones left out)."""
    out = {**values, "requires": list(values["requires"])}
    return {k: v for k, v in out.items() if v}


def _time(name: str, text: str | None, *, after: bool = False) -> datetime | None:
    """The time ``text`` at the job JSON's millisecond precision: "after T" is after
    every time the API shows as T (the store keeps microseconds), so a job's own
    ``created_at`` leaves it out."""
    if text is None:
        return None
    value = _checked(name, routing.parse_time, text)
    value = value.replace(microsecond=value.microsecond // 1000 * 1000)
    if after and value < datetime.max.replace(tzinfo=UTC) - timedelta(milliseconds=1):
        value += timedelta(microseconds=999)
    return value


def list_filters(
    label: list[str] | None, created_after: str | None, created_before: str | None
) -> dict:
    """``JobStore.list``'s ``labels``, ``created_after`` and ``created_before``."""
    return {
        "labels": _checked("label", routing.parse_labels, label, split=False),
        "created_after": _time("created_after", created_after, after=True),
        "created_before": _time("created_before", created_before),
    }


def waiting(request: Request, job: Job) -> str | None:
    """Why no live worker can run ``job`` (queued only), else None. The live workers'
    tags are read once per request (a list of jobs asks once)."""
    if job.status is not JobStatus.QUEUED:
        return None
    state = request.state
    live = getattr(state, "live_tags", None)
    if live is None:
        live = state.live_tags = request.app.state.store.live_tags()
    return routing.waiting_reason(job.requires, live)
