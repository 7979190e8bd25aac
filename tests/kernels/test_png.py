"""kernels.png: the zlib PNG writer, read back by OpenImageIO (an independent decoder)."""

from __future__ import annotations

import numpy as np
import pytest

from kernels.image import read_image
from kernels.png import encode_png


def _pixels(h=7, w=5):
    return np.random.default_rng(7).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


@pytest.mark.parametrize("shape", [(1, 1), (7, 5), (3, 300)])
def test_pixels_read_back_exactly(shape):
    pixels = _pixels(*shape)
    back, meta = read_image(encode_png(pixels))
    assert np.array_equal(np.rint(back * 255).astype(np.uint8), pixels)
    assert meta["oiio:ColorSpace"].startswith("srgb")  # the sRGB chunks, as OIIO wrote them


def test_text_and_international_text_round_trip():
    meta = {"Software": "Brass 0.1.0", "brass:device": "Gerät ✓", "brass:spp": "4"}
    _, back = read_image(encode_png(_pixels(), meta))
    for key, value in meta.items():
        assert back[key] == value


@pytest.mark.parametrize(
    "key", ["", " lead", "trail ", "two  spaces", "k" * 80, "✓", "a\0b", "a\nb"]
)
def test_a_key_png_cannot_hold_is_refused_naming_it(key):
    with pytest.raises(ValueError, match="PNG keyword"):
        encode_png(_pixels(), {key: "v"})


def test_a_nul_in_a_value_is_refused():
    with pytest.raises(ValueError, match="NUL"):
        encode_png(_pixels(), {"k": "a\0b"})


def test_rgba_pixels_read_back_exactly_with_their_alpha(tmp_path):
    import OpenImageIO as oiio

    rgba = np.random.default_rng(8).integers(0, 256, size=(6, 9, 4), dtype=np.uint8)
    path = tmp_path / "a.png"
    path.write_bytes(encode_png(rgba))
    inp = oiio.ImageInput.open(str(path))
    try:
        assert inp.spec().nchannels == 4
        back = inp.read_image(0, 0, 0, 4, "uint8")
    finally:
        inp.close()
    # OpenImageIO premultiplies PNG's straight alpha on read: colours compare exactly
    # where the pixel is opaque, the alpha everywhere
    assert np.array_equal(back[..., 3], rgba[..., 3])
    opaque = rgba[..., 3] == 255
    assert np.array_equal(back[opaque], rgba[opaque])


def test_only_uint8_rgb_or_rgba_is_accepted():
    with pytest.raises(ValueError, match="uint8"):
        encode_png(np.zeros((2, 2, 3), np.float32))
    with pytest.raises(ValueError, match="uint8"):
        encode_png(np.zeros((2, 2), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        encode_png(np.zeros((2, 2, 2), np.uint8))
