"""Retention: old finished jobs lose their scene, then their rows; live jobs never."""

from __future__ import annotations

import numpy as np
import pytest

from jobs.housekeeping import sweep_images
from jobs.models import JobNotFound, JobStatus
from tests.jobs.helpers import submit, tiny_scene

DAY = 86400.0


def big_scene() -> dict:
    """A scene with a large inline mesh: most of its row is the scene."""
    scene = tiny_scene()
    rng = np.random.default_rng(5)
    vertices = rng.uniform(-1, 1, (300, 3)).round(6).tolist()
    faces = [[i, i + 1, i + 2] for i in range(0, 297, 3)]
    scene["objects"].append(
        {"type": "mesh", "vertices": vertices, "faces": faces, "material": "brass"}
    )
    return scene


def finish(store, images, outcome: str):
    job = submit(store, big_scene())
    claim = store.claim("w1", 30)
    assert claim.job.id == job.id
    if outcome == "succeeded":
        key = images.put(job.id, claim.attempt, np.zeros((2, 2, 3), np.float32), {})
        assert store.complete(job.id, claim.attempt, stats={}, image_key=key)
    elif outcome == "failed":
        assert store.fail(job.id, claim.attempt, error="kernel build failed")
    else:
        store.cancel(job.id)
    return store.get(job.id)


def test_old_jobs_lose_their_scene_then_their_rows(store, clock, images):
    done = finish(store, images, "succeeded")
    failed = finish(store, images, "failed")
    cancelled = finish(store, images, "cancelled")
    queued = submit(store, big_scene())
    sweep = lambda: sweep_images(store, images, 7 * DAY, orphan_grace=DAY)  # noqa: E731

    clock.advance(6 * DAY)
    assert sweep() == 0
    assert store.get(done.id).scene == big_scene()  # within the scene retention
    clock.advance(1.5 * DAY)
    assert sweep() == 1  # the image expired
    assert store.get(done.id).scene == {} and store.get(done.id).status is JobStatus.SUCCEEDED
    # A failed job keeps its scene (it may be retried) until the row goes.
    assert store.get(failed.id).scene == big_scene()
    assert store.get(queued.id).scene == big_scene()

    clock.advance(23 * DAY)  # 30.5 days after they finished
    sweep()
    for job in (done, failed, cancelled):
        with pytest.raises(JobNotFound):
            store.get(job.id)
        assert store.claims(job.id) == []
    assert not images.exists(done.image_key) and list(images.keys()) == []
    assert store.get(queued.id).status is JobStatus.QUEUED  # never pruned
    assert store.counts()["queued"] == 1 and sum(store.counts().values()) == 1


def test_retention_works_in_batches_and_can_be_turned_off(store, clock, images):
    jobs = [finish(store, images, "failed") for _ in range(5)]
    clock.advance(40 * DAY)
    kw = {"orphan_grace": DAY}
    sweep_images(store, images, 7 * DAY, job_retention_seconds=None, **kw)
    assert all(store.get(j.id) for j in jobs)  # None keeps them
    sweep_images(store, images, 7 * DAY, job_retention_seconds=30 * DAY, batch=2, **kw)
    assert store.counts()["failed"] == 3  # the oldest two went first
    with pytest.raises(JobNotFound):
        store.get(jobs[0].id)
    sweep_images(store, images, 7 * DAY, batch=2, **kw)
    sweep_images(store, images, 7 * DAY, batch=2, **kw)
    assert store.counts()["failed"] == 0


def test_pruning_frees_database_images_too(store_url, clock, data_dir):
    """On PostgreSQL images are rows: they go with their job."""
    from jobs.images import open_image_store
    from jobs.store import JobStore

    with JobStore(store_url, clock=clock) as s:
        images = open_image_store(s, data_dir)
        job = finish(s, images, "succeeded")
        assert images.exists(job.image_key)
        clock.advance(31 * DAY)
        sweep_images(s, images, 40 * DAY, orphan_grace=DAY)
        assert not images.exists(job.image_key)
        with pytest.raises(JobNotFound):
            s.get(job.id)
