"""The worker registry (the ``workers`` table).

Worker processes register (:meth:`Registry.register_worker`) and keep their row
fresh: a claim, a job heartbeat and a finished job update it in the same
transaction (:func:`alive`, :func:`worker_done`), and an idle worker calls
:meth:`Registry.worker_heartbeat`. A worker silent for longer than its lease is
marked ``lost`` by the next reap (:func:`mark_lost`), and shown so by
:meth:`Registry.workers` at once; its job's lease runs out at the same time and the
job is taken up again.
"""

from __future__ import annotations

import os
import socket
from datetime import datetime, timedelta

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from jobs.db import Database
from jobs.models import WorkerRecord
from jobs.routing import decode_tags, encode_tags, live_tag_sets
from jobs.rows import record
from jobs.schema import claims as claims_t
from jobs.schema import workers as workers_t

__all__ = ["Registry", "alive", "mark_lost", "worker_done"]


def alive(now: datetime, lease_seconds: float) -> dict:
    """A worker row's values for "heard from it just now"."""
    return {
        "last_heartbeat": now,
        "lease_expires_at": now + timedelta(seconds=lease_seconds),
        "state": "active",
    }


def claim_worker(job_id: str, attempt: int):
    """The worker that made claim ``(job_id, attempt)`` (a scalar subquery)."""
    return (
        sa.select(claims_t.c.worker_id)
        .where(claims_t.c.job_id == job_id, claims_t.c.attempt == attempt)
        .scalar_subquery()
    )


def worker_done(conn: Connection, job_id: str, attempt: int, *, succeeded: bool) -> None:
    """The claim's worker no longer runs the job (and has done one more, if so)."""
    values: dict = {"current_job": None}
    if succeeded:
        values["jobs_done"] = workers_t.c.jobs_done + 1
    conn.execute(
        workers_t.update()
        .where(workers_t.c.id == claim_worker(job_id, attempt), workers_t.c.current_job == job_id)
        .values(**values)
    )


def mark_lost(db: Database, conn: Connection, now: datetime) -> None:
    """Mark active workers whose lease ran out before ``now`` lost."""
    lost = (
        conn.execute(
            db.backend.lock_rows(
                sa.select(workers_t.c.id).where(
                    workers_t.c.state == "active", workers_t.c.lease_expires_at < now
                )
            )
        )
        .scalars()
        .all()
    )
    if lost:
        conn.execute(
            workers_t.update()
            .where(workers_t.c.id.in_(lost), workers_t.c.state == "active")
            .values(state="lost", current_job=None)
        )


class Registry:
    def __init__(self, db: Database):
        self.db = db

    def register_worker(
        self,
        worker_id: str,
        *,
        lease_seconds: float,
        device: str | None = None,
        host: str | None = None,
        pid: int | None = None,
        tags: tuple[str, ...] = (),
    ) -> None:
        """Add (or revive) ``worker_id`` in the registry, ``active``, carrying ``tags``
        (valid ones: :func:`jobs.routing.parse_tags`)."""
        row = {
            "tags": encode_tags(tags),
            "host": host or socket.gethostname(),
            "pid": os.getpid() if pid is None else pid,
            "device": device,
            "current_job": None,
            "jobs_done": 0,
            "problem": None,
        }

        def register(_):
            with self.db.write() as conn:
                now = self.db.now(conn)
                values = {**row, "started_at": now, **alive(now, lease_seconds)}
                updated = conn.execute(
                    workers_t.update().where(workers_t.c.id == worker_id).values(**values)
                ).rowcount
                if not updated:
                    conn.execute(workers_t.insert().values(id=worker_id, **values))

        self.db.run(register)

    def worker_heartbeat(self, worker_id: str, *, lease_seconds: float) -> bool:
        """An idle worker is alive (a busy one is heard from through its job's
        heartbeats). False if it is not registered."""

        def beat(_):
            with self.db.write() as conn:
                return conn.execute(
                    workers_t.update()
                    .where(workers_t.c.id == worker_id, workers_t.c.state != "stopped")
                    .values(**alive(self.db.now(conn), lease_seconds))
                ).rowcount

        return self.db.run(beat) == 1

    def worker_problem(self, worker_id: str, problem: str | None) -> None:
        """Record why ``worker_id`` is unhealthy (None: healthy again)."""

        def note(_):
            with self.db.write() as conn:
                conn.execute(
                    workers_t.update().where(workers_t.c.id == worker_id).values(problem=problem)
                )

        self.db.run(note)

    def worker_stopped(self, worker_id: str) -> None:
        """``worker_id`` stopped cleanly (its job was finished or handed back)."""

        def stop(_):
            with self.db.write() as conn:
                conn.execute(
                    workers_t.update()
                    .where(workers_t.c.id == worker_id)
                    .values(state="stopped", current_job=None, last_heartbeat=self.db.now(conn))
                )

        self.db.run(stop)

    def workers(self, *, state: str | None = None, limit: int = 500) -> list[WorkerRecord]:
        """The registry, most recently started first. A worker whose lease ran out is
        reported ``lost`` even before a reap has marked it so."""

        def read(_):
            with self.db.read() as conn:
                now = self.db.now(conn)
                return now, conn.execute(_workers_query(state, limit, now)).all()

        now, rows = self.db.run(read)
        return [_worker_record(r, now) for r in rows]

    def live_tags(self) -> list[tuple[str, ...]]:
        """The tag sets of the live workers (each set once): what
        :func:`jobs.routing.waiting_reason` is asked against."""

        def read(_):
            with self.db.read() as conn:
                return live_tag_sets(conn, self.db.now(conn))

        return self.db.run(read)

    def forget_workers(self, older_than_seconds: float) -> int:
        """Delete lost and stopped workers not heard from for ``older_than_seconds``."""

        def forget(_):
            with self.db.write() as conn:
                cutoff = self.db.now(conn) - timedelta(seconds=older_than_seconds)
                return conn.execute(
                    workers_t.delete().where(
                        workers_t.c.state != "active", workers_t.c.last_heartbeat < cutoff
                    )
                ).rowcount

        return self.db.run(forget)


def _workers_query(state: str | None, limit: int, now: datetime) -> sa.Select:
    w = workers_t.c
    silent = sa.and_(w.state == "active", w.lease_expires_at < now)
    stmt = sa.select(workers_t).order_by(w.started_at.desc()).limit(limit)
    if state == "active":
        return stmt.where(w.state == "active", w.lease_expires_at >= now)
    if state == "lost":
        return stmt.where(sa.or_(w.state == "lost", silent))
    if state is not None:
        return stmt.where(w.state == state)
    return stmt


def _worker_record(r, now: datetime) -> WorkerRecord:
    tags = decode_tags(r.tags)
    if r.state == "active" and r.lease_expires_at < now:  # silent: lost, not yet reaped
        return record(WorkerRecord, r, current_job=None, state="lost", tags=tags)
    return record(WorkerRecord, r, tags=tags)
