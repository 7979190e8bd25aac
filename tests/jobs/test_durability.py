"""Worker processes that die or are told to stop mid-render (real processes, real
OpenCL, real SIGKILL/SIGTERM)."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal

import pytest

from jobs.models import FINISHED, JobStatus
from jobs.store import JobStore
from jobs.worker import run_worker_process
from tests.jobs.helpers import submit, wait_for

LEASE = 1.5


def start_worker(store_url: str, data_dir, worker_id: str, **kw) -> mp.Process:
    kw = {"lease_seconds": LEASE, "poll_seconds": 0.1, "tile_rows": 8, **kw}
    proc = mp.get_context("spawn").Process(
        target=run_worker_process,
        args=(store_url, str(data_dir)),
        kwargs={"worker_id": worker_id, **kw},
        name=f"worker-{worker_id}",
    )
    proc.start()
    return proc


def mid_render(store: JobStore, job_id: str, worker_id: str):
    job = store.get(job_id)
    assert job.status is not JobStatus.SUCCEEDED, "the render finished before the test got to it"
    return job.status is JobStatus.RUNNING and job.worker_id == worker_id and job.progress > 0


@pytest.fixture
def procs():
    started: list[mp.Process] = []
    yield started
    for p in started:
        if p.is_alive():
            p.kill()
        p.join(10)


def test_sigkill_mid_render_job_is_taken_up_and_stale_writes_refused(
    store_url, data_dir, worker_images, procs, slow_scene
):
    images = worker_images
    store = JobStore(store_url)
    job = submit(store, slow_scene, output_format="png")

    procs.append(a := start_worker(store_url, data_dir, "A"))
    wait_for(lambda: mid_render(store, job.id, "A"), timeout=60)
    procs.append(b := start_worker(store_url, data_dir, "B"))  # idle, polling
    os.kill(a.pid, signal.SIGKILL)
    a.join(10)
    assert a.exitcode == -signal.SIGKILL

    done = wait_for(lambda: (j := store.get(job.id)).status in FINISHED and j, timeout=90)
    assert done.status is JobStatus.SUCCEEDED, done.error
    assert done.worker_id == "B" and done.attempts == 2
    assert done.image_key == f"{job.id}-2"
    assert images.get_bytes(done.image_key, "png").startswith(b"\x89PNG")
    assert [(c.worker_id, c.attempt, c.outcome) for c in store.claims()] == [
        ("A", 1, "expired"),
        ("B", 2, "succeeded"),
    ]

    # Whatever the killed attempt might still have sent is refused.
    assert not store.owns(job.id, 1)
    assert not store.heartbeat(job.id, 1, progress=0.5, lease_seconds=LEASE)
    assert not store.complete(job.id, 1, stats={"stale": True}, image_key=f"{job.id}-1")
    assert not store.fail(job.id, 1, error="stale")
    assert not store.release(job.id, 1)
    assert store.get(job.id) == done
    assert sorted(images.keys()) == [f"{job.id}-2"]  # A died before writing an image

    os.kill(b.pid, signal.SIGTERM)
    b.join(30)
    assert b.exitcode == 0
    store.close()


def test_sigterm_mid_render_hands_the_job_back(
    store_url, data_dir, worker_images, procs, slow_scene
):
    images = worker_images
    store = JobStore(store_url)
    job = submit(store, slow_scene, max_attempts=1)

    procs.append(a := start_worker(store_url, data_dir, "A", shutdown_grace=0))
    wait_for(lambda: mid_render(store, job.id, "A"), timeout=60)
    os.kill(a.pid, signal.SIGTERM)
    a.join(30)
    assert a.exitcode == 0

    back = store.get(job.id)
    assert back.status is JobStatus.QUEUED and back.worker_id is None and back.progress == 0
    assert [(c.worker_id, c.outcome) for c in store.claims(job.id)] == [("A", "released")]
    assert list(images.keys()) == []
    store.close()
