"""A job's image path: the master and the job's own format written at ``put`` (from
the float image in memory), served as a file read, the same file a conversion makes;
the faster encoder settings keep every pixel of the previous ones."""

from __future__ import annotations

import time

import numpy as np
import OpenImageIO as oiio
import pytest

from jobs.images import FileImageStore, open_image_store
from jobs.store import JobStore
from kernels.image import quantize, read_image
from tests.jobs.helpers import submit

LEASE = 10.0


def busy_image(h=67, w=91, seed=3) -> np.ndarray:
    """Seeded values over [-0.2, 1.3], with exact halves, NaN and infinities."""
    rng = np.random.default_rng(seed)
    image = rng.uniform(-0.2, 1.3, (h, w, 3)).astype(np.float32)
    image[0, :8, 0] = (np.arange(8, dtype=np.float32) + 0.5) / 255
    image[1, 0] = [np.nan, np.inf, -np.inf]
    return image


def whole_array_quantize(image: np.ndarray) -> np.ndarray:
    """``round(255 · clamp(v, 0, 1))`` in float64 over the whole array at once."""
    v = np.clip(image.astype(np.float64), 0.0, 1.0) * 255.0
    return np.nan_to_num(np.floor(v + 0.5), nan=0.0).astype(np.uint8)


def libpng_default_png(pixels: np.ndarray, path) -> None:
    """The PNG encoder's settings before the measured ones: OIIO's default zlib level
    and libpng's adaptive filters."""
    spec = oiio.ImageSpec(pixels.shape[1], pixels.shape[0], 3, "uint8")
    out = oiio.ImageOutput.create("png")
    assert out.open(str(path), spec) and out.write_image(pixels) and out.close()


@pytest.fixture
def store(store_url):
    s = JobStore(store_url)
    yield s
    s.close()


def running(store) -> tuple[str, int]:
    job = submit(store)
    return job.id, store.claim("w", LEASE).attempt


def test_quantize_in_bands_is_the_whole_array_rounding():
    image = busy_image(700, 300)  # 210 000 pixels: more than one band
    np.testing.assert_array_equal(quantize(image), whole_array_quantize(image))


def test_the_png_keeps_every_pixel_of_the_previous_encoder(tmp_path):
    image = busy_image()
    store = FileImageStore(tmp_path)
    key = store.put("ab" * 16, 1, image, {"brass:job_id": "ab" * 16}, formats=("png",))
    ours, meta = read_image(store.get_bytes(key, "png"), "png")
    libpng_default_png(whole_array_quantize(image), tmp_path / "before.png")
    before, _ = read_image(tmp_path / "before.png")
    np.testing.assert_array_equal(ours, before)
    assert meta["brass:job_id"] == "ab" * 16


@pytest.mark.parametrize("fmt", ["png", "jpg", "tiff"])
def test_the_jobs_format_is_written_at_put_and_is_what_a_conversion_makes(store, tmp_path, fmt):
    """Both stores: the first fetch reads the file ``put`` wrote, and those bytes are
    the ones a conversion from the master gives (on a host that has only the master),
    later: every format carries the time the image was stored, not its own write time."""
    images = open_image_store(store, tmp_path / "worker-host")
    job_id, attempt = running(store)
    metadata = {"Software": "brass", "brass:job_id": job_id, "brass:attempt": attempt}
    key = images.put(job_id, attempt, busy_image(), metadata, formats=(fmt, "exr"))
    if fmt == "tiff":  # TIFF has a DateTime tag: convert in another second
        time.sleep(1.05)
    written = (
        (images if isinstance(images, FileImageStore) else images.cache)
        .path(key)
        .with_name(f"image.{fmt}")
    )
    assert written.is_file()
    served = images.get_bytes(key, fmt)
    assert served == written.read_bytes()

    written.unlink()  # now only the master: the conversion path
    assert images.get_bytes(key, fmt) == served
    master, found = read_image(images.get_bytes(key, "exr"), "exr")
    np.testing.assert_array_equal(master, busy_image())  # float32 kept exactly
    assert found["brass:attempt"] == attempt and found["compression"] == "rle"


def test_an_empty_cached_conversion_is_made_again(tmp_path):
    """A crash can leave a cache file that never reached the disk (empty)."""
    images = FileImageStore(tmp_path)
    key = images.put("cd" * 16, 2, busy_image(), {})
    good = images.get_bytes(key, "jpg")
    cached = images.path(key).with_name("image.jpg")
    cached.write_bytes(b"")
    assert images.get_bytes(key, "jpg") == good and cached.read_bytes() == good


def test_a_second_put_of_one_attempt_changes_nothing(tmp_path):
    images = FileImageStore(tmp_path)
    key = images.put("ef" * 16, 1, busy_image(), {}, formats=("png",))
    png = images.get_bytes(key, "png")
    with pytest.raises(FileExistsError):
        images.put("ef" * 16, 1, np.zeros((4, 4, 3), np.float32), {}, formats=("png",))
    assert images.get_bytes(key, "png") == png
    names = sorted(p.name for p in images.path(key).parent.iterdir())
    assert names == ["image.png", "master.exr"]  # no temporary files left
