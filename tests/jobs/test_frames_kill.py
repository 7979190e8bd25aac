"""Three ``brass worker`` processes on one PostgreSQL, one SIGKILLed mid-task.

An animated job (a task per frame), and a frame in tiles (a task per band of rows
and the assembly): the killed worker's task is taken up again once its lease runs
out, every frame is stored exactly once, by the claim that completed it (no image of
the killed claim, no stale one), and a tiled frame is bit-identical to the untiled
render. Real worker processes, real PoCL, a real PostgreSQL (skipped without one).
"""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest
import sqlalchemy as sa

from jobs.images import open_image_store
from jobs.models import JobStatus
from jobs.schema import images as images_t
from jobs.schema import tasks as tasks_t
from jobs.store import JobStore
from kernels.image import read_image
from tests.jobs.helpers import calibrated_scene, submit, wait_for
from tests.service.conftest import launch_worker

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]

# Progress after every 8 rows, written at most every 50 ms: a task is seen rendering
# (progress > 0) well before it ends.
WORKER_ENV = {"BRASS_TILE_ROWS": "8", "BRASS_HEARTBEAT_SECONDS": "0.05"}


def _running(store, job_id):
    t = tasks_t.c
    return store.db.all(
        sa.select(t.worker_id, t.attempt).where(
            t.job_id == job_id, t.status == "running", t.kind == "render", t.progress > 0
        )
    )


def _tiles(store, job_id):
    t = tasks_t.c
    return store.db.all(sa.select(t.seq).where(t.job_id == job_id, t.kind == "render"))


def _stored_by(store, job_id, attempt) -> bool:
    i = images_t.c
    return bool(store.db.all(sa.select(i.attempt).where(i.job_id == job_id, i.attempt == attempt)))


def _kill_one_mid_task(store, job_id, workers) -> int:
    """SIGKILL the worker of a running render that has not stored its image; its attempt.

    Each candidate is frozen (SIGSTOP) before it is checked, so what the check reads
    stays true until the kill: the task still running under that attempt, and no
    image of it committed (an uncommitted write dies with the process). A worker
    killed after storing its image leaves it to the sweep of orphans
    (:mod:`jobs.housekeeping`), which is not run here."""
    pids = {w.proc.pid for w in workers}

    def frozen_mid_task():
        for row in _running(store, job_id):
            pid = int(row.worker_id.split(":")[1])
            assert pid in pids, row.worker_id
            os.kill(pid, signal.SIGSTOP)
            if any(r.attempt == row.attempt for r in _running(store, job_id)) and not (
                _stored_by(store, job_id, row.attempt)
            ):
                return pid, row.attempt
            os.kill(pid, signal.SIGCONT)
        assert not store.get(job_id).finished, store.get(job_id).error
        return None

    pid, attempt = wait_for(frozen_mid_task, timeout=120, interval=0.05, what="a task rendering")
    os.kill(pid, signal.SIGKILL)
    return attempt


def _check_stored_once(store, images, job_id, killed: int) -> list:
    """Every final task succeeded once, under the claim whose image it points at."""
    done = store.db.all(sa.select(tasks_t).where(tasks_t.c.job_id == job_id).order_by(tasks_t.c.n))
    assert {t.status for t in done} == {"succeeded"}
    finals = [t for t in done if t.kind == "assemble" or t.y0 is None]

    def stored():
        rows = store.db.all(sa.select(images_t.c.attempt).where(images_t.c.job_id == job_id))
        return sorted(a for (a,) in rows)

    # tiles' images are deleted once assembled (just after the job succeeded): what is
    # left is one image per frame
    want = sorted(t.attempt for t in finals)
    try:
        wait_for(lambda: stored() == want, timeout=30, what=f"only the frames' images {want}")
    except AssertionError as exc:
        raise AssertionError(f"{exc}; stored {stored()}, killed attempt {killed}") from None
    assert killed not in stored()
    outcomes = {c.attempt: c.outcome for c in store.claims(job_id)}
    assert outcomes[killed] == "expired"
    assert all(outcomes[t.attempt] == "succeeded" for t in done)
    for t in finals:
        pixels, meta = read_image(images.get_bytes(t.image_key, "exr"), "exr")
        assert meta["brass:attempt"] == t.attempt and meta["brass:job_id"] == job_id
        if t.frame is not None:
            assert meta["brass:frame"] == t.frame
    return finals


@pytest.fixture
def three_workers(pg_schema_url, tmp_path):
    store = JobStore(pg_schema_url)
    workers = [launch_worker(pg_schema_url, tmp_path / f"w{i}", env=WORKER_ENV) for i in range(3)]
    yield store, workers
    for w in workers:
        if w.proc.poll() is None:
            w.proc.send_signal(signal.SIGCONT)  # one a failed test left frozen
            w.proc.send_signal(signal.SIGTERM)
    for w in workers:
        w.proc.wait(60)
    store.close()


def test_a_killed_worker_loses_no_frame_and_stores_none_twice(three_workers, tmp_path, renderer):
    pytest.importorskip("kernels.animation")
    store, workers = three_workers
    doc = calibrated_scene(renderer, 1.0, tile_rows=8)  # about 1 s a frame
    doc["frames"] = {"start": 1, "end": 9, "step": 1}
    doc["animate"] = [{"path": "objects[0].center", "keys": [[1, [-1, 0, 0]], [9, [1, 0, 0]]]}]
    job = submit(store, doc, output_format="png", max_attempts=3)
    killed = _kill_one_mid_task(store, job.id, workers)
    done = wait_for(lambda: store.get(job.id).finished, timeout=240, what="the job finished")
    job = store.get(job.id)
    assert done and job.status is JobStatus.SUCCEEDED, job.error
    finals = _check_stored_once(store, open_image_store(store, tmp_path / "check"), job.id, killed)
    assert [t.frame for t in finals] == list(range(1, 10))


def test_tile_assembly_survives_a_killed_worker(three_workers, tmp_path, renderer):
    from kernels.scene import parse_scene

    store, workers = three_workers
    doc = calibrated_scene(renderer, 3.0, tile_rows=8)  # about 3 s in all
    height = doc["camera"]["height"]
    job = submit(store, doc, output_format="exr", tiled=True, tile_rows=height // 6)
    killed = _kill_one_mid_task(store, job.id, workers)
    wait_for(lambda: store.get(job.id).finished, timeout=240, what="the job finished")
    job = store.get(job.id)
    assert job.status is JobStatus.SUCCEEDED, job.error
    images = open_image_store(store, tmp_path / "check")
    (frame,) = _check_stored_once(store, images, job.id, killed)
    pixels, _ = read_image(images.get_bytes(frame.image_key, "exr"), "exr")
    assert np.array_equal(pixels, renderer.render(parse_scene(doc)).image)
    assert job.stats["tiles"] == len(_tiles(store, job.id)) >= 4
