"""The durable job store: the job table is the queue.

One interface, :class:`JobStore`, over SQLAlchemy 2 Core; what differs per database
lives in :mod:`jobs.backends`. The schema is created and upgraded by Alembic
(``jobs/migrations``), run from the constructor.

Claims and fencing
------------------
:meth:`JobStore.claim` takes the next queued job (highest priority, then oldest) in
one write transaction, increments its ``attempts`` and gives the worker a lease until
``lease_expires_at``; :meth:`heartbeat` extends it. The attempt number is the fencing
token: every write a worker makes (heartbeat, complete, fail, release) names it and
only changes the row while the job is still ``running`` *under that attempt*. When a
lease runs out, the next claim (or :meth:`reap_expired`) takes the job up again, which
bumps the attempt, so the old worker's writes are refused from then on. Until that
happens a late worker still owns its job and may finish it.

Attempts
--------
``attempts`` counts claims. A claim lost to an expired lease counts against
``max_attempts``: once ``max_attempts`` such claims have expired the job is failed
with the reason. A render error fails the job at once (renders are deterministic;
retrying one that failed to build or ran out of memory would fail again).
:meth:`release` (a worker shutting down cleanly) hands the job back to the queue
*without* burning an attempt: the claim still counts in ``attempts`` and the claims
log (so the fencing token stays unique), but ``releases`` is bumped and the limit is
checked against ``attempts - releases``.

Times are timezone-aware UTC, from the clock passed in (default: the system clock).
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import uuid
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy.engine import Connection
from sqlalchemy.exc import IntegrityError

from jobs.backends import backend_for
from jobs.models import (
    FINISHED,
    Claim,
    ClaimRecord,
    IdempotencyConflict,
    InvalidCursor,
    InvalidTransition,
    Job,
    JobNotFound,
    JobStatus,
)
from jobs.schema import claims as claims_t
from jobs.schema import jobs as jobs_t

__all__ = ["JobStore", "MIGRATIONS"]

MIGRATIONS = Path(__file__).with_name("migrations")

_Q, _R = JobStatus.QUEUED.value, JobStatus.RUNNING.value
_JOB_COLUMNS = [c for c in jobs_t.c if c.name not in ("seq", "releases", "lease_expires_at")]


def _utcnow() -> datetime:
    return datetime.now(UTC)


def _job(row) -> Job:
    m = row._mapping
    return Job(
        id=m["id"],
        status=JobStatus(m["status"]),
        priority=m["priority"],
        created_at=m["created_at"],
        started_at=m["started_at"],
        finished_at=m["finished_at"],
        attempts=m["attempts"],
        max_attempts=m["max_attempts"],
        progress=m["progress"],
        error=m["error"],
        stats=m["stats"],
        scene=m.get("scene", {}),
        output_format=m["output_format"],
        idempotency_key=m["idempotency_key"],
        body_sha256=m["body_sha256"],
        worker_id=m["worker_id"],
        image_key=m["image_key"],
        expired=bool(m["expired"]),
    )


def _encode_cursor(seq: int) -> str:
    return base64.urlsafe_b64encode(f"j1:{seq}".encode()).decode().rstrip("=")


def _decode_cursor(cursor: str) -> int:
    try:
        text = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        tag, _, seq = text.partition(":")
        if tag != "j1" or not seq.isdigit():
            raise ValueError
        return int(seq)
    except (ValueError, binascii.Error, UnicodeDecodeError):
        raise InvalidCursor(f"invalid cursor {cursor!r}") from None


class JobStore:
    """The job store and queue over ``url`` (``sqlite:///path/jobs.db``; later
    ``postgresql+psycopg://...``). Safe to use from several processes at once; one
    instance per process (the engine is not fork-safe)."""

    def __init__(
        self, url: str, *, migrate: bool = True, clock: Callable[[], datetime] | None = None
    ):
        self.url = url
        self.backend = backend_for(url)
        self.engine = self.backend.create_engine()
        self._clock = clock or _utcnow
        if migrate:
            self.migrate()

    # -- lifecycle -------------------------------------------------------------

    def migrate(self) -> None:
        """``alembic upgrade head``, serialised across processes; nothing (not even
        Alembic's logging) when the database is at head already."""
        self.run_alembic(command.upgrade, "head", skip_at_head=True)

    def run_alembic(self, cmd: Callable[..., object], *args, skip_at_head: bool = False) -> None:
        """Run an Alembic ``command`` (upgrade, downgrade, ...) on this database, in
        one write transaction holding the backend's migration lock."""
        cfg = Config()
        cfg.set_main_option("script_location", str(MIGRATIONS))
        with self.backend.write(self.engine) as conn:
            self.backend.migration_lock(conn)
            if skip_at_head:
                head = ScriptDirectory.from_config(cfg).get_current_head()
                if MigrationContext.configure(conn).get_current_revision() == head:
                    return
            cfg.attributes["connection"] = conn
            cmd(cfg, *args)

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> JobStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def now(self) -> datetime:
        return self._clock()

    @contextlib.contextmanager
    def _read(self) -> Iterator[Connection]:
        with self.engine.connect() as conn:
            yield conn

    def _write(self):
        return self.backend.write(self.engine)

    # -- the API side ------------------------------------------------------------

    def submit(
        self,
        scene: dict,
        *,
        output_format: str,
        priority: int = 0,
        idempotency_key: str | None = None,
        body_sha256: str,
        max_attempts: int = 3,
    ) -> tuple[Job, bool]:
        """Queue a job; ``(job, created)``. With an ``idempotency_key`` already used:
        the same ``body_sha256`` returns that job (``created`` False), another one
        raises :class:`IdempotencyConflict`."""
        if max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
        if idempotency_key is not None:
            existing = self._by_key(idempotency_key)
            if existing is not None:
                return self._replay(existing, body_sha256), False
        job_id = uuid.uuid4().hex
        row = {
            "id": job_id,
            "status": _Q,
            "priority": int(priority),
            "created_at": self.now(),
            "attempts": 0,
            "releases": 0,
            "max_attempts": int(max_attempts),
            "progress": 0.0,
            "scene": scene,
            "output_format": output_format,
            "idempotency_key": idempotency_key,
            "body_sha256": body_sha256,
            "expired": False,
        }
        try:
            with self._write() as conn:
                conn.execute(jobs_t.insert().values(row))
                self.backend.notify_submitted(conn)
                job = self._get(conn, job_id)
        except IntegrityError:
            # Another request with the same key won the race.
            existing = self._by_key(idempotency_key) if idempotency_key is not None else None
            if existing is None:
                raise
            return self._replay(existing, body_sha256), False
        return job, True

    @staticmethod
    def _replay(job: Job, body_sha256: str) -> Job:
        if job.body_sha256 != body_sha256:
            raise IdempotencyConflict(
                f"Idempotency-Key {job.idempotency_key!r} was used for another request body "
                f"(job {job.id})"
            )
        return job

    def _by_key(self, key: str) -> Job | None:
        with self._read() as conn:
            row = conn.execute(
                sa.select(*_JOB_COLUMNS).where(jobs_t.c.idempotency_key == key)
            ).first()
        return _job(row) if row is not None else None

    @staticmethod
    def _get(conn: Connection, job_id: str) -> Job:
        row = conn.execute(sa.select(*_JOB_COLUMNS).where(jobs_t.c.id == job_id)).first()
        if row is None:
            raise JobNotFound(job_id)
        return _job(row)

    def get(self, job_id: str) -> Job:
        with self._read() as conn:
            return self._get(conn, job_id)

    def list(
        self,
        *,
        status: JobStatus | None = None,
        limit: int = 50,
        cursor: str | None = None,
        include_scene: bool = True,
    ) -> tuple[list[Job], str | None]:
        """Newest first; ``(jobs, next_cursor)``, the cursor None on the last page.

        The cursor is opaque (base64url of the position after the page's last job);
        a bad one raises :class:`InvalidCursor` (a ``ValueError``). With
        ``include_scene=False`` the scenes are not loaded and ``Job.scene`` is ``{}``.
        """
        if limit < 1:
            raise ValueError(f"limit must be >= 1, got {limit}")
        cols = [jobs_t.c.seq, *_JOB_COLUMNS]
        if not include_scene:
            cols = [c for c in cols if c.name != "scene"]
        stmt = sa.select(*cols).order_by(jobs_t.c.seq.desc()).limit(limit + 1)
        if status is not None:
            stmt = stmt.where(jobs_t.c.status == JobStatus(status).value)
        if cursor is not None:
            stmt = stmt.where(jobs_t.c.seq < _decode_cursor(cursor))
        with self._read() as conn:
            rows = conn.execute(stmt).all()
        page = rows[:limit]
        next_cursor = _encode_cursor(page[-1].seq) if len(rows) > limit else None
        return [_job(r) for r in page], next_cursor

    def cancel(self, job_id: str) -> Job:
        """queued or running -> cancelled (a running job's worker stops at its next
        tile: its heartbeat and ownership checks fail). Finished jobs raise
        :class:`InvalidTransition`."""
        now = self.now()
        with self._write() as conn:
            row = conn.execute(
                sa.select(jobs_t.c.status, jobs_t.c.attempts).where(jobs_t.c.id == job_id)
            ).first()
            if row is None:
                raise JobNotFound(job_id)
            if JobStatus(row.status) in FINISHED:
                raise InvalidTransition(
                    f"job {job_id} is {row.status}; only queued or running jobs can be cancelled"
                )
            conn.execute(
                jobs_t.update()
                .where(jobs_t.c.id == job_id)
                .values(status=JobStatus.CANCELLED.value, finished_at=now, lease_expires_at=None)
            )
            if row.status == _R:
                self._end_claim(conn, job_id, row.attempts, "cancelled", now)
            return self._get(conn, job_id)

    def queue_depth(self) -> int:
        with self._read() as conn:
            return conn.execute(
                sa.select(sa.func.count()).select_from(jobs_t).where(jobs_t.c.status == _Q)
            ).scalar_one()

    def counts(self) -> dict[str, int]:
        """Jobs by state, every state present (0 where none)."""
        out = {s.value: 0 for s in JobStatus}
        with self._read() as conn:
            for status, n in conn.execute(
                sa.select(jobs_t.c.status, sa.func.count()).group_by(jobs_t.c.status)
            ):
                out[status] = n
        return out

    def expire_images(self, older_than_seconds: float) -> list[str]:
        """Mark the images of jobs that succeeded at least ``older_than_seconds`` ago
        expired; return their image keys, for the caller to delete."""
        cutoff = self.now() - timedelta(seconds=older_than_seconds)
        with self._write() as conn:
            rows = conn.execute(
                self.backend.lock_rows(
                    sa.select(jobs_t.c.id, jobs_t.c.image_key).where(
                        jobs_t.c.status == JobStatus.SUCCEEDED.value,
                        jobs_t.c.expired == sa.false(),
                        jobs_t.c.finished_at <= cutoff,
                    )
                )
            ).all()
            if rows:
                conn.execute(
                    jobs_t.update()
                    .where(jobs_t.c.id.in_([r.id for r in rows]))
                    .values(expired=True)
                )
        return [r.image_key for r in rows if r.image_key]

    # -- the worker side ---------------------------------------------------------

    def claim(self, worker_id: str, lease_seconds: float) -> Claim | None:
        """Take the next queued job (highest priority, then oldest) with a lease of
        ``lease_seconds``; None when the queue is empty. Expired leases are reaped
        first, in the same transaction."""
        now = self.now()
        with self._write() as conn:
            self._reap(conn, now)
            seq = conn.execute(
                self.backend.lock_rows(
                    sa.select(jobs_t.c.seq)
                    .where(jobs_t.c.status == _Q)
                    .order_by(jobs_t.c.priority.desc(), jobs_t.c.seq)
                    .limit(1)
                )
            ).scalar()
            if seq is None:
                return None
            conn.execute(
                jobs_t.update()
                .where(jobs_t.c.seq == seq)
                .values(
                    status=_R,
                    attempts=jobs_t.c.attempts + 1,
                    worker_id=worker_id,
                    started_at=now,
                    heartbeat_at=now,
                    lease_expires_at=now + timedelta(seconds=lease_seconds),
                    progress=0.0,
                )
            )
            row = conn.execute(sa.select(*_JOB_COLUMNS).where(jobs_t.c.seq == seq)).one()
            job = _job(row)
            conn.execute(
                claims_t.insert().values(
                    job_id=job.id, attempt=job.attempts, worker_id=worker_id, claimed_at=now
                )
            )
        return Claim(job=job, attempt=job.attempts)

    def _owned(self, job_id: str, attempt: int):
        """The WHERE clause every fenced write carries."""
        return sa.and_(jobs_t.c.id == job_id, jobs_t.c.attempts == attempt, jobs_t.c.status == _R)

    def owns(self, job_id: str, attempt: int) -> bool:
        """A cheap read: does ``attempt`` still hold ``job_id`` (running, not cancelled,
        not taken up again)?"""
        with self._read() as conn:
            row = conn.execute(sa.select(sa.literal(1)).where(self._owned(job_id, attempt))).first()
        return row is not None

    def heartbeat(
        self, job_id: str, attempt: int, *, progress: float, lease_seconds: float
    ) -> bool:
        """Record progress and extend the lease. False when the attempt no longer
        holds the job (cancelled, or taken up again): the worker must stop."""
        now = self.now()
        with self._write() as conn:
            result = conn.execute(
                jobs_t.update()
                .where(self._owned(job_id, attempt))
                .values(
                    progress=min(max(float(progress), 0.0), 1.0),
                    heartbeat_at=now,
                    lease_expires_at=now + timedelta(seconds=lease_seconds),
                )
            )
        return result.rowcount == 1

    def _finish(self, job_id: str, attempt: int, outcome: str, **values) -> bool:
        """End ``attempt``'s claim with ``outcome`` and set ``values``, fenced."""
        now = self.now()
        if outcome in ("succeeded", "failed"):
            values["finished_at"] = now
        with self._write() as conn:
            result = conn.execute(
                jobs_t.update()
                .where(self._owned(job_id, attempt))
                .values(lease_expires_at=None, **values)
            )
            if result.rowcount != 1:
                return False
            self._end_claim(conn, job_id, attempt, outcome, now)
        return True

    def complete(self, job_id: str, attempt: int, *, stats: dict, image_key: str) -> bool:
        """running -> succeeded, if ``attempt`` still holds the job."""
        return self._finish(
            job_id,
            attempt,
            "succeeded",
            status=JobStatus.SUCCEEDED.value,
            progress=1.0,
            stats=stats,
            image_key=image_key,
            error=None,
        )

    def fail(self, job_id: str, attempt: int, *, error: str) -> bool:
        """running -> failed with ``error``, if ``attempt`` still holds the job."""
        return self._finish(
            job_id,
            attempt,
            "failed",
            status=JobStatus.FAILED.value,
            error=error,
        )

    def release(self, job_id: str, attempt: int) -> bool:
        """running -> queued (a worker shutting down): another worker takes it up.
        Does not count against ``max_attempts`` (see the module docstring)."""
        return self._finish(
            job_id,
            attempt,
            "released",
            status=_Q,
            releases=jobs_t.c.releases + 1,
            worker_id=None,
            started_at=None,
            progress=0.0,
        )

    def reap_expired(self) -> int:
        """Take up every running job whose lease has run out: back to queued, or
        failed once ``max_attempts`` claims have expired. Returns how many."""
        with self._write() as conn:
            return self._reap(conn, self.now())

    def _reap(self, conn: Connection, now: datetime) -> int:
        rows = conn.execute(
            self.backend.lock_rows(
                sa.select(
                    jobs_t.c.id,
                    jobs_t.c.attempts,
                    jobs_t.c.releases,
                    jobs_t.c.max_attempts,
                    jobs_t.c.worker_id,
                    jobs_t.c.lease_expires_at,
                ).where(jobs_t.c.status == _R, jobs_t.c.lease_expires_at < now)
            )
        ).all()
        for r in rows:
            lost = r.attempts - r.releases
            if lost >= r.max_attempts:
                values = {
                    "status": JobStatus.FAILED.value,
                    "finished_at": now,
                    "error": (
                        f"the lease expired {lost} time(s), max_attempts={r.max_attempts}: "
                        f"the worker died, hung or lost its device (last worker "
                        f"{r.worker_id}, attempt {r.attempts}, lease expired at "
                        f"{r.lease_expires_at.isoformat()})"
                    ),
                }
            else:
                values = {"status": _Q, "worker_id": None, "started_at": None, "progress": 0.0}
            conn.execute(
                jobs_t.update()
                .where(self._owned(r.id, r.attempts))
                .values(lease_expires_at=None, **values)
            )
            self._end_claim(conn, r.id, r.attempts, "expired", now)
        return len(rows)

    @staticmethod
    def _end_claim(conn: Connection, job_id: str, attempt: int, outcome: str, now) -> None:
        conn.execute(
            claims_t.update()
            .where(claims_t.c.job_id == job_id, claims_t.c.attempt == attempt)
            .values(ended_at=now, outcome=outcome)
        )

    def claims(self, job_id: str | None = None) -> list[ClaimRecord]:
        """The claims log (every claim ever made), oldest first."""
        stmt = sa.select(claims_t).order_by(claims_t.c.id)
        if job_id is not None:
            stmt = stmt.where(claims_t.c.job_id == job_id)
        with self._read() as conn:
            return [
                ClaimRecord(
                    job_id=r.job_id,
                    attempt=r.attempt,
                    worker_id=r.worker_id,
                    claimed_at=r.claimed_at,
                    ended_at=r.ended_at,
                    outcome=r.outcome,
                )
                for r in conn.execute(stmt)
            ]
