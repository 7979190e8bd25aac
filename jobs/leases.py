"""Claims, leases and fencing (the worker side of the queue), and the claims log.

A worker claims a *task* (:mod:`jobs.tasks`: a still job's one render, a frame, a
tile or a tile assembly). :meth:`Leases.claim` takes the next queued task (of the
highest-priority, then oldest job) in one write transaction, bumps the job's claim
counter ``attempts`` and gives the task a lease until its ``lease_expires_at``;
:meth:`Leases.heartbeat` extends it. The claim's attempt number is the fencing
token: every write a worker makes (heartbeat, complete, fail, release, defer) names
``(job_id, attempt)`` and only changes the task while it is still ``running`` under
that attempt. When a lease runs out, the next claim (or :meth:`Leases.reap_expired`)
takes the task up again under a new attempt, so the old worker's writes are refused
from then on. Until that happens a late worker still owns its task and may finish
it. The job's status, progress, image and stats follow from its tasks
(:func:`jobs.tasks.settle`, in the same transaction).

A task's lost claims count against the job's ``max_attempts``: once ``max_attempts``
claims of one task have expired the task, and so the job, is failed with the
reason. :meth:`Leases.release` (a worker shutting down cleanly) hands the task back
*without* burning an attempt: the claim still counts in ``attempts`` and the claims
log (so the fencing token stays unique), but the task's ``releases`` is bumped.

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

from jobs import tasks
from jobs.db import Database
from jobs.events import emit_progress, emit_status
from jobs.models import Claim, ClaimRecord, JobStatus
from jobs.registry import alive, claim_worker, mark_lost, worker_done
from jobs.rows import JOB_COLUMNS, job_from_row, record
from jobs.schema import claims as claims_t
from jobs.schema import jobs as jobs_t
from jobs.schema import workers as workers_t

__all__ = ["Leases", "end_claim", "owned"]

_Q, _R = JobStatus.QUEUED.value, JobStatus.RUNNING.value
owned = tasks.owned


def end_claim(conn: Connection, job_id: str, attempt: int, outcome: str, now) -> None:
    conn.execute(
        claims_t.update()
        .where(claims_t.c.job_id == job_id, claims_t.c.attempt == attempt)
        .values(ended_at=now, outcome=outcome)
    )


def cancel_siblings(conn: Connection, job_id: str, now, *, skip_locked: bool) -> None:
    """Cancel the job's unfinished tasks and end the claims of those running."""
    for attempt in tasks.cancel_tasks(conn, job_id, now, skip_locked=skip_locked):
        end_claim(conn, job_id, attempt, "cancelled", now)
        worker_done(conn, job_id, attempt, succeeded=False)


class Leases:
    def __init__(self, db: Database):
        self.db = db

    def claim(
        self, worker_id: str, lease_seconds: float, *, tags: tuple[str, ...] = ()
    ) -> Claim | None:
        """Take the next queued task (see :func:`jobs.tasks.claim_task`) of a job that a
        worker carrying ``tags`` may run (:func:`jobs.routing.claimable_clause`) with a lease
        of ``lease_seconds``; None when there is none. Expired leases are reaped
        first, in the same transaction."""
        return self.db.run(lambda _: self._claim(worker_id, lease_seconds, tags))

    def _claim(self, worker_id: str, lease_seconds: float, tags=()) -> Claim | None:
        with self.db.write() as conn:
            now = self.db.now(conn)
            self._reap(conn, now)
            found = tasks.claim_task(self.db, conn, now, tags=tags)
            if found is None:
                return None
            tasks.lock_job(conn, found.job_id)  # then the clock: the lease runs from here
            now = self.db.now(conn)
            return self._start(conn, found.seq, found.job_id, worker_id, now, lease_seconds)

    def _start(self, conn, seq: int, job_id: str, worker_id: str, now, lease_seconds) -> Claim:
        """Claim the locked task ``seq``: the task, the job, the claims log, the worker."""
        attempt = tasks.start(conn, seq, job_id, worker_id, now, lease_seconds)
        job = job_from_row(conn.execute(sa.select(*JOB_COLUMNS).where(jobs_t.c.id == job_id)).one())
        conn.execute(
            claims_t.insert().values(
                job_id=job_id, attempt=attempt, worker_id=worker_id, claimed_at=now
            )
        )
        conn.execute(
            workers_t.update()
            .where(workers_t.c.id == worker_id)
            .values(current_job=job_id, **alive(now, lease_seconds))
        )
        emit_status(conn, job_id)
        return Claim(job=job, attempt=attempt, task=tasks.task_of(conn, job_id, attempt))

    def claim_assembly(
        self, job_id: str, frame: int | None, worker_id: str, lease_seconds: float
    ) -> Claim | None:
        """Claim the assembly of ``frame`` if it is queued (the worker that finished
        its last tile takes it at once; if that worker dies first, any claim does)."""

        def claim(_):
            with self.db.write() as conn:
                t = tasks.tasks_t.c
                seq = conn.execute(
                    self.db.backend.lock_rows(
                        sa.select(t.seq).where(
                            tasks.of_frame(job_id, frame), t.kind == "assemble", t.status == _Q
                        )
                    )
                ).scalar()
                if seq is None:
                    return None
                tasks.lock_job(conn, job_id)
                now = self.db.now(conn)
                return self._start(conn, seq, job_id, worker_id, now, lease_seconds)

        return self.db.run(claim)

    def owns(self, job_id: str, attempt: int) -> bool:
        """A cheap read: does ``attempt`` still hold its task of ``job_id`` (running,
        the job not cancelled or failed, not taken up again)? Not retried."""
        with self.db.read() as conn:
            row = conn.execute(
                sa.select(sa.literal(1)).where(
                    owned(job_id, attempt),
                    sa.exists().where(jobs_t.c.id == job_id, jobs_t.c.status == _R),
                )
            ).first()
        return row is not None

    def heartbeat(
        self, job_id: str, attempt: int, *, progress: float, lease_seconds: float, preview=None
    ) -> bool:
        """Record the task's progress (and the job's, aggregated) and its live
        ``preview`` (:mod:`jobs.preview`; None keeps the stored one) and extend its
        lease and its worker's, counted from when the write lock is held. False when the
        attempt no longer holds the task (cancelled, or taken up again): the worker
        must stop. Not retried."""
        with self.db.write() as conn:
            held = conn.execute(
                sa.select(tasks.tasks_t.c.seq).where(owned(job_id, attempt)).with_for_update()
            ).first()
            if held is None:
                return False
            tasks.lock_job(conn, job_id)  # the lock order: the task, then the job
            now = self.db.now(conn)
            if not tasks.heartbeat(conn, job_id, attempt, progress, now, lease_seconds, preview):
                return False
            conn.execute(
                workers_t.update()
                .where(workers_t.c.id == claim_worker(job_id, attempt))
                .values(**alive(now, lease_seconds))
            )
            emit_progress(conn, job_id, progress)
        return True

    def finish(
        self,
        job_id: str,
        attempt: int,
        outcome: str,
        task_values: dict,
        *,
        job_values: dict | None = None,
        wait_seconds: float = 0.0,
    ) -> bool:
        """End ``attempt``'s claim with ``outcome``: its task gets ``task_values`` and
        the job is settled from its tasks (then ``job_values``), fenced; with
        ``wait_seconds`` the task is not claimable until that long after the write
        (the database's clock). A retry that finds the claim already ended with
        ``outcome`` (the first try's commit went through) reports success."""
        return self.db.run(
            lambda retrying: (
                (retrying and self._claim_outcome(job_id, attempt) == outcome)
                or self._finish_once(
                    job_id, attempt, outcome, task_values, job_values or {}, wait_seconds
                )
            )
        )

    def _claim_outcome(self, job_id: str, attempt: int) -> str | None:
        with self.db.read() as conn:
            return conn.execute(
                sa.select(claims_t.c.outcome).where(
                    claims_t.c.job_id == job_id, claims_t.c.attempt == attempt
                )
            ).scalar()

    def _finish_once(self, job_id, attempt, outcome, task_values, job_values, wait_seconds) -> bool:
        with self.db.write() as conn:
            locked = conn.execute(
                sa.select(tasks.tasks_t.c.seq).where(owned(job_id, attempt)).with_for_update()
            ).first()
            if locked is None:
                return False
            tasks.lock_job(conn, job_id)
            now = self.db.now(conn)
            if wait_seconds > 0:
                task_values = {**task_values, "not_before": now + timedelta(seconds=wait_seconds)}
            status = {"succeeded": "succeeded", "failed": "failed"}.get(outcome, _Q)
            task = tasks.finish(conn, job_id, attempt, status, now, **task_values)
            if task is None:
                return False
            if status == "failed":
                cancel_siblings(conn, job_id, now, skip_locked=True)
            if status == "succeeded" and task.kind == "render" and task.y0 is not None:
                tasks.ready_assembly(conn, job_id, task.frame)
            tasks.settle(conn, job_id, now, **job_values)
            end_claim(conn, job_id, attempt, outcome, now)
            worker_done(conn, job_id, attempt, succeeded=outcome == "succeeded")
            if outcome == "released" or status == "succeeded":
                self.db.backend.notify_submitted(conn)  # a task, or an assembly, to take
            emit_status(conn, job_id)
        return True

    def complete(
        self, job_id: str, attempt: int, *, stats: dict, image_key: str, preview=None
    ) -> bool:
        """The claim's task -> succeeded with its image (and its whole ``preview``,
        unless None), if ``attempt`` still holds it (and the job, once every frame is
        done)."""
        values = {"progress": 1.0, "stats": stats, "image_key": image_key, "error": None}
        if preview is not None:
            values["preview"] = preview
        return self.finish(job_id, attempt, "succeeded", values)

    def fail(self, job_id: str, attempt: int, *, error: str) -> bool:
        """The claim's task -> failed with ``error``, and so the job (its other tasks
        are cancelled), if ``attempt`` still holds the task."""
        task = self._task(job_id, attempt)
        if task is not None and task.frame is not None:
            error = f"frame {task.frame}: {error}"
        return self.finish(job_id, attempt, "failed", {"error": error})

    def _task(self, job_id: str, attempt: int):
        with self.db.read() as conn:
            return tasks.task_of(conn, job_id, attempt)

    def release(self, job_id: str, attempt: int) -> bool:
        """The claim's task -> queued (a worker shutting down): another worker takes
        it up. Does not count against ``max_attempts``."""
        return self.finish(
            job_id, attempt, "released", tasks.release_values(), job_values=_RELEASED
        )

    def defer(
        self,
        job_id: str,
        attempt: int,
        *,
        error: str,
        base_seconds: float = 1.0,
        max_seconds: float = 300.0,
    ) -> float | None:
        """The claim's task -> queued, not claimable for a back-off delay: the worker
        could not store the image (a storage fault, not the job's). Like
        :meth:`release` it does not count against ``max_attempts``; ``error`` says
        why it waits (on the job). The delay doubles with each deferral of the job,
        from ``base_seconds`` up to ``max_seconds``. Returns the delay, or None if
        ``attempt`` no longer holds the task."""
        earlier = self.db.all(
            sa.select(sa.func.count())
            .select_from(claims_t)
            .where(claims_t.c.job_id == job_id, claims_t.c.outcome == "deferred")
        )[0][0]
        delay = min(float(max_seconds), float(base_seconds) * 2.0 ** min(earlier, 30))
        deferred = self.finish(
            job_id,
            attempt,
            "deferred",
            tasks.release_values(),
            job_values={**_RELEASED, "error": error},
            wait_seconds=delay,
        )
        return delay if deferred else None

    def reap_expired(self) -> int:
        """Take up every running task whose lease has run out: back to queued, or
        failed (and its job) once ``max_attempts`` claims of it have expired; mark
        workers silent past their lease ``lost``. Returns how many tasks."""

        def reap(_):
            with self.db.write() as conn:
                return self._reap(conn, self.db.now(conn))

        return self.db.run(reap)

    def _reap(self, conn: Connection, now: datetime) -> int:
        expired = tasks.expire(conn, now, self.db.backend.lock_rows)
        failed = set()
        for job_id, attempt, error in expired:
            end_claim(conn, job_id, attempt, "expired", now)
            worker_done(conn, job_id, attempt, succeeded=False)
            if error is not None:
                failed.add(job_id)
        for job_id in sorted(failed):
            cancel_siblings(conn, job_id, now, skip_locked=True)
        for job_id in sorted({e[0] for e in expired}):
            tasks.lock_job(conn, job_id)
            tasks.settle(conn, job_id, now)
            emit_status(conn, job_id)
        if expired:
            self.db.backend.notify_submitted(conn)
        mark_lost(self.db, conn, now)
        return len(expired)

    def claims(self, job_id: str | None = None) -> list[ClaimRecord]:
        """The claims log (every claim ever made), oldest first."""
        stmt = sa.select(claims_t).order_by(claims_t.c.id)
        if job_id is not None:
            stmt = stmt.where(claims_t.c.job_id == job_id)
        return [record(ClaimRecord, r) for r in self.db.all(stmt)]


_RELEASED = {"releases": jobs_t.c.releases + 1}
"""A job's bookkeeping when one of its claims is handed back without using an attempt."""
