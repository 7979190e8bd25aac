"""Claims, leases and fencing (the worker side of the queue), and the claims log.

:meth:`Leases.claim` takes the next queued job (highest priority, then oldest) in
one write transaction, increments its ``attempts`` and gives the worker a lease until
``lease_expires_at``; :meth:`Leases.heartbeat` extends it. The attempt number is the
fencing token: every write a worker makes (heartbeat, complete, fail, release) names
it and only changes the row while the job is still ``running`` *under that attempt*.
When a lease runs out, the next claim (or :meth:`Leases.reap_expired`) takes the job
up again, which bumps the attempt, so the old worker's writes are refused from then
on. Until that happens a late worker still owns its job and may finish it.

``attempts`` counts claims. A claim lost to an expired lease counts against
``max_attempts``: once ``max_attempts`` such claims have expired the job is failed
with the reason. :meth:`Leases.release` (a worker shutting down cleanly) hands the
job back *without* burning an attempt: the claim still counts in ``attempts`` and
the claims log (so the fencing token stays unique), but ``releases`` is bumped and
the limit is checked against ``attempts - releases``.

Every deadline is computed from the database's clock, read after the transaction
holds its locks (see :mod:`jobs.db`). A fenced write whose commit was hidden by a
dropped connection finds its own outcome in the claims log on the retry and reports
success; :meth:`Leases.owns` and :meth:`Leases.heartbeat` are not retried (a
rendering worker asks again at its next tile).
"""

from __future__ import annotations

from datetime import datetime, timedelta

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from jobs.db import Database
from jobs.models import Claim, ClaimRecord, JobStatus
from jobs.registry import alive, claim_worker, mark_lost, worker_done
from jobs.routing import claimable_clause
from jobs.rows import JOB_COLUMNS, job_from_row, record
from jobs.schema import claims as claims_t
from jobs.schema import jobs as jobs_t
from jobs.schema import workers as workers_t

__all__ = ["Leases", "end_claim", "owned"]

_Q, _R = JobStatus.QUEUED.value, JobStatus.RUNNING.value

_REQUEUED = {
    "status": _Q,
    "releases": jobs_t.c.releases + 1,
    "worker_id": None,
    "started_at": None,
    "progress": 0.0,
}
"""A job's values when its claim is handed back without using an attempt."""


def owned(job_id: str, attempt: int):
    """The WHERE clause every fenced write carries."""
    return sa.and_(jobs_t.c.id == job_id, jobs_t.c.attempts == attempt, jobs_t.c.status == _R)


def end_claim(conn: Connection, job_id: str, attempt: int, outcome: str, now) -> None:
    conn.execute(
        claims_t.update()
        .where(claims_t.c.job_id == job_id, claims_t.c.attempt == attempt)
        .values(ended_at=now, outcome=outcome)
    )


def _lock_owned(conn: Connection, job_id: str, attempt: int) -> bool:
    """Lock the job row if ``attempt`` holds it (waiting for other writers, so that
    the clock read next is taken after the wait)."""
    return (
        conn.execute(
            sa.select(jobs_t.c.seq).where(owned(job_id, attempt)).with_for_update()
        ).first()
        is not None
    )


class Leases:
    def __init__(self, db: Database):
        self.db = db

    def claim(
        self, worker_id: str, lease_seconds: float, *, tags: tuple[str, ...] = ()
    ) -> Claim | None:
        """Take the next queued job (highest priority, then oldest) that a worker
        carrying ``tags`` may run (:func:`jobs.routing.claimable_clause`) with a lease
        of ``lease_seconds``; None when there is none. Expired leases are reaped
        first, in the same transaction."""
        return self.db.run(lambda _: self._claim(worker_id, lease_seconds, tags))

    def _claim(self, worker_id: str, lease_seconds: float, tags=()) -> Claim | None:
        with self.db.write() as conn:
            now = self.db.now(conn)
            self._reap(conn, now)
            seq = conn.execute(
                self.db.backend.lock_rows(
                    sa.select(jobs_t.c.seq)
                    .where(
                        jobs_t.c.status == _Q,
                        sa.or_(jobs_t.c.not_before.is_(None), jobs_t.c.not_before <= now),
                        claimable_clause(tags),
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
            job = job_from_row(
                conn.execute(sa.select(*JOB_COLUMNS).where(jobs_t.c.seq == seq)).one()
            )
            conn.execute(
                claims_t.insert().values(
                    job_id=job.id, attempt=job.attempts, worker_id=worker_id, claimed_at=now
                )
            )
            conn.execute(
                workers_t.update()
                .where(workers_t.c.id == worker_id)
                .values(current_job=job.id, **alive(now, lease_seconds))
            )
        return Claim(job=job, attempt=job.attempts)

    def owns(self, job_id: str, attempt: int) -> bool:
        """A cheap read: does ``attempt`` still hold ``job_id`` (running, not cancelled,
        not taken up again)? Not retried."""
        with self.db.read() as conn:
            row = conn.execute(sa.select(sa.literal(1)).where(owned(job_id, attempt))).first()
        return row is not None

    def heartbeat(
        self, job_id: str, attempt: int, *, progress: float, lease_seconds: float
    ) -> bool:
        """Record progress and extend the lease (the job's and its worker's), counted
        from when the write lock is held. False when the attempt no longer holds the
        job (cancelled, or taken up again): the worker must stop. Not retried."""
        with self.db.write() as conn:
            if not _lock_owned(conn, job_id, attempt):
                return False
            now = self.db.now(conn)
            conn.execute(
                jobs_t.update()
                .where(owned(job_id, attempt))
                .values(
                    progress=min(max(float(progress), 0.0), 1.0),
                    heartbeat_at=now,
                    lease_expires_at=now + timedelta(seconds=lease_seconds),
                )
            )
            conn.execute(
                workers_t.update()
                .where(workers_t.c.id == claim_worker(job_id, attempt))
                .values(**alive(now, lease_seconds))
            )
        return True

    def finish(
        self, job_id: str, attempt: int, outcome: str, *, wait_seconds: float = 0.0, **values
    ) -> bool:
        """End ``attempt``'s claim with ``outcome`` and set ``values``, fenced; with
        ``wait_seconds`` the job is not claimable until that long after the write
        (the database's clock). A retry that finds the claim already ended with
        ``outcome`` (the first try's commit went through) reports success."""
        return self.db.run(
            lambda retrying: (
                (retrying and self._claim_outcome(job_id, attempt) == outcome)
                or self._finish_once(job_id, attempt, outcome, values, wait_seconds)
            )
        )

    def _claim_outcome(self, job_id: str, attempt: int) -> str | None:
        with self.db.read() as conn:
            return conn.execute(
                sa.select(claims_t.c.outcome).where(
                    claims_t.c.job_id == job_id, claims_t.c.attempt == attempt
                )
            ).scalar()

    def _finish_once(
        self, job_id: str, attempt: int, outcome: str, values: dict, wait_seconds: float
    ) -> bool:
        with self.db.write() as conn:
            if not _lock_owned(conn, job_id, attempt):
                return False
            now = self.db.now(conn)
            if outcome in ("succeeded", "failed"):
                values = {**values, "finished_at": now}
            if wait_seconds > 0:
                values = {**values, "not_before": now + timedelta(seconds=wait_seconds)}
            conn.execute(
                jobs_t.update()
                .where(owned(job_id, attempt))
                .values(lease_expires_at=None, **values)
            )
            end_claim(conn, job_id, attempt, outcome, now)
            worker_done(conn, job_id, attempt, succeeded=outcome == "succeeded")
            if outcome == "released":
                self.db.backend.notify_submitted(conn)
        return True

    def complete(self, job_id: str, attempt: int, *, stats: dict, image_key: str) -> bool:
        """running -> succeeded, if ``attempt`` still holds the job."""
        return self.finish(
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
        return self.finish(job_id, attempt, "failed", status=JobStatus.FAILED.value, error=error)

    def release(self, job_id: str, attempt: int) -> bool:
        """running -> queued (a worker shutting down): another worker takes it up.
        Does not count against ``max_attempts``."""
        return self.finish(job_id, attempt, "released", **_REQUEUED)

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
        earlier = self.db.all(
            sa.select(sa.func.count())
            .select_from(claims_t)
            .where(claims_t.c.job_id == job_id, claims_t.c.outcome == "deferred")
        )[0][0]
        delay = min(float(max_seconds), float(base_seconds) * 2.0 ** min(earlier, 30))
        deferred = self.finish(
            job_id, attempt, "deferred", wait_seconds=delay, **_REQUEUED, error=error
        )
        return delay if deferred else None

    def reap_expired(self) -> int:
        """Take up every running job whose lease has run out: back to queued, or
        failed once ``max_attempts`` claims have expired; mark workers silent past
        their lease ``lost``. Returns how many jobs."""

        def reap(_):
            with self.db.write() as conn:
                return self._reap(conn, self.db.now(conn))

        return self.db.run(reap)

    def _reap(self, conn: Connection, now: datetime) -> int:
        rows = conn.execute(
            self.db.backend.lock_rows(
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
            conn.execute(
                jobs_t.update()
                .where(owned(r.id, r.attempts))
                .values(lease_expires_at=None, **_expired_values(r, now))
            )
            end_claim(conn, r.id, r.attempts, "expired", now)
            worker_done(conn, r.id, r.attempts, succeeded=False)
        if rows:
            self.db.backend.notify_submitted(conn)
        mark_lost(self.db, conn, now)
        return len(rows)

    def claims(self, job_id: str | None = None) -> list[ClaimRecord]:
        """The claims log (every claim ever made), oldest first."""
        stmt = sa.select(claims_t).order_by(claims_t.c.id)
        if job_id is not None:
            stmt = stmt.where(claims_t.c.job_id == job_id)
        return [record(ClaimRecord, r) for r in self.db.all(stmt)]


def _expired_values(r, now: datetime) -> dict:
    """The job's new values when the lease of its claim ``r`` ran out."""
    lost = r.attempts - r.releases
    if lost < r.max_attempts:
        return {"status": _Q, "worker_id": None, "started_at": None, "progress": 0.0}
    return {
        "status": JobStatus.FAILED.value,
        "finished_at": now,
        "error": (
            f"the lease expired {lost} time(s), max_attempts={r.max_attempts}: "
            f"the worker died, hung or lost its device (last worker "
            f"{r.worker_id}, attempt {r.attempts}, lease expired at "
            f"{r.lease_expires_at.isoformat()})"
        ),
    }
