"""The webhook outbox: deliveries owed, durable in the job store.

:func:`enqueue` runs inside the transaction that finishes a job (from
:func:`jobs.events.emit_status`), so a job never ends without its delivery being
owed, whatever crashes next. The body is stored as the exact text sent and signed,
and the row's ``id`` (``msg_`` + 32 hex digits) is the ``webhook-id``: every attempt
sends the same bytes under the same id, so a receiver can deduplicate.

A deliverer (:mod:`jobs.webhooks`, in any number of processes) takes due rows with
:func:`claim_due`, which pushes their ``next_attempt_at`` past the attempt's
timeout: a deliverer killed mid-attempt leaves the row due again soon after, and two
deliverers never hold one row at once (PostgreSQL: ``FOR UPDATE SKIP LOCKED``;
SQLite: its write lock). Then :func:`delivered`, :func:`retry_at` or :func:`give_up`.
"""

from __future__ import annotations

import dataclasses
import json
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from jobs.backends import PostgresBackend, SQLiteBackend
from jobs.db import Database
from jobs.schema import webhook_outbox as outbox_t

__all__ = [
    "Delivery",
    "claim_due",
    "db_clock",
    "deliveries",
    "delivered",
    "enqueue",
    "give_up",
    "prune_ended",
    "retry_at",
]


def db_clock(conn: Connection) -> datetime:
    """The database's own clock on ``conn`` (as :meth:`jobs.db.Database.now` reads it,
    but never a test's fake clock: events and deliveries are stamped with real time
    wherever they are written, the outbox's deadlines being real)."""
    value = conn.exec_driver_sql(
        PostgresBackend.NOW_SQL if conn.dialect.name == "postgresql" else SQLiteBackend.NOW_SQL
    ).scalar_one()
    if isinstance(value, str):  # SQLite: 'YYYY-MM-DD HH:MM:SS.SSS', UTC
        value = datetime.fromisoformat(value)
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


@dataclass(frozen=True)
class Delivery:
    id: str
    job_id: str
    url: str
    body: str
    created_at: datetime
    attempts: int
    delivered_at: datetime | None = None
    gave_up_at: datetime | None = None
    last_error: str | None = None


def enqueue(conn: Connection, job_id: str, url: str, job: dict, now: datetime) -> str:
    """Owe a delivery of ``job`` (a status event's data) to ``url``, due ``now`` (the
    database's clock); its webhook-id. Inside the transaction of the job's terminal
    status change."""
    msg_id = "msg_" + uuid.uuid4().hex
    body = {"type": f"job.{job['status']}", "timestamp": now.isoformat(), "data": job}
    conn.execute(
        outbox_t.insert().values(
            id=msg_id,
            job_id=job_id,
            url=url,
            body=json.dumps(body, separators=(",", ":"), sort_keys=True),
            created_at=now,
            next_attempt_at=now,
            attempts=0,
        )
    )
    return msg_id


def _row(r) -> Delivery:
    return Delivery(
        r.id,
        r.job_id,
        r.url,
        r.body,
        r.created_at,
        r.attempts,
        r.delivered_at,
        r.gave_up_at,
        r.last_error,
    )


_PENDING = sa.and_(outbox_t.c.delivered_at.is_(None), outbox_t.c.gave_up_at.is_(None))


def claim_due(db: Database, *, hold_seconds: float, limit: int = 16) -> list[Delivery]:
    """Take up to ``limit`` due deliveries for one attempt each (``attempts`` counts
    it): each is not due again for ``hold_seconds`` (more than the attempt's
    timeout) unless :func:`retry_at` says sooner."""

    def claim(_):
        with db.write() as conn:
            now = db_clock(conn)
            rows = conn.execute(
                db.backend.lock_rows(
                    sa.select(outbox_t)
                    .where(_PENDING, outbox_t.c.next_attempt_at <= now)
                    .order_by(outbox_t.c.next_attempt_at)
                    .limit(limit)
                )
            ).all()
            if not rows:
                return []
            conn.execute(
                outbox_t.update()
                .where(outbox_t.c.id.in_([r.id for r in rows]))
                .values(
                    attempts=outbox_t.c.attempts + 1,
                    next_attempt_at=now + timedelta(seconds=hold_seconds),
                )
            )
            return [dataclasses.replace(_row(r), attempts=r.attempts + 1) for r in rows]

    return db.run(claim)


def _update(db: Database, msg_id: str, **values) -> None:
    def write(_):
        with db.write() as conn:
            now = db_clock(conn)
            conn.execute(
                outbox_t.update()
                .where(outbox_t.c.id == msg_id, _PENDING)
                .values({k: (now if v is _NOW else v) for k, v in values.items()})
            )

    db.run(write)


_NOW = object()


def delivered(db: Database, msg_id: str) -> None:
    """The receiver acknowledged ``msg_id`` (a 2xx)."""
    _update(db, msg_id, delivered_at=_NOW, last_error=None)


def retry_at(db: Database, msg_id: str, delay_seconds: float, error: str) -> None:
    """Try ``msg_id`` again ``delay_seconds`` from now; ``error`` says what failed."""

    def write(_):
        with db.write() as conn:
            due = db_clock(conn) + timedelta(seconds=delay_seconds)
            conn.execute(
                outbox_t.update()
                .where(outbox_t.c.id == msg_id, _PENDING)
                .values(next_attempt_at=due, last_error=error[:2000])
            )

    db.run(write)


def give_up(db: Database, msg_id: str, error: str) -> None:
    """No more attempts for ``msg_id`` (its deadline passed)."""
    _update(db, msg_id, gave_up_at=_NOW, last_error=error[:2000])


def prune_ended(conn: Connection, cutoff: datetime) -> int:
    """Delete the deliveries that were delivered or given up before ``cutoff``; how
    many (a pending one stays, however old: its deadline ends it)."""
    o = outbox_t.c
    ended = sa.or_(o.delivered_at < cutoff, o.gave_up_at < cutoff)
    return conn.execute(outbox_t.delete().where(ended)).rowcount


def deliveries(db: Database, job_id: str | None = None) -> list[Delivery]:
    """The outbox's rows (of ``job_id``), oldest first: delivered, pending and given up."""
    stmt = sa.select(outbox_t).order_by(outbox_t.c.created_at, outbox_t.c.id)
    if job_id is not None:
        stmt = stmt.where(outbox_t.c.job_id == job_id)
    return [_row(r) for r in db.all(stmt)]
