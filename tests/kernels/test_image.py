"""Tests for kernels.image: quantisation, formats, metadata, atomic writes."""

import os

import numpy as np
import pytest

from kernels.image import (
    FORMATS,
    ImageFormat,
    encode_image,
    format_from_path,
    quantize,
    read_image,
    write_image,
)

# JPEG at quality 95, 4:4:4, on a smooth gradient image: per-channel error against
# the quantised input stays within 6 8-bit steps (5 observed), mean within 1 (0.82).
JPEG_TOLERANCE_STEPS = 6
JPEG_MEAN_TOLERANCE_STEPS = 1.0

METADATA = {
    "brass:scene_sha256": "ab" * 32,
    "brass:kernel": "spheres=1 planes=2 lights=3",
    "brass:samples_per_pixel": 4,
    "brass:exposure": 1.25,
    "Software": "Brass 0.1.0",
}


def _float_image(h=12, w=17):
    rng = np.random.default_rng(1234)
    img = rng.uniform(-0.5, 2.5, size=(h, w, 3)).astype(np.float32)
    img[0, 0] = [0.0, 1.0, 1e-7]
    img[0, 1] = [-3.0, 65504.0, 3.4e30]  # beyond half range: needs float32 storage
    img[0, 2] = [1.0 / 3.0, np.pi, -1e-30]
    return img


def _smooth_image(h=32, w=48):
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([x / (w - 1), y / (h - 1), 0.5 + 0.4 * np.sin(x / 5.0)], axis=-1).astype(
        np.float32
    )


def test_formats_table():
    assert set(FORMATS) == {"png", "jpg", "exr", "tiff"}
    assert FORMATS["png"] == ImageFormat("png", ".png", "image/png", False)
    assert FORMATS["jpg"] == ImageFormat("jpg", ".jpg", "image/jpeg", False)
    assert FORMATS["exr"] == ImageFormat("exr", ".exr", "image/x-exr", True)
    assert FORMATS["tiff"] == ImageFormat("tiff", ".tiff", "image/tiff", True)


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("a.png", "png"),
        ("a.PNG", "png"),
        ("dir/a.jpg", "jpg"),
        ("a.JPEG", "jpg"),
        ("a.jpeg", "jpg"),
        ("a.exr", "exr"),
        ("a.tif", "tiff"),
        ("a.TIFF", "tiff"),
        ("x.y.Exr", "exr"),
    ],
)
def test_format_from_path(name, expected, tmp_path):
    assert format_from_path(name) == expected
    assert format_from_path(tmp_path / name) == expected


@pytest.mark.parametrize("name", ["a.bmp", "a", "a.png.bak", "png"])
def test_format_from_path_rejects(name):
    with pytest.raises(ValueError, match=r"\.png.*\.tiff"):
        format_from_path(name)


def test_quantize_round_vs_truncate():
    values = np.array(
        [
            0.0,
            np.nextafter(0.5 / 255, 0.0),  # just below the first rounding boundary
            0.5 / 255,  # exactly 0.5 steps: rounds up
            np.nextafter(0.5 / 255, 1.0),
            1.0 / 255,
            254.6 / 255,
            254.4 / 255,
            1.0,
            1.2,
            -0.1,
            np.nan,
            np.inf,
            -np.inf,
        ],
        dtype=np.float64,
    )
    img = np.repeat(values[None, :, None], 3, axis=2)
    rnd = quantize(img)
    trunc = quantize(img, "truncate")
    assert rnd.dtype == np.uint8 and trunc.dtype == np.uint8
    assert rnd.shape == img.shape
    assert rnd[0, :, 0].tolist() == [0, 0, 1, 1, 1, 255, 254, 255, 255, 0, 0, 255, 0]
    assert trunc[0, :, 0].tolist() == [0, 0, 0, 0, 1, 254, 254, 255, 255, 0, 0, 255, 0]
    assert np.array_equal(quantize(img, mode="round"), rnd)


def test_quantize_float32_grid_round_trips():
    # k/255 in float32 must quantise back to k under the spec's rounding.
    k = np.arange(256)
    img = np.repeat((k / 255.0).astype(np.float32)[None, :, None], 3, axis=2)
    assert np.array_equal(quantize(img)[0, :, 0], k)


def test_quantize_rejects_bad_input():
    with pytest.raises(ValueError, match="mode"):
        quantize(np.zeros((2, 2, 3)), "floor")
    with pytest.raises(ValueError, match="shape"):
        quantize(np.zeros((2, 2, 4)))
    with pytest.raises(ValueError, match="shape"):
        quantize(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="float"):
        quantize(np.zeros((2, 2, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="numpy"):
        quantize([[[0.0, 0.0, 0.0]]])


@pytest.mark.parametrize("fmt", ["exr", "tiff"])
def test_float_formats_round_trip_exactly(fmt, tmp_path):
    img = _float_image()
    path = tmp_path / f"out{FORMATS[fmt].extension}"
    write_image(path, img)
    back, _ = read_image(path)
    assert back.dtype == np.float32 and back.shape == img.shape
    assert np.array_equal(back, img)
    assert back.max() > 1 and back.min() < 0


@pytest.mark.parametrize("quantization", ["round", "truncate"])
def test_png_round_trips_quantised_values(quantization, tmp_path):
    img = _float_image()
    path = tmp_path / "out.png"
    write_image(path, img, quantization=quantization)
    back, _ = read_image(path)
    assert back.dtype == np.float32 and back.shape == img.shape
    assert back.min() >= 0.0 and back.max() <= 1.0
    assert np.array_equal(np.rint(back * 255).astype(np.uint8), quantize(img, quantization))


def test_jpeg_round_trip_within_tolerance(tmp_path):
    img = _smooth_image()
    path = tmp_path / "out.jpg"
    write_image(path, img)
    back, _ = read_image(path)
    assert back.dtype == np.float32 and back.shape == img.shape
    diff = np.abs(np.rint(back * 255) - quantize(img).astype(np.float64))
    assert diff.max() <= JPEG_TOLERANCE_STEPS
    assert diff.mean() <= JPEG_MEAN_TOLERANCE_STEPS


def test_format_argument_overrides_extension(tmp_path):
    img = _float_image()
    path = tmp_path / "render.bin"
    write_image(path, img, format="exr")
    back, _ = read_image(path, format="exr")
    assert np.array_equal(back, img)
    with pytest.raises(ValueError, match="not png"):
        read_image(path, format="png")


def test_metadata_exr_keeps_everything_typed(tmp_path):
    path = tmp_path / "out.exr"
    write_image(path, _float_image(), metadata=METADATA)
    _, md = read_image(path)
    for key, value in METADATA.items():
        assert md[key] == value
        assert type(md[key]) is type(value)


def test_metadata_png_keeps_everything_as_strings(tmp_path):
    path = tmp_path / "out.png"
    write_image(path, _float_image(), metadata=METADATA)
    _, md = read_image(path)
    for key, value in METADATA.items():
        assert md[key] == str(value)


@pytest.mark.parametrize("fmt", ["tiff", "jpg"])
def test_metadata_tiff_jpeg_keep_standard_tags_and_render_settings(fmt, tmp_path):
    path = tmp_path / f"out{FORMATS[fmt].extension}"
    metadata = dict(METADATA, ImageDescription="a test render", Copyright="nobody")
    write_image(path, _float_image(), metadata=metadata)
    _, md = read_image(path)
    assert md["Software"] == "Brass 0.1.0"
    if fmt == "jpg":
        assert md["jpeg:subsampling"] == "4:4:4"
    assert md["ImageDescription"] == "a test render"
    assert md["Copyright"] == "nobody"
    # The render settings read back with their types, as from EXR
    for key in ("brass:scene_sha256", "brass:kernel", "brass:samples_per_pixel", "brass:exposure"):
        assert md[key] == METADATA[key]
        assert type(md[key]) is type(METADATA[key])


@pytest.mark.parametrize("fmt", ["tiff", "jpg"])
def test_metadata_tiff_jpeg_without_description_adds_none(fmt):
    data = encode_image(_float_image(), fmt, metadata={"brass:kernel": "k", "Software": "s"})
    _, md = read_image(data)
    assert md["brass:kernel"] == "k" and md["Software"] == "s"
    assert "ImageDescription" not in md and "brass_metadata" not in md


@pytest.mark.parametrize("fmt", ["tiff", "jpg"])
def test_metadata_tiff_jpeg_plain_description_that_looks_like_json(fmt):
    for text in ("{not json", '{"a": 1}'):
        _, md = read_image(encode_image(_float_image(), fmt, metadata={"ImageDescription": text}))
        assert md["ImageDescription"] == text


def test_metadata_rejects_bad_values(tmp_path):
    with pytest.raises(ValueError, match="brass:bad"):
        write_image(tmp_path / "a.exr", _float_image(), metadata={"brass:bad": [1, 2]})
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_encode_image_bytes_decode_to_same_image(fmt, tmp_path):
    img = _smooth_image() * 1.5 - 0.2
    data = encode_image(img, fmt, metadata={"Software": "Brass 0.1.0"})
    assert isinstance(data, bytes) and data
    from_bytes, md = read_image(data)
    assert md["Software"] == "Brass 0.1.0"
    assert from_bytes.shape == img.shape
    # The same as writing a file and reading it back.
    path = tmp_path / f"out{FORMATS[fmt].extension}"
    write_image(path, img, metadata={"Software": "Brass 0.1.0"})
    from_file, _ = read_image(path)
    assert np.array_equal(from_bytes, from_file)
    if FORMATS[fmt].is_float:
        assert np.array_equal(from_bytes, img.astype(np.float32))
    elif fmt == "png":
        assert np.array_equal(np.rint(from_bytes * 255).astype(np.uint8), quantize(img))
    assert read_image(data, format=fmt)[0].shape == img.shape


def test_encode_image_truncate_differs_from_round():
    img = np.full((2, 2, 3), 254.6 / 255)
    assert read_image(encode_image(img, "png"))[0][0, 0, 0] == np.float32(1.0)
    got = read_image(encode_image(img, "png", quantization="truncate"))[0][0, 0, 0]
    assert np.rint(got * 255) == 254


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_atomic_write_leaves_no_temp_file(fmt, tmp_path):
    path = tmp_path / f"out{FORMATS[fmt].extension}"
    write_image(path, _float_image())
    write_image(path, _float_image() * 0.5)  # overwrite in place
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_failed_write_leaves_destination_untouched(tmp_path, monkeypatch):
    import kernels.image as image_mod

    path = tmp_path / "out.exr"
    write_image(path, _float_image())
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError("simulated crash")

    monkeypatch.setattr(image_mod.os, "replace", boom)
    with pytest.raises(OSError, match="simulated crash"):
        write_image(path, np.zeros((3, 3, 3), dtype=np.float32))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["out.exr"]


def test_write_into_missing_directory_raises_clearly(tmp_path):
    with pytest.raises(ValueError, match=r"exr: cannot open"):
        write_image(tmp_path / "missing" / "out.exr", _float_image())


@pytest.mark.parametrize("fmt", ["bmp", "gif", "", "half"])
def test_bad_format_raises(fmt, tmp_path):
    with pytest.raises(ValueError, match="png, jpg, exr, tiff"):
        write_image(tmp_path / "a.png", _float_image(), format=fmt)
    with pytest.raises(ValueError, match="png, jpg, exr, tiff"):
        encode_image(_float_image(), fmt)
    assert list(tmp_path.iterdir()) == []


def test_bad_extension_and_args_raise(tmp_path):
    with pytest.raises(ValueError, match=r"\.bmp"):
        write_image(tmp_path / "a.bmp", _float_image())
    with pytest.raises(ValueError, match="quantization"):
        write_image(tmp_path / "a.png", _float_image(), quantization="nearest")
    with pytest.raises(ValueError, match="shape"):
        write_image(tmp_path / "a.png", np.zeros((4, 4)))
    with pytest.raises(ValueError, match="format"):
        read_image(b"not an image")
    assert list(tmp_path.iterdir()) == []


def test_format_aliases_accepted(tmp_path):
    write_image(tmp_path / "a.out", _float_image(), format="JPEG")
    write_image(tmp_path / "b.out", _float_image(), format="tif")
    assert read_image(tmp_path / "a.out", format="jpg")[0].shape == (12, 17, 3)
    assert os.path.getsize(tmp_path / "b.out") > 0
