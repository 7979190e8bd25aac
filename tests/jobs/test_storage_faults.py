"""Storage faults: a job whose image cannot be stored waits for the disk, no attempt
burnt; the worker reports itself unhealthy until its storage takes files again.

Tests run as root, where ``chmod`` does not stop a write. A *file* put where the
images directory was is what breaks writes for root as well: every ``mkdir`` and
``open`` below it fails with ENOTDIR or EEXIST, as a vanished or unmounted
directory would; removing the file and putting the directory back mends it.
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

import pytest

from jobs.models import JobStatus
from jobs.storage import is_storage_error, storage_problem
from jobs.store import JobStore
from jobs.worker import Worker
from tests.jobs.helpers import submit, tiny_scene, wait_for


@contextlib.contextmanager
def broken(directory: Path):
    """``directory`` replaced by a plain file (unwritable, even for root), then restored."""
    aside = directory.with_name(directory.name + ".aside")
    directory.rename(aside)
    directory.write_bytes(b"not a directory\n")
    try:
        yield
    finally:
        repair(directory)


def repair(directory: Path) -> None:
    aside = directory.with_name(directory.name + ".aside")
    if aside.exists():
        directory.unlink(missing_ok=True)
        aside.rename(directory)


def test_the_probe_names_the_directory_and_the_fault(tmp_path):
    good = tmp_path / "good"
    good.mkdir()
    assert storage_problem([good]) is None
    assert os.listdir(good) == []  # the probe leaves nothing behind
    with broken(good):
        problem = storage_problem([tmp_path, good])
        assert problem.startswith(f"{good} is not writable")
        assert is_storage_error(ValueError("exr: cannot open"), [good]) == problem
    assert is_storage_error(ValueError("exr: bad pixels"), [good]) is None
    assert is_storage_error(OSError(28, "No space left on device"), [good]) is not None
    assert "is full" in storage_problem([good], need_bytes=1 << 60)


def test_defer_backs_off_without_burning_attempts(store, clock):
    job = submit(store, max_attempts=1)
    delays = []
    for _ in range(3):
        claim = store.claim("w1", 30)
        assert claim is not None and claim.job.id == job.id
        delays.append(store.defer(job.id, claim.attempt, error="disk full", base_seconds=2))
        waiting = store.get(job.id)
        assert waiting.status is JobStatus.QUEUED and "disk full" in waiting.error
        assert store.claim("w1", 30) is None  # backing off
        clock.advance(delays[-1] - 0.5)
        assert store.claim("w1", 30) is None
        clock.advance(0.5)
    assert delays == [2, 4, 8]
    claim = store.claim("w1", 30)
    assert store.complete(job.id, claim.attempt, stats={}, image_key="k")
    done = store.get(job.id)
    assert done.status is JobStatus.SUCCEEDED and done.error is None and done.attempts == 4
    outcomes = [c.outcome for c in store.claims(job.id)]
    assert outcomes == ["deferred", "deferred", "deferred", "succeeded"]
    assert store.defer(job.id, claim.attempt, error="late") is None  # fenced


def test_defer_caps_the_back_off_and_is_fenced(store, clock):
    job = submit(store)
    claim = store.claim("w1", 30)
    store.cancel(job.id)
    assert store.defer(job.id, claim.attempt, error="x") is None
    assert store.get(job.id).status is JobStatus.CANCELLED
    other = submit(store)
    for _ in range(4):
        claim = store.claim("w1", 30)
        delay = store.defer(other.id, claim.attempt, error="x", base_seconds=1, max_seconds=3)
        clock.advance(delay)
    assert delay == 3


def test_worker_problem_is_shown_in_the_registry(store):
    store.register_worker("w1", lease_seconds=30)
    assert store.workers()[0].problem is None
    store.worker_problem("w1", "/data/images is not writable: Read-only file system")
    (w,) = store.workers()
    assert "Read-only" in w.problem
    store.worker_problem("w1", None)
    assert store.workers()[0].problem is None


def test_an_unwritable_disk_defers_the_job_and_marks_the_worker(
    store_url, images, renderer, data_dir
):
    from jobs.store import JobStore

    with JobStore(store_url) as live:
        job = submit(live, tiny_scene(16, 16), max_attempts=1)
        worker = Worker(
            live, images, renderer=renderer, worker_id="w-disk", storage_backoff_seconds=0.2
        )
        worker._register_or_beat()
        with broken(images.root):
            assert worker.run_once()  # rendered, could not store: handed back
            waiting = live.get(job.id)
            assert waiting.status is JobStatus.QUEUED and waiting.image_key is None
            assert waiting.error.startswith("waiting for storage (no attempt used)")
            assert "not writable" in waiting.error
            (record,) = live.workers()
            assert "not writable" in record.problem
            time.sleep(0.25)
            assert not worker.run_once()  # probes, still broken: claims nothing
            assert [c.outcome for c in live.claims(job.id)] == ["deferred"]
        # Mended: the next probe passes, the job runs, with max_attempts=1 still.
        done = wait_for(lambda: worker.run_once() and live.get(job.id), timeout=10)
        assert done.status is JobStatus.SUCCEEDED, done.error
        assert done.error is None and images.exists(done.image_key)
        assert live.workers()[0].problem is None and worker.storage_problem is None
        assert [c.outcome for c in live.claims(job.id)] == ["deferred", "succeeded"]


def test_a_render_error_still_fails_at_once(store_url, images, renderer, monkeypatch):
    """Only storage faults wait: an image OpenImageIO refuses on a good disk fails."""
    from jobs.store import JobStore

    def refuse(*_args, **_kw):
        raise ValueError("exr: cannot write: bad pixels")

    monkeypatch.setattr(images, "put", refuse)
    with JobStore(store_url) as live:
        job = submit(live)
        assert Worker(live, images, renderer=renderer).run_once()
        failed = live.get(job.id)
        assert failed.status is JobStatus.FAILED and "bad pixels" in failed.error


def test_a_worker_starting_on_broken_storage_waits_for_it(data_dir):
    """SQLite: the images are files in the data directory."""
    import threading

    from jobs.startup import open_images
    from jobs.store import JobStore

    data_dir.mkdir(parents=True, exist_ok=True)
    (data_dir / "images").mkdir()
    with JobStore(f"sqlite:///{data_dir}/jobs.db") as live, broken(data_dir / "images"):
        got, stop = [], threading.Event()
        thread = threading.Thread(target=lambda: got.append(open_images(live, data_dir, stop)))
        thread.start()
        time.sleep(0.3)
        assert thread.is_alive()  # waiting, not crashed
        repair(data_dir / "images")
        thread.join(10)
        assert got and got[0] is not None and got[0].root == data_dir / "images"


@contextlib.contextmanager
def immutable(directory: Path):
    """``chattr +i``: no new entries in ``directory``, for root too (ext4, xfs, btrfs;
    where the file system has no such flag the test is skipped, saying so)."""
    import subprocess

    done = subprocess.run(["chattr", "+i", str(directory)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"chattr +i does not work here: {done.stderr.strip()}")
    try:
        yield
    finally:
        subprocess.run(["chattr", "-i", str(directory)], check=True)


def test_a_conversion_is_served_uncached_when_the_cache_cannot_be_written(worker_images, store_url):
    """SQLite: the cache is the image's own directory; PostgreSQL: this host's
    image-cache directory. Either way the PNG comes back, just not cached."""
    import numpy as np

    from jobs.images import DatabaseImageStore
    from kernels.image import read_image

    image = np.full((4, 6, 3), 0.5, np.float32)
    in_database = isinstance(worker_images, DatabaseImageStore)
    if in_database:  # the database store writes only for a running attempt
        with JobStore(store_url) as store:
            job = submit(store)
            claim = store.claim("w1", 30)
            key = worker_images.put(job.id, claim.attempt, image, {})
    else:
        key = worker_images.put("ab" + "0" * 30, 1, image, {})
    cache_root = worker_images.cache.root if in_database else worker_images.root
    target = cache_root if in_database else worker_images._dir(key)
    with immutable(target):
        png = worker_images.get_bytes(key, "png")
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        assert read_image(png, "png")[0].shape == (4, 6, 3)
    assert not any(p.name.startswith("image.") for p in cache_root.rglob("*")), "cached"


@pytest.fixture(autouse=True)
def _mended(data_dir):
    yield
    repair(data_dir / "images")
