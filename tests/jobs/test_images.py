"""FileImageStore: names made here, the files' layout, conversions cached (the
contract both image stores keep is ``test_image_stores.py``)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from jobs.images import FileImageStore, image_key, parse_image_key
from kernels.image import read_image

JOB = "0123456789abcdef0123456789abcdef"


def gradient(h=6, w=8) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([x / w, y / h, np.full_like(x, 1.5)], axis=-1)  # > 1 kept in EXR


def test_put_writes_the_float_master_once(images, data_dir):
    image = gradient()
    key = images.put(JOB, 2, image, {"brass:job_id": JOB, "brass:attempt": 2})
    assert key == f"{JOB}-2"
    master = data_dir / "images" / JOB[:2] / key / "master.exr"
    assert images.path(key) == master and images.exists(key)
    pixels, meta = read_image(master)
    np.testing.assert_array_equal(pixels, image)
    assert meta["brass:job_id"] == JOB and meta["brass:attempt"] == 2
    with pytest.raises(FileExistsError):
        images.put(JOB, 2, image * 0, {})
    np.testing.assert_array_equal(read_image(master)[0], image)  # unchanged
    assert [p.name for p in master.parent.iterdir()] == ["master.exr"]  # no temp files left
    assert images.put(JOB, 3, image, {}) == f"{JOB}-3"  # another attempt, another name


@pytest.mark.parametrize(
    "job_id, attempt",
    [
        ("../../etc/passwd", 1),
        (JOB.upper(), 1),
        (JOB + "0", 1),
        (JOB, 0),
        (JOB, -1),
        (JOB, "1"),
        (JOB, True),
    ],
)
def test_names_are_never_user_text(images, job_id, attempt):
    with pytest.raises(ValueError):
        images.put(job_id, attempt, gradient(), {})
    with pytest.raises(ValueError):
        image_key(job_id, attempt)


@pytest.mark.parametrize(
    "key", ["", "x", f"{JOB}", f"{JOB}-0", f"{JOB}-1/../x", f"../{JOB}-1", f"{JOB}-1\n"]
)
def test_bad_keys_are_refused(images, key):
    with pytest.raises(ValueError):
        parse_image_key(key)
    with pytest.raises(ValueError):
        images.get_bytes(key, "png")
    with pytest.raises(ValueError):
        images.delete(key)


@pytest.mark.parametrize(
    "fmt, magic",
    [("png", b"\x89PNG"), ("jpg", b"\xff\xd8\xff"), ("tiff", b"II*\x00"), ("exr", b"v/1\x01")],
)
def test_get_bytes_converts_on_demand_and_caches(images, fmt, magic):
    key = images.put(JOB, 1, gradient(), {"brass:job_id": JOB, "Software": "brass"})
    data = images.get_bytes(key, fmt)
    assert data.startswith(magic)
    pixels, _ = read_image(data, fmt)
    assert pixels.shape == (6, 8, 3)
    directory = images.path(key).parent
    if fmt != "exr":
        cached = directory / f"image.{fmt}"
        assert cached.read_bytes() == data
        mtime = cached.stat().st_mtime_ns
        assert images.get_bytes(key, fmt) == data
        assert cached.stat().st_mtime_ns == mtime  # served from the cache


def test_png_conversion_quantises_and_keeps_metadata(images):
    key = images.put(JOB, 1, gradient(), {"brass:job_id": JOB})
    pixels, meta = read_image(images.get_bytes(key, "png"), "png")
    np.testing.assert_allclose(pixels[..., 2], 1.0)  # 1.5 clamped
    assert meta["brass:job_id"] == JOB


def test_keys_lists_only_what_the_store_made(images, data_dir):
    a = images.put(JOB, 1, gradient(), {})
    b = images.put("f" * 32, 4, gradient(), {})
    os.makedirs(data_dir / "images" / "zz" / "junk")
    (data_dir / "images" / "stray.txt").write_text("x")
    assert sorted(images.keys()) == sorted([a, b])


def test_a_new_store_on_the_same_directory_sees_the_images(images, data_dir):
    key = images.put(JOB, 1, gradient(), {})
    assert FileImageStore(data_dir).get_bytes(key, "exr") == images.get_bytes(key, "exr")
