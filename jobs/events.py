"""The events table: every change of a job's status, its progress and its frames, in
order, for the SSE streams (``GET /v1/jobs/{id}/events``, ``GET /v1/events``).

Writers call :func:`emit` (or :func:`emit_status` / :func:`emit_progress`) *inside*
the transaction that makes the change, as its last statement: the event commits
with the change or not at all. An event's ``id`` is the stream's ``Last-Event-ID``:
a reader that has seen id ``n`` asks for ``id > n`` (:func:`read_after`) and misses
nothing, because ids become visible in increasing order:

* SQLite: every write transaction holds the database's write lock from its start.
* PostgreSQL: :func:`emit` takes a transaction-level advisory lock before the id is
  drawn, held to the commit, so a transaction that draws a later id commits later.
  (It is why emit comes last: the lock is then held for no more than the commit.)

Wake-ups: a commit with events sends ``NOTIFY brass_events`` (PostgreSQL) or wakes
the sockets of ``<the queue's wake-up directory>-ev`` (a SQLite file);
:class:`EventHub` listens on one thread per process and wakes the streams waiting in
it. Readers look again every :attr:`EventHub.poll_seconds` anyway.

Event data (a JSON object) is a subset of the job JSON of api.md: ``status`` events
carry ``id status progress attempts error created_at started_at finished_at``;
``progress`` events ``id status progress``; ``frame`` events what
:func:`emit` is given (``id`` added).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from jobs import outbox
from jobs.backends import WAKE_ALSO, PostgresBackend, SQLiteBackend, backend_for
from jobs.db import Database
from jobs.models import FINISHED, JobStatus
from jobs.schema import events as events_t
from jobs.schema import jobs as jobs_t
from jobs.wakeups import PgListener, SocketListener

__all__ = [
    "CHANNEL",
    "KINDS",
    "Event",
    "EventHub",
    "emit",
    "emit_progress",
    "emit_status",
    "last_id",
    "prune",
    "read_after",
]

log = logging.getLogger("brass.events")

CHANNEL = "brass_events"
KINDS = ("status", "progress", "frame")
PROGRESS_SECONDS = 0.25
"""At most one progress event per job per this many seconds (per worker process)."""
_EVENTS_LOCK = 0x62726576  # "brev"
_STATUS_COLUMNS = (
    "id",
    "status",
    "progress",
    "attempts",
    "error",
    "created_at",
    "started_at",
    "finished_at",
)


@dataclass(frozen=True)
class Event:
    id: int
    job_id: str
    kind: str
    data: dict
    created_at: datetime


def _wake_dir(conn: Connection) -> Path | None:
    """The SQLite file's events wake-up directory; None for PostgreSQL or in-memory."""
    backend = backend_for(conn.engine.url.render_as_string(hide_password=False))
    queue_dir = backend._wake_dir() if isinstance(backend, SQLiteBackend) else None
    return None if queue_dir is None else queue_dir.with_name(queue_dir.name + "-ev")


def emit(conn: Connection, job_id: str, kind: str, data: dict) -> None:
    """Append an event for ``job_id`` in ``conn``'s write transaction (call it last
    in the transaction, after every row lock it takes). ``kind``: one of
    :data:`KINDS`; ``data``: a JSON object (``id`` is set to the job's). The tasks
    work emits ``frame`` events with this: ``emit(conn, job_id, "frame", {...})``."""
    if kind not in KINDS:
        raise ValueError(f"event kind {kind!r}: use one of {', '.join(KINDS)}")
    if conn.dialect.name == "postgresql":
        conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": _EVENTS_LOCK})
        conn.execute(sa.text("SELECT pg_notify(:channel, '')"), {"channel": CHANNEL})
    elif (directory := _wake_dir(conn)) is not None:
        conn.execution_options(**{WAKE_ALSO: (directory,)})
    conn.execute(
        events_t.insert().values(
            job_id=job_id,
            kind=kind,
            data={**data, "id": job_id},
            created_at=outbox.db_clock(conn),
        )
    )


def _job_summary(conn: Connection, job_id: str):
    cols = [jobs_t.c[name] for name in _STATUS_COLUMNS]
    return conn.execute(sa.select(*cols, jobs_t.c.notify_url).where(jobs_t.c.id == job_id)).first()


def status_data(row) -> dict:
    """The data of a ``status`` event from a row with :data:`_STATUS_COLUMNS`."""
    m = row._mapping
    data = {name: m[name] for name in _STATUS_COLUMNS}
    for name in ("created_at", "started_at", "finished_at"):
        data[name] = data[name].isoformat() if data[name] is not None else None
    return data


def emit_status(conn: Connection, job_id: str) -> None:
    """A ``status`` event with the job's state as ``conn``'s transaction leaves it;
    for a finished job with a ``notify_url``, its webhook is queued in the outbox in
    the same transaction (:func:`jobs.outbox.enqueue`). Call it last, after every
    write of the transition."""
    row = _job_summary(conn, job_id)
    if row is None:
        return
    data = status_data(row)
    emit(conn, job_id, "status", data)
    if row.notify_url and JobStatus(row.status) in FINISHED:
        outbox.enqueue(conn, job_id, row.notify_url, data, outbox.db_clock(conn))


_last_progress: dict[str, float] = {}
_progress_lock = threading.Lock()


def _progress_due(job_id: str) -> bool:
    now = time.monotonic()
    with _progress_lock:
        if now - _last_progress.get(job_id, -1e9) < PROGRESS_SECONDS:
            return False
        if len(_last_progress) > 1000:  # jobs long finished
            for key in [k for k, t in _last_progress.items() if now - t > 60]:
                del _last_progress[key]
        _last_progress[job_id] = now
        return True


def emit_progress(conn: Connection, job_id: str, progress: float) -> None:
    """A ``progress`` event, unless this process wrote one for the job less than
    :data:`PROGRESS_SECONDS` ago (the heartbeat calls it at each write)."""
    if _progress_due(job_id):
        progress = min(max(float(progress), 0.0), 1.0)
        emit(conn, job_id, "progress", {"status": JobStatus.RUNNING.value, "progress": progress})


def read_after(
    db: Database, after: int, *, job_id: str | None = None, limit: int = 500
) -> list[Event]:
    """Events with ``id > after``, oldest first (of ``job_id`` only, if given)."""
    stmt = sa.select(events_t).where(events_t.c.id > after).order_by(events_t.c.id).limit(limit)
    if job_id is not None:
        stmt = stmt.where(events_t.c.job_id == job_id)
    return [Event(r.id, r.job_id, r.kind, r.data, r.created_at) for r in db.all(stmt)]


def last_id(db: Database) -> int:
    """The newest event's id (0 when there is none)."""
    return db.all(sa.select(sa.func.coalesce(sa.func.max(events_t.c.id), 0)))[0][0]


def prune(db: Database, older_than_seconds: float) -> int:
    """Delete events older than ``older_than_seconds`` (a stream resuming from one of
    them starts after the gap), and the webhook deliveries that ended (delivered or
    given up) as long ago; how many events."""

    def delete(_):
        with db.write() as conn:
            cutoff = outbox.db_clock(conn) - timedelta(seconds=older_than_seconds)
            outbox.prune_ended(conn, cutoff)
            return conn.execute(events_t.delete().where(events_t.c.created_at < cutoff)).rowcount

    return db.run(delete)


class EventHub:
    """One listener per process for new events, shared by every stream.

    :meth:`subscribe` gives an ``asyncio.Event`` set (on its loop) whenever events
    may have been committed; the stream clears it *before* reading, so a commit
    between its read and its wait still wakes it. Without a listener (an in-memory
    SQLite) nothing sets it: the streams look every ``poll_seconds``."""

    def __init__(self, db: Database, *, poll_seconds: float = 1.0):
        self.db = db
        self.poll_seconds = poll_seconds
        self._waiters: set[tuple[asyncio.AbstractEventLoop, asyncio.Event]] = set()
        self.thread_waiters: list[threading.Event] = []  # set on each wake-up too
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listener = None

    def _open(self):
        backend = self.db.backend
        if isinstance(backend, PostgresBackend):
            return PgListener(backend.conninfo(), channel=CHANNEL)
        if isinstance(backend, SQLiteBackend) and (queue_dir := backend._wake_dir()):
            return SocketListener(queue_dir.with_name(queue_dir.name + "-ev"))
        return None

    def start(self) -> None:
        if self._thread is not None:
            return
        self._listener = self._open()
        if self._listener is None:
            return
        self._thread = threading.Thread(target=self._run, name="brass-events", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                woken = self._listener.wait(0.5)
            except Exception:  # a broken listener must not end the streams: they poll
                log.exception("events listener failed")
                woken, _ = False, self._stop.wait(1.0)
            if woken:
                self.wake()

    def wake(self) -> None:
        with self._lock:
            waiters = list(self._waiters)
        for loop, event in waiters:
            with contextlib.suppress(RuntimeError):  # its loop has closed
                loop.call_soon_threadsafe(event.set)
        for event in self.thread_waiters:
            event.set()

    @contextlib.contextmanager
    def subscribe(self):
        event = asyncio.Event()
        key = (asyncio.get_running_loop(), event)
        with self._lock:
            self._waiters.add(key)
        try:
            yield event
        finally:
            with self._lock:
                self._waiters.discard(key)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None
