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

Workers
-------
Worker processes register in the ``workers`` table (:meth:`register_worker`) and keep
their row fresh: a claim, a job heartbeat and a finished job update it in the same
transaction, and an idle worker calls :meth:`worker_heartbeat`. A worker silent for
longer than its lease is marked ``lost`` by the next reap (and shown so by
:meth:`workers` at once); its job's lease runs out at the same time and the job is
taken up again.

Transient errors
----------------
On PostgreSQL a dropped connection or a restarted server raises OperationalError.
Every method retries such errors with backoff for up to ``retry_seconds``, and is
safe to retry even when the failure hid a commit: a submission keeps its job id (a
retry finds the job it inserted), and a fenced write that finds its own outcome in
the claims log reports success. A claim whose commit was lost costs one attempt (its
lease runs out). :meth:`owns` and :meth:`heartbeat` are not retried: a rendering
worker goes on and asks again at its next tile.

Times are timezone-aware UTC, from the clock passed in (default: the system clock).
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import logging
import os
import socket
import time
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
from sqlalchemy.exc import DBAPIError, IntegrityError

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
    WorkerRecord,
)
from jobs.schema import claims as claims_t
from jobs.schema import jobs as jobs_t
from jobs.schema import workers as workers_t

__all__ = ["JobStore", "MIGRATIONS"]

MIGRATIONS = Path(__file__).with_name("migrations")

log = logging.getLogger("brass.store")

RETRY_DELAYS = (0.05, 0.1, 0.2, 0.4, 0.8, 1.0, 1.5, 2.0)
"""Seconds between the retries of a transient error (then 2 s each, up to the budget)."""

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
        self,
        url: str,
        *,
        migrate: bool = True,
        clock: Callable[[], datetime] | None = None,
        retry_seconds: float = 15.0,
    ):
        self.url = url
        self.backend = backend_for(url)
        self.engine = self.backend.create_engine()
        self._clock = clock or _utcnow
        self.retry_seconds = float(retry_seconds)
        self._listener = None
        if migrate:
            self.migrate()

    def _retrying(self, fn: Callable[[bool], object]):
        """``fn(retrying)``, again after a transient error (``retrying`` then True),
        with backoff, for up to ``retry_seconds``."""
        deadline = time.monotonic() + self.retry_seconds
        tries = 0
        while True:
            try:
                return fn(tries > 0)
            except DBAPIError as exc:
                delay = RETRY_DELAYS[min(tries, len(RETRY_DELAYS) - 1)]
                if not self.backend.is_transient(exc) or time.monotonic() + delay > deadline:
                    raise
                tries += 1
                log.warning(
                    "job store: %s; retry %d in %.2f s",
                    str(exc.orig or exc).strip().splitlines()[0][:200],
                    tries,
                    delay,
                )
                time.sleep(delay)

    # -- lifecycle -------------------------------------------------------------

    def migrate(self) -> None:
        """``alembic upgrade head``, serialised across processes; nothing (not even
        Alembic's logging) when the database is at head already."""
        self._retrying(lambda _: self.run_alembic(command.upgrade, "head", skip_at_head=True))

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
        if self._listener is not None:
            self._listener.close()
            self._listener = None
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
        # The id is chosen here, so that a retry after a lost commit finds the job.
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

        def insert(retrying: bool) -> Job:
            if retrying:
                with contextlib.suppress(JobNotFound), self._read() as conn:
                    return self._get(conn, job_id)
            with self._write() as conn:
                conn.execute(jobs_t.insert().values(row))
                self.backend.notify_submitted(conn)
                return self._get(conn, job_id)

        try:
            job = self._retrying(insert)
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
        def read(_):
            with self._read() as conn:
                return conn.execute(
                    sa.select(*_JOB_COLUMNS).where(jobs_t.c.idempotency_key == key)
                ).first()

        row = self._retrying(read)
        return _job(row) if row is not None else None

    @staticmethod
    def _get(conn: Connection, job_id: str) -> Job:
        row = conn.execute(sa.select(*_JOB_COLUMNS).where(jobs_t.c.id == job_id)).first()
        if row is None:
            raise JobNotFound(job_id)
        return _job(row)

    def get(self, job_id: str) -> Job:
        def read(_):
            with self._read() as conn:
                return self._get(conn, job_id)

        return self._retrying(read)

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
        rows = self._retrying(lambda _: self._all(stmt))
        page = rows[:limit]
        next_cursor = _encode_cursor(page[-1].seq) if len(rows) > limit else None
        return [_job(r) for r in page], next_cursor

    def _all(self, stmt) -> list:
        with self._read() as conn:
            return conn.execute(stmt).all()

    def cancel(self, job_id: str) -> Job:
        """queued or running -> cancelled (a running job's worker stops at its next
        tile: its heartbeat and ownership checks fail). Finished jobs raise
        :class:`InvalidTransition`."""
        return self._retrying(lambda retrying: self._cancel(job_id, retrying))

    def _cancel(self, job_id: str, retrying: bool) -> Job:
        now = self.now()
        with self._write() as conn:
            # FOR UPDATE (waiting, not skipping): a worker completing the job at the
            # same moment either commits first (then this is refused) or waits.
            row = conn.execute(
                sa.select(jobs_t.c.status, jobs_t.c.attempts)
                .where(jobs_t.c.id == job_id)
                .with_for_update()
            ).first()
            if row is None:
                raise JobNotFound(job_id)
            if retrying and row.status == JobStatus.CANCELLED.value:
                return self._get(conn, job_id)  # our first try did commit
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
                self._worker_done(conn, job_id, row.attempts, succeeded=False)
            return self._get(conn, job_id)

    def queue_depth(self) -> int:
        stmt = sa.select(sa.func.count()).select_from(jobs_t).where(jobs_t.c.status == _Q)
        return self._retrying(lambda _: self._all(stmt))[0][0]

    def counts(self) -> dict[str, int]:
        """Jobs by state, every state present (0 where none)."""
        out = {s.value: 0 for s in JobStatus}
        stmt = sa.select(jobs_t.c.status, sa.func.count()).group_by(jobs_t.c.status)
        for status, n in self._retrying(lambda _: self._all(stmt)):
            out[status] = n
        return out

    def expire_images(self, older_than_seconds: float) -> list[str]:
        """Mark the images of jobs that succeeded at least ``older_than_seconds`` ago
        expired; return their image keys, for the caller to delete."""
        cutoff = self.now() - timedelta(seconds=older_than_seconds)
        return self._retrying(lambda _: self._expire_images(cutoff))

    def _expire_images(self, cutoff: datetime) -> list[str]:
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

    def prune_jobs(self, older_than_seconds: float, *, limit: int = 500) -> list[str]:
        """Delete up to ``limit`` finished jobs (succeeded, failed, cancelled) that
        finished at least ``older_than_seconds`` ago, with their claims and stored
        images; return the image keys they pointed at (for the caller to delete
        image files). ``get`` then raises :class:`JobNotFound`."""
        cutoff = self.now() - timedelta(seconds=older_than_seconds)
        return self._retrying(lambda _: self._prune_jobs(cutoff, limit))

    def _prune_jobs(self, cutoff: datetime, limit: int) -> list[str]:
        from jobs.schema import images as images_t

        finished = [s.value for s in FINISHED]
        with self._write() as conn:
            rows = conn.execute(
                self.backend.lock_rows(
                    sa.select(jobs_t.c.id, jobs_t.c.image_key)
                    .where(jobs_t.c.status.in_(finished), jobs_t.c.finished_at <= cutoff)
                    .order_by(jobs_t.c.finished_at)
                    .limit(limit)
                )
            ).all()
            ids = [r.id for r in rows]
            if ids:
                conn.execute(claims_t.delete().where(claims_t.c.job_id.in_(ids)))
                conn.execute(images_t.delete().where(images_t.c.job_id.in_(ids)))
                conn.execute(jobs_t.delete().where(jobs_t.c.id.in_(ids)))
        return [r.image_key for r in rows if r.image_key]

    def drop_scenes(self, older_than_seconds: float, *, limit: int = 500) -> int:
        """Replace by ``{}`` the stored scene of up to ``limit`` succeeded jobs that
        finished at least ``older_than_seconds`` ago (nothing reads it again: a
        succeeded job is never rendered again); how many. A big inline mesh is
        most of a job row."""
        cutoff = self.now() - timedelta(seconds=older_than_seconds)
        return self._retrying(lambda _: self._drop_scenes(cutoff, limit))

    def _drop_scenes(self, cutoff: datetime, limit: int) -> int:
        with self._write() as conn:
            ids = (
                conn.execute(
                    self.backend.lock_rows(
                        sa.select(jobs_t.c.id)
                        .where(
                            jobs_t.c.status == JobStatus.SUCCEEDED.value,
                            jobs_t.c.finished_at <= cutoff,
                            sa.cast(jobs_t.c.scene, sa.Text) != "{}",
                        )
                        .limit(limit)
                    )
                )
                .scalars()
                .all()
            )
            if ids:
                conn.execute(jobs_t.update().where(jobs_t.c.id.in_(ids)).values(scene={}))
        return len(ids)

    # -- the worker side ---------------------------------------------------------

    def claim(self, worker_id: str, lease_seconds: float) -> Claim | None:
        """Take the next queued job (highest priority, then oldest) with a lease of
        ``lease_seconds``; None when the queue is empty. Expired leases are reaped
        first, in the same transaction."""
        return self._retrying(lambda _: self._claim(worker_id, lease_seconds))

    def _claim(self, worker_id: str, lease_seconds: float) -> Claim | None:
        now = self.now()
        with self._write() as conn:
            self._reap(conn, now)
            seq = conn.execute(
                self.backend.lock_rows(
                    sa.select(jobs_t.c.seq)
                    .where(
                        jobs_t.c.status == _Q,
                        sa.or_(jobs_t.c.not_before.is_(None), jobs_t.c.not_before <= now),
                    )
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
            conn.execute(
                workers_t.update()
                .where(workers_t.c.id == worker_id)
                .values(current_job=job.id, **self._alive(now, lease_seconds))
            )
        return Claim(job=job, attempt=job.attempts)

    @staticmethod
    def _alive(now: datetime, lease_seconds: float) -> dict:
        """A worker row's values for "heard from it just now"."""
        return {
            "last_heartbeat": now,
            "lease_expires_at": now + timedelta(seconds=lease_seconds),
            "state": "active",
        }

    @staticmethod
    def _claim_worker(job_id: str, attempt: int):
        """The worker that made claim ``(job_id, attempt)`` (a scalar subquery)."""
        return (
            sa.select(claims_t.c.worker_id)
            .where(claims_t.c.job_id == job_id, claims_t.c.attempt == attempt)
            .scalar_subquery()
        )

    def _worker_done(self, conn: Connection, job_id: str, attempt: int, *, succeeded: bool):
        """The claim's worker no longer runs the job (and has done one more, if so)."""
        values: dict = {"current_job": None}
        if succeeded:
            values["jobs_done"] = workers_t.c.jobs_done + 1
        conn.execute(
            workers_t.update()
            .where(
                workers_t.c.id == self._claim_worker(job_id, attempt),
                workers_t.c.current_job == job_id,
            )
            .values(**values)
        )

    def _owned(self, job_id: str, attempt: int):
        """The WHERE clause every fenced write carries."""
        return sa.and_(jobs_t.c.id == job_id, jobs_t.c.attempts == attempt, jobs_t.c.status == _R)

    def owns(self, job_id: str, attempt: int) -> bool:
        """A cheap read: does ``attempt`` still hold ``job_id`` (running, not cancelled,
        not taken up again)? Not retried (see the module docstring)."""
        with self._read() as conn:
            row = conn.execute(sa.select(sa.literal(1)).where(self._owned(job_id, attempt))).first()
        return row is not None

    def heartbeat(
        self, job_id: str, attempt: int, *, progress: float, lease_seconds: float
    ) -> bool:
        """Record progress and extend the lease (the job's and its worker's). False
        when the attempt no longer holds the job (cancelled, or taken up again): the
        worker must stop. Not retried (see the module docstring)."""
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
            if result.rowcount == 1:
                conn.execute(
                    workers_t.update()
                    .where(workers_t.c.id == self._claim_worker(job_id, attempt))
                    .values(**self._alive(now, lease_seconds))
                )
        return result.rowcount == 1

    def _finish(self, job_id: str, attempt: int, outcome: str, **values) -> bool:
        """End ``attempt``'s claim with ``outcome`` and set ``values``, fenced. A retry
        that finds the claim already ended with ``outcome`` (the first try's commit
        went through) reports success."""
        return self._retrying(
            lambda retrying: (
                (retrying and self._claim_outcome(job_id, attempt) == outcome)
                or self._finish_once(job_id, attempt, outcome, values)
            )
        )

    def _claim_outcome(self, job_id: str, attempt: int) -> str | None:
        with self._read() as conn:
            return conn.execute(
                sa.select(claims_t.c.outcome).where(
                    claims_t.c.job_id == job_id, claims_t.c.attempt == attempt
                )
            ).scalar()

    def _finish_once(self, job_id: str, attempt: int, outcome: str, values: dict) -> bool:
        now = self.now()
        values = dict(values)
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
            self._worker_done(conn, job_id, attempt, succeeded=outcome == "succeeded")
            if outcome == "released":
                self.backend.notify_submitted(conn)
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
        return self._finish(job_id, attempt, "released", **self._requeued())

    @staticmethod
    def _requeued() -> dict:
        """A job's values when its claim is handed back without using an attempt."""
        return {
            "status": _Q,
            "releases": jobs_t.c.releases + 1,
            "worker_id": None,
            "started_at": None,
            "progress": 0.0,
        }

    def defer(
        self,
        job_id: str,
        attempt: int,
        *,
        error: str,
        base_seconds: float = 1.0,
        max_seconds: float = 300.0,
    ) -> float | None:
        """running -> queued, not claimable for a back-off delay: the worker could not
        store the image (a storage fault, not the job's). Like :meth:`release` it does
        not count against ``max_attempts``; ``error`` says why it waits. The delay
        doubles with each deferral of the job, from ``base_seconds`` up to
        ``max_seconds``. Returns the delay, or None if ``attempt`` no longer holds
        the job."""
        earlier = self._retrying(lambda _: self._all(
            sa.select(sa.func.count()).select_from(claims_t).where(
                claims_t.c.job_id == job_id, claims_t.c.outcome == "deferred"
            )
        ))[0][0]  # fmt: skip
        delay = min(float(max_seconds), float(base_seconds) * 2.0 ** min(earlier, 30))
        deferred = self._finish(
            job_id,
            attempt,
            "deferred",
            **self._requeued(),
            error=error,
            not_before=self.now() + timedelta(seconds=delay),
        )
        return delay if deferred else None

    def reap_expired(self) -> int:
        """Take up every running job whose lease has run out: back to queued, or
        failed once ``max_attempts`` claims have expired; mark workers silent past
        their lease ``lost``. Returns how many jobs."""

        def reap(_):
            with self._write() as conn:
                return self._reap(conn, self.now())

        return self._retrying(reap)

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
            self._worker_done(conn, r.id, r.attempts, succeeded=False)
        if rows:
            self.backend.notify_submitted(conn)
        self._mark_lost(conn, now)
        return len(rows)

    def _mark_lost(self, conn: Connection, now: datetime) -> None:
        lost = (
            conn.execute(
                self.backend.lock_rows(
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
        return [
            ClaimRecord(
                job_id=r.job_id,
                attempt=r.attempt,
                worker_id=r.worker_id,
                claimed_at=r.claimed_at,
                ended_at=r.ended_at,
                outcome=r.outcome,
            )
            for r in self._retrying(lambda _: self._all(stmt))
        ]

    # -- waiting for work ------------------------------------------------------------

    def wait_for_work(self, timeout: float) -> bool:
        """Block up to ``timeout`` seconds for a job to become claimable: True as soon
        as a submit, release or reap is notified (PostgreSQL: LISTEN; a SQLite file:
        a wake-up socket, see :class:`jobs.backends.SocketListener`). Where neither
        exists (an in-memory SQLite), sleep and return False: the caller polls."""
        if self._listener is None:
            self._listener = self.backend.listener()
            if self._listener is None:
                time.sleep(timeout)
                return False
        return self._listener.wait(timeout)

    @property
    def notifies(self) -> bool:
        """Does :meth:`wait_for_work` wake on new work (else an idle worker must poll)?"""
        return self.backend.notifies

    # -- the worker registry -----------------------------------------------------------

    def register_worker(
        self,
        worker_id: str,
        *,
        lease_seconds: float,
        device: str | None = None,
        host: str | None = None,
        pid: int | None = None,
    ) -> None:
        """Add (or revive) ``worker_id`` in the registry, ``active``."""
        now = self.now()
        row = {
            "host": host or socket.gethostname(),
            "pid": os.getpid() if pid is None else pid,
            "device": device,
            "started_at": now,
            "current_job": None,
            "jobs_done": 0,
            "problem": None,
            **self._alive(now, lease_seconds),
        }

        def register(_):
            with self._write() as conn:
                updated = conn.execute(
                    workers_t.update().where(workers_t.c.id == worker_id).values(**row)
                ).rowcount
                if not updated:
                    conn.execute(workers_t.insert().values(id=worker_id, **row))

        self._retrying(register)

    def worker_heartbeat(self, worker_id: str, *, lease_seconds: float) -> bool:
        """An idle worker is alive (a busy one is heard from through its job's
        heartbeats). False if it is not registered."""

        def beat(_):
            with self._write() as conn:
                return conn.execute(
                    workers_t.update()
                    .where(workers_t.c.id == worker_id, workers_t.c.state != "stopped")
                    .values(**self._alive(self.now(), lease_seconds))
                ).rowcount

        return self._retrying(beat) == 1

    def worker_problem(self, worker_id: str, problem: str | None) -> None:
        """Record why ``worker_id`` is unhealthy (None: healthy again)."""

        def record(_):
            with self._write() as conn:
                conn.execute(
                    workers_t.update().where(workers_t.c.id == worker_id).values(problem=problem)
                )

        self._retrying(record)

    def worker_stopped(self, worker_id: str) -> None:
        """``worker_id`` stopped cleanly (its job was finished or handed back)."""

        def stop(_):
            with self._write() as conn:
                conn.execute(
                    workers_t.update()
                    .where(workers_t.c.id == worker_id)
                    .values(state="stopped", current_job=None, last_heartbeat=self.now())
                )

        self._retrying(stop)

    def workers(self, *, state: str | None = None, limit: int = 500) -> list[WorkerRecord]:
        """The registry, most recently started first. A worker whose lease ran out is
        reported ``lost`` even before a reap has marked it so."""
        now = self.now()
        w = workers_t.c
        silent = sa.and_(w.state == "active", w.lease_expires_at < now)
        stmt = sa.select(workers_t).order_by(w.started_at.desc()).limit(limit)
        if state == "active":
            stmt = stmt.where(w.state == "active", w.lease_expires_at >= now)
        elif state == "lost":
            stmt = stmt.where(sa.or_(w.state == "lost", silent))
        elif state is not None:
            stmt = stmt.where(w.state == state)
        records = []
        for r in self._retrying(lambda _: self._all(stmt)):
            silent = r.state == "active" and r.lease_expires_at < now
            record = WorkerRecord(
                id=r.id,
                host=r.host,
                pid=r.pid,
                device=r.device,
                started_at=r.started_at,
                last_heartbeat=r.last_heartbeat,
                current_job=None if silent else r.current_job,
                jobs_done=r.jobs_done,
                state="lost" if silent else r.state,
                problem=r.problem,
            )
            records.append(record)
        return records

    def forget_workers(self, older_than_seconds: float) -> int:
        """Delete lost and stopped workers not heard from for ``older_than_seconds``."""
        cutoff = self.now() - timedelta(seconds=older_than_seconds)

        def forget(_):
            with self._write() as conn:
                return conn.execute(
                    workers_t.delete().where(
                        workers_t.c.state != "active", workers_t.c.last_heartbeat < cutoff
                    )
                ).rowcount

        return self._retrying(forget)
