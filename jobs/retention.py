"""Housekeeping: expire old images, delete orphans, prune old finished jobs.

:func:`sweep_images` is the housekeeping pass; the API process runs it every
``expiry_interval_seconds`` and an idle worker with ``image_ttl_seconds`` set
every ``sweep_seconds``. Each pass:

1. marks the images of jobs that succeeded ``older_than_seconds`` ago expired and
   deletes them (the job answers ``410 Gone`` for its image);
2. deletes image files no job points at, once ``orphan_grace`` old (an attempt that
   wrote its image and then lost its lease);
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

import logging
import time

from jobs.images import DatabaseImageStore, ImageStore, parse_image_key
from jobs.models import JobNotFound
from jobs.store import JobStore

__all__ = ["JOB_RETENTION_SECONDS", "SCENE_RETENTION_SECONDS", "prune_jobs", "sweep_images"]

log = logging.getLogger("brass.housekeeping")

JOB_RETENTION_SECONDS = 30 * 86400.0
"""Finished jobs are kept this long by default (then 404)."""
SCENE_RETENTION_SECONDS = 7 * 86400.0
"""Succeeded jobs' scene documents are kept this long by default (the image TTL's
default: after it neither the image nor the scene is kept)."""


def sweep_images(
    store: JobStore,
    images: ImageStore | DatabaseImageStore,
    older_than_seconds: float,
    *,
    orphan_grace: float = 3600,
    job_retention_seconds: float | None = JOB_RETENTION_SECONDS,
    scene_retention_seconds: float | None = SCENE_RETENTION_SECONDS,
    batch: int = 500,
) -> int:
    """The housekeeping pass (see the module docstring). Returns how many images
    were deleted."""
    deleted = 0
    for key in store.expire_images(older_than_seconds):
        images.delete(key)
        deleted += 1
    deleted += _delete_orphans(store, images, time.time() - orphan_grace)
    deleted += prune_jobs(
        store,
        images,
        job_retention_seconds=job_retention_seconds,
        scene_retention_seconds=scene_retention_seconds,
        batch=batch,
    )
    return deleted


def prune_jobs(
    store: JobStore,
    images: ImageStore | DatabaseImageStore,
    *,
    job_retention_seconds: float | None = JOB_RETENTION_SECONDS,
    scene_retention_seconds: float | None = SCENE_RETENTION_SECONDS,
    batch: int = 500,
) -> int:
    """Steps 3 and 4 of the pass, one batch each; how many images were deleted."""
    if scene_retention_seconds is not None:
        dropped = store.drop_scenes(scene_retention_seconds, limit=batch)
        if dropped:
            log.info("dropped the scenes of %d old succeeded job(s)", dropped)
    if job_retention_seconds is None:
        return 0
    keys = store.prune_jobs(job_retention_seconds, limit=batch)
    for key in keys:
        images.delete(key)  # the database's rows went with the job; files did not
    return len(keys)


def _delete_orphans(store: JobStore, images, cutoff: float) -> int:
    """Delete images no job points at, created before ``cutoff`` (POSIX seconds)."""
    deleted = 0
    if isinstance(images, DatabaseImageStore):  # the same test, in one query
        for key in images.orphans(cutoff):
            images.delete(key)
            deleted += 1
        images.prune_cache()  # this host's copies of images deleted elsewhere
        return deleted
    for key in list(images.keys()):
        job_id, _ = parse_image_key(key)
        try:
            job = store.get(job_id)
        except JobNotFound:
            job = None
        if job is not None and job.image_key == key and not job.expired:
            continue  # the job's image
        # The grace covers a worker between writing its image and completing.
        created = images.created(key)
        if created is None or created > cutoff:
            continue
        images.delete(key)
        deleted += 1
    return deleted
