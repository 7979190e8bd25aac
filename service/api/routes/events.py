"""``GET /v1/jobs/{id}/events`` and ``GET /v1/events``: Server-Sent Events streams of
job status, progress and frame changes (sse-starlette), backed by the events table
(:mod:`jobs.events`); and the API process's event hub and webhook deliverer
(:func:`start_background`).

Each SSE event is ``id: <events table id>``, ``event: status | progress | frame``,
``data: <JSON>`` (see :mod:`jobs.events` for the fields). A reconnect with
``Last-Event-ID: n`` gets every event after ``n``, no gap, no repeat. A new
connection to a job's stream without it first gets a ``status`` event of the job's
current state, whose id is the newest event's at that moment (so resuming from it
misses nothing). ``/v1/events`` without ``Last-Event-ID`` starts at the newest event
(no snapshot of every job). Keep-alive comments come every
``sse_keepalive_seconds``; at most ``sse_max_streams`` streams are open per API
process (503 beyond) and each is closed after ``sse_max_stream_seconds``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import re
import threading
from typing import Annotated

from fastapi import APIRouter, FastAPI, Header, Request
from sse_starlette import EventSourceResponse, ServerSentEvent
from starlette.concurrency import run_in_threadpool

from jobs import events
from jobs.models import Job, JobNotFound
from jobs.webhooks import Deliverer
from service.api.deps import SettingsDep, StoreDep
from service.api.routes.jobs import JobId
from service.problems import Problem, job_not_found, scrub_paths
from service.schemas import problem_responses
from service.settings import Settings

__all__ = ["router", "start_background"]

log = logging.getLogger("brass.service")

router = APIRouter(tags=["events"])

_ID = re.compile(r"[0-9]{1,19}")
READ_BATCH = 500
RETRY_MS = 1000  # the browser's EventSource waits this long before reconnecting

# One event of the stream, as SSE clients (and schemathesis) parse it.
_EVENT = {
    "type": "object",
    "properties": {
        "id": {"type": "string", "pattern": "^[0-9]+$"},
        "event": {"type": "string", "enum": list(events.KINDS)},
        "data": {"type": "string", "description": "JSON: the job's id, status, progress..."},
        "retry": {"type": "integer"},
    },
    "required": ["id", "event", "data"],
}
_STREAM = {
    200: {
        "description": "A Server-Sent Events stream (event: status, progress or frame; "
        "id: the event's, for Last-Event-ID; data: JSON)",
        "content": {"text/event-stream": {"schema": _EVENT}},
    }
}
# Typed str (not str | None) so that the document does not offer a null header.
LastEventId = Annotated[
    str,
    Header(
        alias="Last-Event-ID",
        max_length=19,
        pattern=r"^[0-9]{1,19}$",
        description="resume after this event id (the last `id:` received)",
    ),
]


def _after(last_event_id: str | None) -> int | None:
    if last_event_id is None:
        return None
    if not _ID.fullmatch(last_event_id.strip()):
        raise Problem(
            422,
            "Last-Event-ID: not an event id; send the last `id:` this server's stream gave",
            type="invalid-request",
            title="Invalid request parameters",
        )
    # Beyond any BIGINT id: nothing yet, as for the newest id.
    return min(int(last_event_id), 2**63 - 1)


def _status_of(job: Job) -> dict:
    """A ``status`` event's data from the job as it is now."""
    return {
        "id": job.id,
        "status": job.status.value,
        "progress": job.progress,
        "attempts": job.attempts,
        "error": job.error,
        "created_at": job.created_at.isoformat(),
        "started_at": job.started_at.isoformat() if job.started_at else None,
        "finished_at": job.finished_at.isoformat() if job.finished_at else None,
    }


def _sse(event_id: int, kind: str, data: dict) -> ServerSentEvent:
    if data.get("error"):
        data = {**data, "error": scrub_paths(data["error"])}
    return ServerSentEvent(
        json.dumps(data, separators=(",", ":")), event=kind, id=str(event_id), retry=RETRY_MS
    )


class _Streams:
    """The open streams of this process, bounded by ``sse_max_streams``."""

    def __init__(self, limit: int):
        self.limit, self.open = limit, 0

    def admit(self) -> None:
        if self.open >= self.limit:
            raise Problem(
                503,
                f"{self.open} event streams are open, the server's sse_max_streams; "
                "try again shortly or follow GET /v1/jobs/{id}",
                type="too-many-streams",
                title="Too many event streams",
                headers={"Retry-After": "5"},
            )
        self.open += 1


async def _follow(request: Request, after: int, job_id: str | None, first=None):
    """The stream's events: ``first``, then every event after ``after`` as it comes."""
    app = request.app
    settings: Settings = app.state.settings
    hub: events.EventHub = app.state.event_hub
    loop = asyncio.get_running_loop()
    deadline = loop.time() + settings.sse_max_stream_seconds
    try:
        if first is not None:
            yield first
        with hub.subscribe() as woken:
            while (left := deadline - loop.time()) > 0:
                woken.clear()  # before reading: a commit after the read still wakes us
                batch = await run_in_threadpool(
                    events.read_after, app.state.store.db, after, job_id=job_id, limit=READ_BATCH
                )
                for e in batch:
                    yield _sse(e.id, e.kind, e.data)
                    after = e.id
                if len(batch) == READ_BATCH:
                    continue
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(woken.wait(), timeout=min(hub.poll_seconds, left))
    finally:
        app.state.event_streams.open -= 1


def _response(request: Request, settings: Settings, content) -> EventSourceResponse:
    return EventSourceResponse(
        content,
        ping=settings.sse_keepalive_seconds,
        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
    )


@router.get(
    "/jobs/{job_id}/events",
    response_class=EventSourceResponse,
    responses={**_STREAM, **problem_responses(401, 404, 422, 503)},
)
async def job_events(
    request: Request,
    job_id: JobId,
    settings: SettingsDep,
    store: StoreDep,
    last_event_id: LastEventId = None,
):
    """Follow one job: its status, progress and frames as Server-Sent Events."""
    after = _after(last_event_id)
    first = None
    try:
        if after is None:
            # The newest id first, then the state: an event after that id may repeat
            # what the state shows already, but none is missed.
            after = await run_in_threadpool(events.last_id, store.db)
            job = await run_in_threadpool(store.get, job_id)
            first = _sse(after, "status", _status_of(job))
        else:
            await run_in_threadpool(store.get, job_id)
    except JobNotFound:
        raise job_not_found(job_id) from None
    request.app.state.event_streams.admit()
    return _response(request, settings, _follow(request, after, job_id, first))


@router.get(
    "/events",
    response_class=EventSourceResponse,
    responses={**_STREAM, **problem_responses(401, 422, 503)},
)
async def all_events(
    request: Request, settings: SettingsDep, store: StoreDep, last_event_id: LastEventId = None
):
    """Follow every job's status, progress and frames as Server-Sent Events."""
    after = _after(last_event_id)
    if after is None:
        after = await run_in_threadpool(events.last_id, store.db)
    request.app.state.event_streams.admit()
    return _response(request, settings, _follow(request, after, None))


def start_background(app: FastAPI) -> contextlib.ExitStack:
    """Start the event hub (the streams' wake-ups), the webhook deliverer (when a
    ``webhook_secret`` is set) and the events' expiry; the stack closes them."""
    settings: Settings = app.state.settings
    db = app.state.store.db
    stack = contextlib.ExitStack()
    hub = app.state.event_hub = events.EventHub(db)
    app.state.event_streams = _Streams(settings.sse_max_streams)
    hub.start()
    stack.callback(hub.close)
    if settings.webhook_secret is not None:
        wake = threading.Event()
        hub.thread_waiters.append(wake)
        deliverer = Deliverer(
            db,
            secret=settings.webhook_secret.get_secret_value(),
            schemes=settings.webhook_allowed_schemes,
            allowed_hosts=settings.webhook_allowed_hosts,
            deadline_seconds=settings.webhook_deadline_seconds,
            backoff_seconds=settings.webhook_backoff_seconds,
            max_backoff_seconds=settings.webhook_max_backoff_seconds,
            timeout_seconds=settings.webhook_timeout_seconds,
            wake=wake,
            scrub=scrub_paths,
        )
        deliverer.start()
        stack.callback(deliverer.close)
    return stack


async def expiry_loop(app: FastAPI) -> None:
    """Delete events past ``events_retention_seconds``, every ``expiry_interval_seconds``."""
    settings: Settings = app.state.settings
    while True:
        try:
            await run_in_threadpool(
                events.prune, app.state.store.db, settings.events_retention_seconds
            )
        except Exception:  # try again next time; this must not stop the API
            log.exception("event expiry failed")
        await asyncio.sleep(settings.expiry_interval_seconds)
