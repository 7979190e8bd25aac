"""The worker in this process, on the real OpenCL kernel (PoCL), small images."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from sqlalchemy.exc import OperationalError

from benchmarks.long_tiles import many_mirrors
from jobs.heartbeat import LeaseKeeper
from jobs.models import JobStatus
from jobs.store import JobStore
from jobs.worker import Worker, sweep_images
from kernels.image import read_image
from kernels.render import RenderError
from tests.jobs.helpers import TileCounter, submit, tiny_scene, wait_for


@pytest.fixture
def live_store(store_url):
    """A store on the real clock (leases and heartbeats in real time)."""
    s = JobStore(store_url)
    yield s
    s.close()


def make_worker(store, images, renderer, **kw) -> Worker:
    kw.setdefault("poll_seconds", 0.05)
    kw.setdefault("worker_id", "w-test")
    return Worker(store, images, renderer=renderer, **kw)


@pytest.fixture
def background():
    """Start a worker method in a thread; stopped and joined at teardown, so that a
    failing test never leaves a thread rendering on the shared OpenCL queue."""
    started: list[tuple[Worker, threading.Thread]] = []

    def start(worker: Worker, method: str = "run_once", *args) -> threading.Thread:
        thread = threading.Thread(target=getattr(worker, method), args=args, daemon=True)
        thread.start()
        started.append((worker, thread))
        return thread

    yield start
    for worker, thread in started:
        worker.request_stop(immediate=True)
        thread.join(60)


def test_run_once_renders_and_stores_the_image(live_store, images, renderer):
    job = submit(live_store, tiny_scene(64, 48), output_format="jpg")
    worker = make_worker(live_store, images, renderer, tile_rows=8)
    assert worker.run_once()
    done = live_store.get(job.id)
    assert done.status is JobStatus.SUCCEEDED, done.error
    assert done.progress == 1.0 and done.attempts == 1 and done.worker_id == "w-test"
    assert done.image_key == f"{job.id}-1"
    assert done.stats["device"] == renderer.device_name
    assert done.stats["rays"] == 64 * 48 and done.stats["render_seconds"] > 0
    pixels, meta = read_image(images.path(done.image_key))
    assert pixels.shape == (48, 64, 3) and pixels.dtype == np.float32
    assert pixels.max() > 0.1  # the sphere is lit
    assert meta["brass:job_id"] == job.id and meta["brass:attempt"] == 1
    assert images.get_bytes(done.image_key, done.output_format)[:3] == b"\xff\xd8\xff"
    assert not worker.run_once()  # the queue is empty


def test_cancelled_queued_job_never_runs(live_store, images, renderer):
    cancelled = submit(live_store)
    live_store.cancel(cancelled.id)
    other = submit(live_store)
    worker = make_worker(live_store, images, renderer)
    assert worker.run_once() and not worker.run_once()
    assert live_store.get(cancelled.id).status is JobStatus.CANCELLED
    assert live_store.claims(cancelled.id) == []
    assert live_store.get(cancelled.id).started_at is None
    assert live_store.get(other.id).status is JobStatus.SUCCEEDED


def test_cancel_running_job_stops_within_a_tile(
    live_store, images, renderer, background, slow_scene
):
    job = submit(live_store, slow_scene)
    counter = TileCounter(renderer)
    thread = background(make_worker(live_store, images, counter, tile_rows=8))
    wait_for(lambda: len(counter.tiles) >= 3)
    live_store.cancel(job.id)
    at_cancel = len(counter.tiles)
    thread.join(60)
    assert not thread.is_alive()
    assert len(counter.tiles) - at_cancel <= 1  # at most the tile in flight
    assert len(counter.tiles) < slow_scene["camera"]["height"] // 8
    final = live_store.get(job.id)
    assert final.status is JobStatus.CANCELLED and final.image_key is None
    assert list(images.keys()) == []
    assert [c.outcome for c in live_store.claims(job.id)] == ["cancelled"]


def test_progress_is_reported_while_rendering(live_store, images, renderer, background, slow_scene):
    job = submit(live_store, slow_scene)
    worker = make_worker(live_store, images, renderer, tile_rows=8, heartbeat_seconds=0.05)
    thread = background(worker)
    seen = wait_for(lambda: 0 < (j := live_store.get(job.id)).progress < 1 and j)
    assert seen.status is JobStatus.RUNNING
    thread.join(60)
    assert live_store.get(job.id).status is JobStatus.SUCCEEDED


@pytest.mark.parametrize(
    "error, reason",
    [
        (RenderError("kernel build failed: clBuildProgram -11"), "kernel build failed"),
        (
            RenderError("out of device memory: MEM_OBJECT_ALLOCATION_FAILURE"),
            "out of device memory",
        ),
        (MemoryError("host"), "render failed: MemoryError: host"),
    ],
)
def test_a_failing_render_fails_its_job_and_the_worker_lives_on(
    live_store, images, renderer, error, reason
):
    bad, good = submit(live_store), submit(live_store)
    worker = make_worker(live_store, images, TileCounter(renderer, fail_with=[error]))
    assert worker.run_once() and worker.run_once()
    failed = live_store.get(bad.id)
    assert failed.status is JobStatus.FAILED and reason in failed.error
    assert failed.image_key is None
    assert live_store.get(good.id).status is JobStatus.SUCCEEDED


def test_a_scene_the_worker_refuses_fails_the_job(live_store, images, renderer):
    scene = tiny_scene()
    scene["camera"]["width"] = 0
    job = submit(live_store, scene)
    assert make_worker(live_store, images, renderer).run_once()
    failed = live_store.get(job.id)
    assert failed.status is JobStatus.FAILED
    assert failed.error.startswith("invalid scene:") and "camera.width" in failed.error


def test_a_job_taken_up_meanwhile_keeps_the_other_attempts_result(
    live_store, images, renderer, monkeypatch
):
    """The render finishes after the lease was lost: complete is refused and the
    stale attempt's image is deleted."""
    job = submit(live_store, tiny_scene(32, 32))
    worker = make_worker(live_store, images, renderer)
    real_put = images.put

    def put_then_lose_the_lease(job_id, attempt, image, metadata, **kw):
        key = real_put(job_id, attempt, image, metadata, **kw)
        live_store.cancel(job_id)  # stands for "another attempt took it"
        return key

    monkeypatch.setattr(images, "put", put_then_lose_the_lease)
    assert worker.run_once()
    assert live_store.get(job.id).status is JobStatus.CANCELLED
    assert list(images.keys()) == []


def test_stop_lets_the_running_job_finish_within_the_grace(
    live_store, images, renderer, background, slow_scene
):
    job = submit(live_store, slow_scene)
    counter = TileCounter(renderer)
    worker = make_worker(live_store, images, counter, tile_rows=8, shutdown_grace=60)
    stop = threading.Event()
    thread = background(worker, "run_forever", stop)
    wait_for(lambda: len(counter.tiles) >= 2)
    submit(live_store)  # queued behind: must not be claimed after the stop
    stop.set()
    thread.join(60)
    assert not thread.is_alive()
    assert live_store.get(job.id).status is JobStatus.SUCCEEDED
    assert live_store.queue_depth() == 1


def test_stop_past_the_grace_releases_the_job(live_store, images, renderer, background, slow_scene):
    job = submit(live_store, slow_scene, max_attempts=1)
    counter = TileCounter(renderer)
    worker = make_worker(live_store, images, counter, tile_rows=8, shutdown_grace=0)
    stop = threading.Event()
    thread = background(worker, "run_forever", stop)
    wait_for(lambda: len(counter.tiles) >= 2)
    stop.set()
    at_stop = len(counter.tiles)
    thread.join(60)
    assert not thread.is_alive()
    assert len(counter.tiles) - at_stop <= 1
    back = live_store.get(job.id)
    assert back.status is JobStatus.QUEUED and back.attempts == 1 and back.worker_id is None
    assert [c.outcome for c in live_store.claims(job.id)] == ["released"]
    # Released, not burnt: with max_attempts=1 it still runs.
    assert make_worker(live_store, images, renderer, worker_id="next").run_once()
    assert live_store.get(job.id).status is JobStatus.SUCCEEDED


def test_request_stop_immediate_releases_at_the_next_tile(
    live_store, images, renderer, background, slow_scene
):
    job = submit(live_store, slow_scene)
    counter = TileCounter(renderer)
    worker = make_worker(live_store, images, counter, tile_rows=8, shutdown_grace=600)
    thread = background(worker, "run_forever")
    wait_for(lambda: len(counter.tiles) >= 2)
    worker.request_stop()
    at_stop = len(counter.tiles)
    wait_for(lambda: len(counter.tiles) >= at_stop + 2)  # within the grace: renders on
    assert live_store.get(job.id).status is JobStatus.RUNNING
    worker.request_stop(immediate=True)  # a second SIGTERM
    at_second = len(counter.tiles)
    thread.join(60)
    assert len(counter.tiles) - at_second <= 1
    assert live_store.get(job.id).status is JobStatus.QUEUED


def test_sweep_expires_old_images_and_orphans(live_store, images, renderer):
    kept, old = submit(live_store), submit(live_store)
    worker = make_worker(live_store, images, renderer)
    worker.run_once()
    worker.run_once()
    orphan = images.put(kept.id, 7, np.zeros((2, 2, 3), np.float32), {})  # a lost attempt
    time.sleep(0.05)
    assert sweep_images(live_store, images, 3600, orphan_grace=3600) == 0
    assert sweep_images(live_store, images, 3600, orphan_grace=0) == 1
    assert not images.exists(orphan)
    assert sweep_images(live_store, images, 0) == 2
    for job in (kept, old):
        j = live_store.get(job.id)
        assert j.expired and not images.exists(j.image_key)


def test_a_worker_without_its_device_takes_no_job(live_store, images):
    job = submit(live_store)
    worker = Worker(live_store, images, device="no-such-device-anywhere", poll_seconds=0.05)
    with pytest.raises(Exception, match="no-such-device-anywhere"):
        worker.run_forever(threading.Event())
    assert live_store.get(job.id).status is JobStatus.QUEUED
    assert live_store.claims() == []


def test_the_loop_survives_errors_outside_a_render(
    live_store, images, renderer, background, monkeypatch
):
    real_claim, calls = live_store.claim, []

    def flaky_claim(*args, **kw):
        calls.append(1)
        if len(calls) == 1:
            raise OperationalError("SELECT", {}, Exception("database is locked"))
        return real_claim(*args, **kw)

    monkeypatch.setattr(live_store, "claim", flaky_claim)
    job = submit(live_store)
    stop = threading.Event()
    thread = background(
        make_worker(live_store, images, renderer, poll_seconds=0.02), "run_forever", stop
    )
    wait_for(lambda: live_store.get(job.id).status is JobStatus.SUCCEEDED)
    assert thread.is_alive() and len(calls) >= 2
    stop.set()
    thread.join(10)
    assert not thread.is_alive()


# -- the lease while a tile runs -------------------------------------------------------


def test_the_lease_thread_keeps_a_job_while_the_render_thread_blocks(live_store):
    """No tile boundary for 2 s, a 0.6 s lease: the thread's heartbeats keep the job."""
    job = submit(live_store)
    claim = live_store.claim("w-test", 0.6)
    with LeaseKeeper(live_store, job.id, claim.attempt, lease_seconds=0.6, check_seconds=0.1) as k:
        time.sleep(2.0)  # what a long kernel wait looks like to other threads
        assert live_store.reap_expired() == 0
        assert live_store.claim("w-other", 0.6) is None
        assert k.writes >= 3 and not k.lost.is_set()
    assert live_store.owns(job.id, claim.attempt)


def test_the_lease_thread_notices_a_cancel_at_once(live_store):
    job = submit(live_store)
    claim = live_store.claim("w-test", 30)
    with LeaseKeeper(live_store, job.id, claim.attempt, lease_seconds=30, check_seconds=0.05) as k:
        live_store.cancel(job.id)
        assert k.lost.wait(2.0)


def one_tile_scene(renderer, seconds: float) -> dict:
    """The bug report's scene (``benchmarks/long_tiles.py``) with the samples per pixel that make one whole-image tile
    take about ``seconds`` here (timed at 4 spp)."""
    from kernels.scene import parse_scene

    probe = parse_scene(many_mirrors(4))
    renderer.render(probe, tile_rows=256)  # build
    t0 = time.perf_counter()
    renderer.render(probe, tile_rows=256)
    took = time.perf_counter() - t0
    k = min(16, max(2, math.ceil(math.sqrt(4 * seconds / took))))  # spp is a square k²
    return many_mirrors(k * k)


@pytest.mark.slow
@pytest.mark.serial  # a starved lease thread would lose the lease the test is about
def test_a_tile_longer_than_the_lease_does_not_lose_the_job(
    live_store, images, renderer, background
):
    """One tile of about 5 s on a 2 s lease, a second worker claiming all along: the
    job is claimed once and succeeds (pyopencl releases the GIL in the kernel wait,
    so the lease thread runs while the tile is in flight). The lease is 2 s, not
    less, so that a loaded machine's stalls of a second do not expire it."""
    lease = 2.0
    scene = one_tile_scene(renderer, 5.0)
    height = scene["camera"]["height"]
    job = submit(live_store, scene, max_attempts=1)
    counter = TileCounter(renderer)
    worker = make_worker(live_store, images, counter, tile_rows=height, lease_seconds=lease)
    thread = background(worker)
    wait_for(lambda: live_store.get(job.id).status is JobStatus.RUNNING)
    t0 = time.monotonic()
    while thread.is_alive():
        other = live_store.claim("w-other", lease)  # reaps expired leases first
        assert other is None, f"the job was taken up again after {time.monotonic() - t0:.1f} s"
        time.sleep(0.2)
    assert len(counter.tiles) == 1 and time.monotonic() - t0 > 2 * lease  # it outlasted the lease
    done = live_store.get(job.id)
    assert done.status is JobStatus.SUCCEEDED, done.error
    assert [(c.worker_id, c.outcome) for c in live_store.claims(job.id)] == [
        ("w-test", "succeeded")
    ]


@pytest.mark.serial  # the tile's size is measured, and held to 1.5 s
def test_a_cancel_lands_within_about_one_automatic_tile(
    live_store, images, renderer, background, slow_scene
):
    job = submit(live_store, slow_scene)
    counter = TileCounter(renderer)
    thread = background(make_worker(live_store, images, counter))  # automatic tiles
    wait_for(lambda: counter.tiles)
    t_cancel = time.monotonic()
    live_store.cancel(job.id)
    thread.join(60)
    took = time.monotonic() - t_cancel
    # TILE_SECONDS is the target; the machine is shared, so the bound is loose.
    assert took < 1.5, f"the render went on for {took:.2f} s after the cancel"
    assert live_store.get(job.id).image_key is None and list(images.keys()) == []
