"""The jobs themselves (the API side of the queue): submit, read, list, cancel,
count.

A submission is one write transaction that (under the backend's submit lock:
SQLite's write lock, a PostgreSQL advisory lock) looks up the idempotency key, then
checks the queue depth against ``max_queue``, then inserts: a replay of a known key
is answered even when the queue is full, and no two submissions can both take the
last place. The job id is chosen before the first try, so a retry after a lost
commit finds the job instead of inserting a second one.
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import re
import uuid
from collections.abc import Iterable, Mapping
from datetime import datetime

import sqlalchemy as sa

from jobs import frame_info, routing, tasks
from jobs.db import Database
from jobs.events import emit_status
from jobs.leases import end_claim
from jobs.models import (
    FINISHED,
    IdempotencyConflict,
    InvalidCursor,
    InvalidTransition,
    Job,
    JobNotFound,
    JobStatus,
    NoFrames,
    QueueFull,
)
from jobs.registry import worker_done
from jobs.rows import JOB_COLUMNS, get_job, job_from_row
from jobs.schema import jobs as jobs_t
from jobs.schema import tasks as tasks_t

__all__ = ["JobQueue", "decode_cursor", "encode_cursor"]

_Q, _R = JobStatus.QUEUED.value, JobStatus.RUNNING.value
# A cursor holds a seq: a positive BIGINT, so at most 19 digits and below 2**63.
_SEQ = re.compile(r"[0-9]{1,19}")
_MAX_SEQ = 2**63 - 1


def encode_cursor(seq: int) -> str:
    return base64.urlsafe_b64encode(f"j1:{seq}".encode()).decode().rstrip("=")


def decode_cursor(cursor: str) -> int:
    """The seq in a cursor :func:`encode_cursor` made; :class:`InvalidCursor` for
    anything else (including numbers no seq can have)."""
    try:
        text = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
    except (ValueError, binascii.Error, UnicodeDecodeError):
        text = ""
    tag, _, seq = text.partition(":")
    if tag != "j1" or not _SEQ.fullmatch(seq) or int(seq) > _MAX_SEQ:
        raise InvalidCursor(
            f"invalid cursor {cursor[:80]!r}: pass the 'next' of a previous page, or none"
        )
    return int(seq)


def _replay(job: Job, body_sha256: str) -> Job:
    if job.body_sha256 != body_sha256:
        raise IdempotencyConflict(
            f"Idempotency-Key {job.idempotency_key!r} was used for another request body "
            f"(job {job.id})"
        )
    return job


RETRYABLE = (JobStatus.FAILED.value, JobStatus.CANCELLED.value)
_RETRIED = {
    "status": _Q,
    "error": None,
    "stats": None,
    "progress": 0.0,
    "started_at": None,
    "finished_at": None,
    "worker_id": None,
    "lease_expires_at": None,
    "heartbeat_at": None,
    "not_before": None,
    "image_key": None,
    "expired": False,
}
"""A retried job's values: as if just submitted, its id, scene and claims log kept."""


def _lock_status(conn, job_id: str) -> str:
    """Lock the job's row (waiting for other writers) and read its status;
    :class:`JobNotFound` if there is none."""
    status = conn.execute(
        sa.select(jobs_t.c.status).where(jobs_t.c.id == job_id).with_for_update()
    ).scalar()
    if status is None:
        raise JobNotFound(job_id)
    return status


def _farm_filters(stmt, labels, created_after, created_before):
    """``list``'s label and creation-time filters (each None: no filter)."""
    if labels:
        stmt = stmt.where(routing.label_clause(labels))
    if created_after is not None:
        stmt = stmt.where(jobs_t.c.created_at > created_after)
    if created_before is not None:
        stmt = stmt.where(jobs_t.c.created_at < created_before)
    return stmt


_QUEUED = sa.select(sa.func.count()).select_from(jobs_t).where(jobs_t.c.status == _Q)


class JobQueue:
    def __init__(self, db: Database):
        self.db = db

    def submit(
        self,
        scene: dict,
        *,
        output_format: str,
        priority: int = 0,
        idempotency_key: str | None = None,
        body_sha256: str,
        max_attempts: int = 3,
        max_queue: int | None = None,
        name: str | None = None,
        labels: Mapping[str, str] | None = None,
        requires: Iterable[str] = (),
        tile_pixel_samples: int | None = None,
        tile_rows: int = 256,
        tiled: bool = False,
        notify_url: str | None = None,
    ) -> tuple[Job, bool]:
        """Queue a job; ``(job, created)``. With an ``idempotency_key`` already used:
        the same ``body_sha256`` returns that job (``created`` False), another one
        raises :class:`IdempotencyConflict`. With ``max_queue``: :class:`QueueFull`
        when that many jobs are queued already (checked after the key). ``name``,
        ``labels`` and ``requires`` (the tags a worker needs) as :mod:`jobs.routing`
        checks them. Its tasks are inserted with it
        (:func:`jobs.tasks.plan`: one per frame, or tiles of ``tile_rows`` rows for a
        frame above ``tile_pixel_samples`` or when ``tiled``)."""
        if max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
        job_id = uuid.uuid4().hex
        planned = tasks.plan(
            scene, tile_pixel_samples=tile_pixel_samples, tile_rows=tile_rows, tiled=tiled
        )
        row = {
            "id": job_id,
            "status": _Q,
            "priority": int(priority),
            "attempts": 0,
            "releases": 0,
            "max_attempts": int(max_attempts),
            "progress": 0.0,
            "scene": scene,
            "output_format": output_format,
            "idempotency_key": idempotency_key,
            "body_sha256": body_sha256,
            "expired": False,
            **routing.job_columns(name, labels, requires),
            "notify_url": notify_url,  # checked by the caller (jobs.webhooks.check_url)
            "frames_total": len(tasks.frame_numbers(scene)),
        }
        return self.db.run(
            lambda retrying: self._insert(row, planned, body_sha256, max_queue, retrying)
        )

    def _insert(self, row: dict, planned: list, body_sha256: str, max_queue, retrying: bool):
        """Insert the job ``row`` and its ``planned`` tasks (one transaction, under the
        submit lock); ``(job, created)``, a replay of its Idempotency-Key answered."""
        job_id, idempotency_key = row["id"], row["idempotency_key"]
        if retrying:
            with contextlib.suppress(JobNotFound), self.db.read() as conn:
                return get_job(conn, job_id), True
        with self.db.write() as conn:
            self.db.backend.submit_lock(conn)
            if idempotency_key is not None:
                existing = conn.execute(
                    sa.select(*JOB_COLUMNS).where(jobs_t.c.idempotency_key == idempotency_key)
                ).first()
                if existing is not None:
                    return _replay(job_from_row(existing), body_sha256), False
            if max_queue is not None and (depth := conn.execute(_QUEUED).scalar_one()) >= max_queue:
                raise QueueFull(depth, max_queue)
            conn.execute(jobs_t.insert().values({**row, "created_at": self.db.now(conn)}))
            conn.execute(tasks_t.insert(), [{"job_id": job_id, **t} for t in planned])
            self.db.backend.notify_submitted(conn)
            emit_status(conn, job_id)
            return get_job(conn, job_id), True

    def get(self, job_id: str) -> Job:
        def read(_):
            with self.db.read() as conn:
                return get_job(conn, job_id)

        return self.db.run(read)

    def list(
        self,
        *,
        status: JobStatus | None = None,
        limit: int = 50,
        cursor: str | None = None,
        include_scene: bool = True,
        labels: Mapping[str, str] | None = None,
        created_after: datetime | None = None,
        created_before: datetime | None = None,
    ) -> tuple[list[Job], str | None]:
        """Newest first; ``(jobs, next_cursor)``, the cursor None on the last page.

        The cursor is opaque (base64url of the position after the page's last job);
        a bad one raises :class:`InvalidCursor` (a ``ValueError``). With
        ``include_scene=False`` the scenes are not loaded and ``Job.scene`` is ``{}``.
        ``labels``: only jobs carrying every one; ``created_after`` /
        ``created_before``: only jobs created after / before (exclusive) these times.
        """
        if limit < 1:
            raise ValueError(f"limit must be >= 1, got {limit}")
        cols = [jobs_t.c.seq, *JOB_COLUMNS]
        if not include_scene:
            cols = [c for c in cols if c.name != "scene"]
        stmt = sa.select(*cols).order_by(jobs_t.c.seq.desc()).limit(limit + 1)
        if status is not None:
            stmt = stmt.where(jobs_t.c.status == JobStatus(status).value)
        if cursor is not None:
            stmt = stmt.where(jobs_t.c.seq < decode_cursor(cursor))
        stmt = _farm_filters(stmt, labels, created_after, created_before)
        rows = self.db.all(stmt)
        page = rows[:limit]
        next_cursor = encode_cursor(page[-1].seq) if len(rows) > limit else None
        return [job_from_row(r) for r in page], next_cursor

    def cancel(self, job_id: str) -> Job:
        """queued or running -> cancelled, with every task not yet done (a running
        task's worker stops at its next tile: its heartbeat and ownership checks
        fail). Finished jobs raise :class:`InvalidTransition`."""
        return self.db.run(lambda retrying: self._cancel(job_id, retrying))

    def _cancel(self, job_id: str, retrying: bool) -> Job:
        with self.db.write() as conn:
            # FOR UPDATE (waiting, not skipping), tasks first (the lock order): a
            # worker completing a task at the same moment commits first or waits.
            tasks.lock_unfinished(conn, job_id)
            row = conn.execute(
                sa.select(jobs_t.c.status, jobs_t.c.attempts)
                .where(jobs_t.c.id == job_id)
                .with_for_update()
            ).first()
            if row is None:
                raise JobNotFound(job_id)
            if retrying and row.status == JobStatus.CANCELLED.value:
                return get_job(conn, job_id)  # our first try did commit
            if JobStatus(row.status) in FINISHED:
                raise InvalidTransition(
                    f"job {job_id} is {row.status}; only queued or running jobs can be cancelled"
                )
            now = self.db.now(conn)
            conn.execute(
                jobs_t.update()
                .where(jobs_t.c.id == job_id)
                .values(status=JobStatus.CANCELLED.value, finished_at=now, lease_expires_at=None)
            )
            for attempt in tasks.cancel_tasks(conn, job_id, now):
                end_claim(conn, job_id, attempt, "cancelled", now)
                worker_done(conn, job_id, attempt, succeeded=False)
            emit_status(conn, job_id)
            return get_job(conn, job_id)

    def set_priority(self, job_id: str, priority: int) -> Job:
        """Change a queued or running job's priority (the same again changes nothing);
        :class:`InvalidTransition` for a finished job."""
        return self.db.run(lambda _: self._set_priority(job_id, int(priority)))

    def _set_priority(self, job_id: str, priority: int) -> Job:
        with self.db.write() as conn:
            status = _lock_status(conn, job_id)
            if JobStatus(status) in FINISHED:
                raise InvalidTransition(
                    f"job {job_id} is {status}; only a queued or running job's priority "
                    "can be changed"
                )
            conn.execute(jobs_t.update().where(jobs_t.c.id == job_id).values(priority=priority))
            return get_job(conn, job_id)

    def retry(self, job_id: str, *, frames_only: bool = False, max_attempts: int = 3) -> Job:
        """failed or cancelled -> queued, with a fresh budget of ``max_attempts`` lost
        claims (``attempts`` goes on counting: it is the claims' fencing token). The
        error, stats, times and image key are cleared (such a job has no image; a master
        left by a fenced-out attempt is an orphan for ``sweep_images``). Every task is
        queued again (:func:`jobs.tasks.requeue`); with ``frames_only`` only those that
        did not succeed, the succeeded frames keeping their images (:class:`NoFrames`
        for a still job). :class:`InvalidTransition` in any other state."""
        if max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
        return self.db.run(
            lambda retrying: self._retry(job_id, frames_only, max_attempts, retrying)
        )

    def _retry(self, job_id: str, frames_only: bool, max_attempts: int, retrying: bool) -> Job:
        with self.db.write() as conn:
            t = tasks_t.c
            # Lock order: the job's task rows first, then its row (jobs.tasks).
            frames = conn.execute(
                sa.select(t.frame).where(t.job_id == job_id).order_by(t.seq).with_for_update()
            ).scalars().all()  # fmt: skip
            status = _lock_status(conn, job_id)
            if retrying and status == _Q:
                return get_job(conn, job_id)  # our first try did commit
            if status not in RETRYABLE:
                raise InvalidTransition(
                    f"job {job_id} is {status}; only a failed or cancelled job can be retried"
                )
            if frames_only and all(f is None for f in frames):
                raise NoFrames(
                    f"job {job_id} has no frames: retry the whole job (without ?frames=failed)"
                )
            if not tasks.requeue(conn, job_id, keep_succeeded=frames_only):
                raise InvalidTransition(
                    f"job {job_id} was stored before tasks existed and has none to run again: "
                    "submit its scene again"
                )
            # Each task queued again has a fresh budget of max_attempts lost claims.
            conn.execute(
                jobs_t.update()
                .where(jobs_t.c.id == job_id)
                .values(
                    max_attempts=max_attempts,
                    frames_done=tasks.frames_done(conn, job_id),
                    **_RETRIED,
                )
            )
            self.db.backend.notify_submitted(conn)
            emit_status(conn, job_id)
            return get_job(conn, job_id)

    def frames(self, job_id: str) -> list[frame_info.FrameInfo]:
        """The job's frames (a still job: one, ``frame`` None), each with its status,
        from its tasks (:func:`jobs.frame_info.frame_list`). :class:`JobNotFound` if none;
        a job stored before tasks existed and finished lists nothing."""

        def read(_):
            with self.db.read() as conn:
                get_job(conn, job_id)
                return frame_info.frame_list(conn, job_id)

        return self.db.run(read)

    def previews(self, job_id: str, frame: int | None) -> list:
        """The preview blobs (:mod:`jobs.preview`; None where none yet) of the render
        tasks of ``frame`` (None: a still's), top to bottom. :class:`JobNotFound` if
        no such job."""

        def read(_):
            with self.db.read() as conn:
                get_job(conn, job_id)
                return frame_info.frame_previews(conn, job_id, frame)

        return self.db.run(read)

    def queue_depth(self) -> int:
        return self.db.all(_QUEUED)[0][0]

    def counts(self) -> dict[str, int]:
        """Jobs by state, every state present (0 where none)."""
        out = {s.value: 0 for s in JobStatus}
        stmt = sa.select(jobs_t.c.status, sa.func.count()).group_by(jobs_t.c.status)
        for status, n in self.db.all(stmt):
            out[status] = n
        return out
