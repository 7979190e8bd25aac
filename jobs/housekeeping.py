"""Housekeeping: image expiry, the sweep of orphaned images, job retention.

Imports neither pyopencl nor OpenImageIO: the API process runs the sweep
(``service.main``'s expiry loop), and so may an idle worker. Each pass of
:func:`sweep_images`:

1. marks the images of jobs that succeeded ``older_than_seconds`` ago expired and
   deletes them (the job answers ``410 Gone`` for its image);
2. deletes images no job points at, once ``orphan_grace`` old (an attempt that
   stored its image and then lost its lease), and this host's cached copies of
   images deleted elsewhere;
3. drops the stored scene of jobs that succeeded ``scene_retention_seconds`` ago
   (a big inline mesh is most of a job row; a succeeded job is never rendered
   again, so nothing reads it);
4. deletes the rows of jobs that finished (succeeded, failed or cancelled)
   ``job_retention_seconds`` ago, with their claims and images: the job then
   answers ``404``. ``None`` keeps them forever.

Steps 3 and 4 work in batches of ``batch`` rows, so one pass never holds the
database's write lock for long; what is left is done by the next pass. SQLite
reuses the freed pages for new rows; the file itself shrinks only by a ``VACUUM``.
"""

from __future__ import annotations

import time
from datetime import timedelta

import sqlalchemy as sa

from jobs.db import Database
from jobs.defaults import JOB_RETENTION_SECONDS, SCENE_RETENTION_SECONDS
from jobs.images import ImageStore
from jobs.models import JobStatus
from jobs.schema import claims as claims_t
from jobs.schema import images as images_t
from jobs.schema import jobs as jobs_t
from jobs.schema import tasks as tasks_t

__all__ = [
    "JOB_RETENTION_SECONDS",
    "SCENE_RETENTION_SECONDS",
    "drop_scenes",
    "expire_images",
    "prune_jobs",
    "sweep_images",
]

_FINISHED = [JobStatus.SUCCEEDED.value, JobStatus.FAILED.value, JobStatus.CANCELLED.value]


def expire_images(db: Database, older_than_seconds: float) -> list[str]:
    """Mark the images of jobs that succeeded at least ``older_than_seconds`` ago
    expired; return their image keys, for the caller to delete."""

    def expire(_) -> list[str]:
        with db.write() as conn:
            cutoff = db.now(conn) - timedelta(seconds=older_than_seconds)
            rows = conn.execute(
                db.backend.lock_rows(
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
            frames = _task_keys(conn, [r.id for r in rows])
        return [r.image_key for r in rows if r.image_key] + frames

    return db.run(expire)


def prune_jobs(db: Database, older_than_seconds: float, *, limit: int = 500) -> list[str]:
    """Delete up to ``limit`` finished jobs that finished at least
    ``older_than_seconds`` ago, with their claims and stored image rows; return the
    image keys they pointed at (for the caller to delete image files)."""

    def prune(_) -> list[str]:
        with db.write() as conn:
            cutoff = db.now(conn) - timedelta(seconds=older_than_seconds)
            rows = conn.execute(
                db.backend.lock_rows(
                    sa.select(jobs_t.c.id, jobs_t.c.image_key)
                    .where(jobs_t.c.status.in_(_FINISHED), jobs_t.c.finished_at <= cutoff)
                    .order_by(jobs_t.c.finished_at)
                    .limit(limit)
                )
            ).all()
            ids = [r.id for r in rows]
            frames = _task_keys(conn, ids)
            if ids:
                conn.execute(tasks_t.delete().where(tasks_t.c.job_id.in_(ids)))
                conn.execute(claims_t.delete().where(claims_t.c.job_id.in_(ids)))
                conn.execute(images_t.delete().where(images_t.c.job_id.in_(ids)))
                conn.execute(jobs_t.delete().where(jobs_t.c.id.in_(ids)))
        return [r.image_key for r in rows if r.image_key] + frames

    return db.run(prune)


def _task_keys(conn, job_ids: list[str]) -> list[str]:
    """The image keys of these jobs' frames and tiles (jobs.tasks) that are not also
    the job's own key."""
    if not job_ids:
        return []
    stmt = (
        sa.select(tasks_t.c.image_key)
        .join(jobs_t, jobs_t.c.id == tasks_t.c.job_id)
        .where(tasks_t.c.job_id.in_(job_ids), tasks_t.c.image_key.is_not(None))
        .where(sa.or_(jobs_t.c.image_key.is_(None), jobs_t.c.image_key != tasks_t.c.image_key))
    )
    return list(conn.execute(stmt).scalars())


def drop_scenes(db: Database, older_than_seconds: float, *, limit: int = 500) -> int:
    """Replace by ``{}`` the stored scene of up to ``limit`` jobs that succeeded at
    least ``older_than_seconds`` ago; how many."""

    def drop(_) -> int:
        with db.write() as conn:
            cutoff = db.now(conn) - timedelta(seconds=older_than_seconds)
            ids = (
                conn.execute(
                    db.backend.lock_rows(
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

    return db.run(drop)


def sweep_images(
    store,
    images: ImageStore,
    older_than_seconds: float,
    *,
    orphan_grace: float = 3600,
    job_retention_seconds: float | None = JOB_RETENTION_SECONDS,
    scene_retention_seconds: float | None = SCENE_RETENTION_SECONDS,
    batch: int = 500,
) -> int:
    """The housekeeping pass (see the module docstring) over ``store``, the
    :class:`jobs.store.JobStore` the images belong to. Returns how many images
    were deleted."""
    deleted = 0
    for key in store.expire_images(older_than_seconds):
        images.delete(key)
        deleted += 1
    # The grace covers a worker between storing its image and completing its job.
    for key in images.orphans(store.db, time.time() - orphan_grace):
        images.delete(key)
        deleted += 1
    images.prune_cache()
    if scene_retention_seconds is not None:
        drop_scenes(store.db, scene_retention_seconds, limit=batch)
    if job_retention_seconds is not None:
        for key in prune_jobs(store.db, job_retention_seconds, limit=batch):
            images.delete(key)  # the database's rows went with the job; files did not
            deleted += 1
    return deleted
