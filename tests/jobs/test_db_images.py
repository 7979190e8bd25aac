"""DatabaseImageStore (images in the job store's database, as on PostgreSQL), on
every backend: what only it does (fencing, per-host caches). The contract both
image stores keep is ``test_image_stores.py``."""

from __future__ import annotations

import time

import numpy as np
import pytest

from jobs.housekeeping import sweep_images
from jobs.images import DatabaseImageStore, FileImageStore, NotOwned, open_image_store
from jobs.models import JobStatus
from jobs.store import JobStore
from jobs.worker import Worker
from kernels.image import read_image
from tests.jobs.helpers import submit, tiny_scene

LEASE = 10.0


def gradient(h=6, w=8) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([x / w, y / h, np.full_like(x, 1.5)], axis=-1)


@pytest.fixture
def host_a(store, tmp_path):
    return DatabaseImageStore(store, tmp_path / "host-a")


@pytest.fixture
def host_b(store, tmp_path):
    return DatabaseImageStore(store, tmp_path / "host-b")


def running(store):
    job = submit(store)
    return job.id, store.claim("w", LEASE).attempt


def test_put_stores_the_master_once_in_the_database(store, host_a, tmp_path):
    job_id, attempt = running(store)
    key = host_a.put(job_id, attempt, gradient(), {"brass:job_id": job_id, "brass:attempt": 1})
    assert key == f"{job_id}-{attempt}" and host_a.exists(key)
    assert list(host_a.keys()) == [key]
    pixels, meta = read_image(host_a.get_bytes(key, "exr"), "exr")
    np.testing.assert_array_equal(pixels, gradient())
    assert meta["brass:job_id"] == job_id and meta["brass:attempt"] == 1
    with pytest.raises(FileExistsError):
        host_a.put(job_id, attempt, gradient() * 0, {})
    np.testing.assert_array_equal(read_image(host_a.master(key), "exr")[0], gradient())
    assert not (tmp_path / "host-a" / "images").exists()  # nothing but the cache on disk


def test_a_stale_attempt_cannot_store_an_image(store, host_a, clock):
    job = submit(store)
    stale = store.claim("dead", 1)
    clock.advance(2)
    fresh = store.claim("alive", LEASE)  # took the job up
    with pytest.raises(NotOwned):
        host_a.put(job.id, stale.attempt, gradient(), {})
    assert host_a.put(job.id, fresh.attempt, gradient(), {}) == f"{job.id}-{fresh.attempt}"
    store.cancel(job.id)
    with pytest.raises(NotOwned):
        host_a.put(job.id, fresh.attempt + 1, gradient(), {})
    assert list(host_a.keys()) == [f"{job.id}-{fresh.attempt}"]


@pytest.mark.parametrize(
    "fmt, magic",
    [("png", b"\x89PNG"), ("jpg", b"\xff\xd8\xff"), ("tiff", b"II*\x00"), ("exr", b"v/1\x01")],
)
def test_another_host_converts_on_demand_and_caches_locally(store, host_a, host_b, tmp_path, fmt, magic):  # fmt: skip
    job_id, attempt = running(store)
    key = host_a.put(job_id, attempt, gradient(), {"brass:job_id": job_id, "Software": "brass"})
    data = host_b.get_bytes(key, fmt)
    assert data.startswith(magic)
    pixels, meta = read_image(data, fmt)
    assert pixels.shape == (6, 8, 3)
    if fmt in ("png", "exr"):  # JPEG and TIFF keep only the standard tags
        assert meta["brass:job_id"] == job_id
    name = "master.exr" if fmt == "exr" else f"image.{fmt}"
    cached = tmp_path / "host-b" / "image-cache" / "images" / job_id[:2] / key / name
    assert cached.read_bytes() == data
    assert not (tmp_path / "host-a" / "image-cache" / "images" / job_id[:2]).exists()
    assert host_b.get_bytes(key, fmt) == data  # from the cache


def test_delete_everywhere_and_prune_other_hosts_caches(store, host_a, host_b):
    job_id, attempt = running(store)
    key = host_a.put(job_id, attempt, gradient(), {})
    host_a.get_bytes(key, "png")
    host_b.get_bytes(key, "png")
    host_a.delete(key)
    assert not host_a.exists(key) and not host_b.exists(key)
    with pytest.raises(FileNotFoundError):
        host_a.get_bytes(key, "png")
    assert host_b.prune_cache() == 1  # its copy of an image deleted elsewhere
    with pytest.raises(FileNotFoundError):
        host_b.get_bytes(key, "jpg")
    host_a.delete(key)  # twice is fine
    assert host_b.prune_cache() == 0


def test_open_image_store_follows_the_database(store, tmp_path):
    images = open_image_store(store, tmp_path)
    expected = DatabaseImageStore if store.backend.name == "postgresql" else FileImageStore
    assert type(images) is expected


def test_sweep_expires_database_images_and_orphans(store_url, tmp_path, renderer):
    live = JobStore(store_url)  # the real clock: orphan ages are wall-clock times
    try:
        images = DatabaseImageStore(live, tmp_path / "h")
        kept = submit(live, tiny_scene(8, 8))
        worker = Worker(live, images, renderer=renderer, worker_id="w")
        assert worker.run_once()
        done = live.get(kept.id)
        assert done.status is JobStatus.SUCCEEDED and images.exists(done.image_key)
        # An orphan: an attempt that stored its image, then lost the job.
        other = submit(live, tiny_scene(8, 8))
        claim = live.claim("w", 0.01)
        orphan = images.put(other.id, claim.attempt, gradient(), {})
        time.sleep(0.05)
        live.reap_expired()
        assert sweep_images(live, images, 3600, orphan_grace=3600) == 0
        assert sweep_images(live, images, 3600, orphan_grace=0) == 1
        assert not images.exists(orphan) and images.exists(done.image_key)
        assert sweep_images(live, images, 0) == 1
        assert live.get(kept.id).expired and list(images.keys()) == []
    finally:
        live.close()


def test_a_worker_whose_job_was_cancelled_stores_no_image(store_url, tmp_path, renderer, monkeypatch):  # fmt: skip
    live = JobStore(store_url)
    try:
        images = DatabaseImageStore(live, tmp_path / "h")
        job = submit(live, tiny_scene(16, 16))
        worker = Worker(live, images, renderer=renderer, worker_id="w")
        real_render = renderer.render

        def render_then_cancel(*args, **kw):
            result = real_render(*args, **kw)
            live.cancel(job.id)
            return result

        monkeypatch.setattr(renderer, "render", render_then_cancel)
        assert worker.run_once()
        assert live.get(job.id).status is JobStatus.CANCELLED
        assert list(images.keys()) == []
    finally:
        live.close()
