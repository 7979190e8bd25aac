"""Big frames in tiles: tile tasks claimed by any worker, assembled by the last one.

On SQLite and PostgreSQL (``store_url``), with the real PoCL kernel; the assembled
image is compared bit for bit with an untiled render of the same scene.
"""

from __future__ import annotations

import numpy as np
import pytest

from jobs.models import JobStatus
from jobs.store import JobStore
from jobs.tasks import plan
from jobs.worker import Worker
from kernels.image import read_image
from kernels.scene import parse_scene
from tests.jobs.helpers import heavy_scene, submit, tiny_scene


@pytest.fixture
def live_store(store_url):
    s = JobStore(store_url)
    yield s
    s.close()


def _tasks(store, job_id):
    from jobs.schema import tasks as tasks_t

    return store.db.all(tasks_t.select().where(tasks_t.c.job_id == job_id).order_by(tasks_t.c.n))


def test_plan_tiles_only_frames_above_the_threshold():
    small = tiny_scene(64, 40)
    assert [t["kind"] for t in plan(small, tile_pixel_samples=10_000, tile_rows=16)] == ["render"]
    tiled = plan(small, tile_pixel_samples=1000, tile_rows=16)
    assert [(t["y0"], t["y1"]) for t in tiled[:-1]] == [(0, 16), (16, 32), (32, 40)]
    assert tiled[-1]["kind"] == "assemble" and tiled[-1]["status"] == "waiting"
    # Asked for, or not: the threshold off (None) still tiles a job that asks.
    assert (
        len(plan(small, tile_pixel_samples=None, tile_rows=20, tiled=True)) == 2 + 1
    )  # 20 rounds up to 32
    # Bands start on a multiple of 16 rows whatever tile_rows says.
    assert plan(small, tile_pixel_samples=1, tile_rows=5)[1]["y0"] == 16


def test_tiled_image_is_bit_identical_to_the_untiled_one(
    live_store, worker_images, renderer, data_dir
):
    scene = heavy_scene(96, 72, spp=4)
    job = submit(live_store, scene, output_format="exr", tiled=True, tile_rows=16)
    assert len(_tasks(live_store, job.id)) == 5 + 1
    workers = [
        Worker(live_store, worker_images, renderer=renderer, worker_id=f"w{i}") for i in range(2)
    ]
    claimed = 0
    while workers[claimed % 2].run_once():
        claimed += 1
        if claimed < 5:
            assert live_store.get(job.id).status is JobStatus.RUNNING
    done = live_store.get(job.id)
    assert done.status is JobStatus.SUCCEEDED, done.error
    # five tiles, the last of them followed by its worker's assembly: six claims
    assert [c.outcome for c in live_store.claims(job.id)] == ["succeeded"] * 6
    assert done.stats["tiles"] == 5 and done.stats["rays"] == 96 * 72 * 4
    image, meta = read_image(worker_images.get_bytes(done.image_key, "exr"), "exr")
    untiled = renderer.render(parse_scene(scene)).image
    assert image.dtype == np.float32 and np.array_equal(image, untiled)
    # the tiles' own images are gone once the frame is stored
    tiles = [t for t in _tasks(live_store, job.id) if t.kind == "render"]
    assert not any(worker_images.exists(t.image_key) for t in tiles)


def test_assembly_taken_up_after_its_worker_dies(live_store, worker_images, renderer):
    """A worker that finished the last tile and died before assembling: the assembly
    is a task like the others, and the next claim assembles the frame."""
    scene = tiny_scene(40, 40)
    job = submit(live_store, scene, output_format="exr", tiled=True, tile_rows=16)
    worker = Worker(live_store, worker_images, renderer=renderer, worker_id="w")
    for _ in range(3):  # every tile, without the assembly its worker would claim
        claim = live_store.claim("w", 30)
        assert claim.task.kind == "render"
        result = renderer.render(parse_scene(scene), rows=claim.task.rows)
        key = worker_images.put(job.id, claim.attempt, result.image, {})
        assert live_store.complete(job.id, claim.attempt, stats=result.stats, image_key=key)
    # the "dead" worker claimed the assembly and its lease ran out
    dead = live_store.leases.claim_assembly(job.id, None, "dead", 0.05)
    assert dead is not None and dead.task.kind == "assemble"
    import time

    time.sleep(0.1)
    assert worker.run_once()  # reaps the dead claim, claims the assembly again
    done = live_store.get(job.id)
    assert done.status is JobStatus.SUCCEEDED, done.error
    image, _ = read_image(worker_images.get_bytes(done.image_key, "exr"), "exr")
    assert np.array_equal(image, renderer.render(parse_scene(scene)).image)
    outcomes = [c.outcome for c in live_store.claims(job.id)]
    assert outcomes == ["succeeded"] * 3 + ["expired", "succeeded"]
    assert not live_store.leases.owns(job.id, dead.attempt)


def test_cancel_stops_every_tile_not_yet_done(live_store, worker_images, renderer):
    job = submit(live_store, tiny_scene(40, 64), tiled=True, tile_rows=16)
    first = live_store.claim("w", 30)
    second = live_store.claim("w2", 30)
    assert {first.task.n, second.task.n} == {0, 1}
    live_store.cancel(job.id)
    assert not live_store.owns(job.id, first.attempt)
    assert not live_store.complete(job.id, second.attempt, stats={}, image_key="x")
    assert {t.status for t in _tasks(live_store, job.id)} == {"cancelled"}
    assert live_store.claim("w3", 30) is None
