"""Housekeeping: image expiry and the sweep of orphaned images.

Imports neither pyopencl nor OpenImageIO: the API process runs the sweep
(``service.main``'s expiry loop), and so may an idle worker.
"""

from __future__ import annotations

import time
from datetime import timedelta

import sqlalchemy as sa

from jobs.db import Database
from jobs.images import ImageStore
from jobs.models import JobStatus
from jobs.schema import jobs as jobs_t

__all__ = ["expire_images", "sweep_images"]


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
        return [r.image_key for r in rows if r.image_key]

    return db.run(expire)


def sweep_images(
    store, images: ImageStore, older_than_seconds: float, *, orphan_grace: float = 3600
) -> int:
    """Expire finished images older than ``older_than_seconds`` and delete them;
    also delete images no job points at (an attempt that stored its image and then
    lost its lease) once they are ``orphan_grace`` seconds old, and this host's
    cached copies of images gone elsewhere. ``store``: the
    :class:`jobs.store.JobStore` the images belong to. Returns how many images were
    deleted."""
    deleted = 0
    for key in store.expire_images(older_than_seconds):
        images.delete(key)
        deleted += 1
    # The grace covers a worker between storing its image and completing its job.
    for key in images.orphans(store.db, time.time() - orphan_grace):
        images.delete(key)
        deleted += 1
    images.prune_cache()
    return deleted
