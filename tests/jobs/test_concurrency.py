"""Several processes on one queue: every job claimed exactly once, none lost."""

from __future__ import annotations

import collections
import multiprocessing as mp

from jobs.models import JobStatus
from jobs.store import JobStore
from jobs.worker import run_worker_process
from tests.jobs.helpers import submit, tiny_scene, wait_for


def _claim_all(url: str, worker_id: str, barrier) -> None:
    store = JobStore(url, migrate=False)
    barrier.wait()
    while (claim := store.claim(worker_id, 60)) is not None:
        assert store.complete(claim.job.id, claim.attempt, stats={}, image_key="k")
    store.close()


def test_claims_from_competing_processes_never_overlap(store_url):
    """The queue alone (no rendering): 4 processes racing on 400 jobs."""
    store = JobStore(store_url)
    ids = {submit(store).id for _ in range(400)}
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(4)
    procs = [ctx.Process(target=_claim_all, args=(store_url, f"q{i}", barrier)) for i in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0] * 4
    claims = store.claims()
    assert collections.Counter(c.job_id for c in claims) == dict.fromkeys(ids, 1)
    assert store.counts()["succeeded"] == 400
    store.close()


def test_four_workers_render_200_jobs_each_exactly_once(store_url, data_dir, worker_images):
    images = worker_images
    store = JobStore(store_url)
    ids = [submit(store, tiny_scene(16, 16)).id for _ in range(100)]
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    procs = [
        ctx.Process(
            target=run_worker_process,
            args=(store_url, str(data_dir)),
            kwargs={"worker_id": f"w{i}", "poll_seconds": 0.05, "stop": stop},
        )
        for i in range(4)
    ]
    for p in procs:
        p.start()
    try:
        ids += [submit(store, tiny_scene(16, 16)).id for _ in range(100)]  # while they run
        wait_for(lambda: store.counts()["succeeded"] == 200, timeout=150, interval=0.2)
    finally:
        stop.set()
        for p in procs:
            p.join(30)
    assert [p.exitcode for p in procs] == [0] * 4

    assert store.counts() == {s.value: 200 if s is JobStatus.SUCCEEDED else 0 for s in JobStatus}
    claims = store.claims()
    assert collections.Counter(c.job_id for c in claims) == dict.fromkeys(ids, 1)
    assert all(c.attempt == 1 and c.outcome == "succeeded" for c in claims)
    assert len({c.worker_id for c in claims}) >= 2  # the work was shared
    assert sorted(images.keys()) == sorted(f"{i}-1" for i in ids)
    store.close()
