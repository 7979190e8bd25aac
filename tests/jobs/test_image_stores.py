"""The image store contract (:class:`jobs.images.ImageStore`): both stores pass it,
each with the database it goes with (``open_image_store``): files on SQLite, the
database on PostgreSQL."""

from __future__ import annotations

import time

import numpy as np
import pytest

from jobs.images import ImageStore, ImageTooLarge, open_image_store
from jobs.store import JobStore
from kernels.image import read_image
from tests.jobs.helpers import submit

LEASE = 10.0


def gradient(h=6, w=8) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([x / w, y / h, np.full_like(x, 1.5)], axis=-1)


@pytest.fixture
def store(store_url):
    """On the real clock: image ages are compared with wall-clock times."""
    s = JobStore(store_url)
    yield s
    s.close()


@pytest.fixture
def image_store(store, tmp_path):
    images = open_image_store(store, tmp_path / "host")
    assert isinstance(images, ImageStore)
    return images


def running(store) -> tuple[str, int]:
    job = submit(store)
    return job.id, store.claim("w", LEASE).attempt


def test_put_once_then_get_the_master(store, image_store):
    job_id, attempt = running(store)
    key = image_store.put(job_id, attempt, gradient(), {"brass:job_id": job_id})
    assert key == f"{job_id}-{attempt}" and image_store.exists(key)
    assert list(image_store.keys()) == [key]
    created = image_store.created(key)
    assert created is not None and abs(created - time.time()) < 60
    with pytest.raises(FileExistsError):
        image_store.put(job_id, attempt, gradient() * 0, {})
    pixels, meta = read_image(image_store.get_bytes(key, "exr"), "exr")
    np.testing.assert_array_equal(pixels, gradient())  # the first write, float, > 1 kept
    assert meta["brass:job_id"] == job_id


@pytest.mark.parametrize("fmt, alias", [("png", ".PNG"), ("jpg", "jpeg"), ("tiff", "tif")])
def test_conversions_are_made_once_and_accept_aliases(store, image_store, fmt, alias):
    job_id, attempt = running(store)
    key = image_store.put(job_id, attempt, gradient(), {})
    data = image_store.get_bytes(key, fmt)
    assert image_store.get_bytes(key, alias) == data  # the cached conversion
    pixels, _ = read_image(data, fmt)
    if fmt == "tiff":  # float, like the master
        np.testing.assert_array_equal(pixels, gradient())
    else:  # 8-bit: clamped, then rounded (JPEG: lossy too)
        atol = 0.5 / 255 + 1e-6 if fmt == "png" else 0.03
        np.testing.assert_allclose(pixels, np.clip(gradient(), 0, 1), atol=atol)


def test_conversions_over_the_pixel_bound_are_refused(store, image_store):
    job_id, attempt = running(store)
    key = image_store.put(job_id, attempt, gradient(6, 8), {})
    with pytest.raises(ImageTooLarge, match="6x8|8x6") as info:
        image_store.get_bytes(key, "png", max_pixels=47)
    assert "exr" in str(info.value) and info.value.max_pixels == 47
    assert image_store.get_bytes(key, "png", max_pixels=48)  # exactly at the bound
    assert image_store.get_bytes(key, "exr", max_pixels=1)  # the master is not converted


def test_delete_then_gone(store, image_store):
    job_id, attempt = running(store)
    key = image_store.put(job_id, attempt, gradient(), {})
    image_store.get_bytes(key, "png")
    image_store.delete(key)
    image_store.delete(key)  # twice is fine
    assert not image_store.exists(key) and image_store.created(key) is None
    for fmt in ("exr", "png"):
        with pytest.raises(FileNotFoundError):
            image_store.get_bytes(key, fmt)


@pytest.mark.parametrize("key", ["", "x", "../etc", "0123456789abcdef0123456789abcdef-0"])
def test_bad_keys_and_formats_are_refused(image_store, key):
    for call in (lambda: image_store.get_bytes(key, "png"), lambda: image_store.delete(key)):
        with pytest.raises(ValueError):
            call()
    with pytest.raises(ValueError, match="supported"):
        image_store.get_bytes("0123456789abcdef0123456789abcdef-1", "gif")


def test_orphans_are_images_no_live_job_points_at(store, image_store):
    job_id, attempt = running(store)
    lost = image_store.put(job_id, attempt, gradient(), {})  # its attempt then lost the job
    store.release(job_id, attempt)
    attempt = store.claim("w", LEASE).attempt
    kept = image_store.put(job_id, attempt, gradient(), {})
    assert store.complete(job_id, attempt, stats={}, image_key=kept)
    assert image_store.orphans(store.db, time.time() - 3600) == []  # too young yet
    assert image_store.orphans(store.db, time.time() + 1) == [lost]
    store.expire_images(0)
    assert sorted(image_store.orphans(store.db, time.time() + 1)) == sorted([lost, kept])
