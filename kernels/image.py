"""Image output for Brass: clamp, quantise and write/read images with OpenImageIO.

All image writing in the project goes through this module (spec: scene.md, "Output").
PNG is written by :mod:`kernels.png` (zlib); OpenImageIO is imported only to write
the other formats and to read.

* Float formats (EXR, TIFF) store the unclamped linear values as float32 (pixel type
  FLOAT, not half), so float32 values round-trip exactly, including values > 1 and < 0.
* 8-bit formats (PNG, JPEG) store ``round(255 * clamp(v, 0, 1))`` per channel, no gamma
  (``quantization="round"``, the spec). ``quantization="truncate"`` reproduces the seed
  renderer: ``min(255, 255 * v)`` truncated to an integer (negative -> 0). Exact halves
  round up. NaN -> 0 in both modes. Arithmetic is done in float64.
* JPEG is written at quality 95 with 4:4:4 chroma (no subsampling).

Metadata
--------
The caller passes a flat dict ``str -> str | int | float``; each entry is written as an
image attribute (``ImageSpec.attribute``). What survives a write/read round trip
(checked against OpenImageIO 3.2):

* EXR: every entry, with its type (str, int, float).
* PNG: every entry, as a text chunk, so values read back as **strings** (int/float values
  are written as ``str(value)``; PNG has no typed metadata).
* TIFF and JPEG: the standard tags OIIO maps (``Software``, ``ImageDescription``,
  ``Artist``, ``Copyright``, ``DateTime``, and the ``Exif:``/``IPTC:``/``XMP:`` names) as
  themselves; every other entry (such as ``brass:kernel``) would be dropped by OIIO, so
  those travel as one JSON object ``{"brass_metadata": {...}}`` in ``ImageDescription``
  (the caller's own description inside it), which ``read_image`` unpacks again: they
  read back with their types, and ``ImageDescription`` as the caller gave it, or absent.

``read_image`` returns every attribute OIIO reports for the file, so the dict also holds
format-specific entries (``oiio:ColorSpace``, ``compression``, ...), and OIIO adds a
``DateTime`` (the write time) to EXR and TIFF files unless the caller gives one.

Writing is atomic (:func:`kernels.files.atomic_write`): the image goes to a temporary
file in the destination directory, which is fsynced and then renamed onto the
destination; on failure the temporary file is removed and the destination is left
untouched.

Errors: a bad format, image, quantisation mode or metadata value raises ``ValueError``;
a failure inside OpenImageIO raises ``ValueError`` naming the format and quoting OIIO's
error text.
"""

from __future__ import annotations

import json
import os
import tempfile

import numpy as np

from kernels.files import atomic_write
from kernels.formats import (
    FORMATS,
    QUANTIZATION_MODES,
    ImageFormat,
    check_quantization,
    format_from_path,
    normalize_format,
)

__all__ = [
    "FORMATS",
    "QUANTIZATION_MODES",
    "ImageFormat",
    "check_quantization",
    "encode_image",
    "format_from_path",
    "normalize_format",
    "quantize",
    "read_image",
    "write_image",
]

JPEG_QUALITY = 95
# Chosen by `python -m benchmarks.latency --only codecs` (the table is in
# docs/benchmarks.md, "Latency"): EXR's RLE encodes about as fast as no compression
# and still shrinks flat backgrounds, where zip and piz cost several times more on a
# busy image; the lossy DWA codecs are out (the master keeps float32 exactly).
EXR_COMPRESSION = "rle"
# No chroma subsampling: renders have sharp coloured edges (4:2:0 smears them).
JPEG_SUBSAMPLING = "4:4:4"

# OpenImageIO's plugin names for our formats.
_OIIO_FORMAT = {"png": "png", "jpg": "jpeg", "exr": "openexr", "tiff": "tiff"}


def _check_image(image) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must have shape (H, W, 3), got {image.shape}")
    if image.shape[0] == 0 or image.shape[1] == 0:
        raise ValueError(f"image must not be empty, got shape {image.shape}")
    if not np.issubdtype(image.dtype, np.floating):
        raise ValueError(f"image must be a float array, got dtype {image.dtype}")
    return image


_QUANTIZE_BAND = 1 << 16  # values per band of quantize (512 KiB of float64)


def quantize(image: np.ndarray, mode: str = "round") -> np.ndarray:
    """Float (H, W, 3) linear values -> uint8 display values.

    ``"round"`` (spec): ``round(255 * clamp(v, 0, 1))``, halves rounding up.
    ``"truncate"`` (the seed): ``min(255, 255 * v)`` truncated; negative -> 0.
    NaN -> 0 in both modes.
    """
    image = _check_image(image)
    check_quantization(mode)
    # Both modes are floor(clamp(255 v, 0, 255) [+ 0.5]), which is 255 clamp(v, 0, 1)
    # since rounding is monotonic and 255 * 1 is exact; fmax turns NaN into 0.
    # Arithmetic in float64: 255 * a float32 is exact there, so the rounding is the
    # real round(255 v). Bands of rows keep the float64 temporaries in cache; the
    # cast to uint8 truncates, which is the floor of these non-negative values.
    height, width, _ = image.shape
    out = np.empty(image.shape, dtype=np.uint8)
    band = max(1, _QUANTIZE_BAND // (3 * width))
    buf = np.empty((min(band, height), width, 3), dtype=np.float64)
    for top in range(0, height, band):
        v = buf[: min(band, height - top)]
        np.multiply(image[top : top + band], 255.0, out=v, dtype=np.float64)
        np.fmax(v, 0.0, out=v)
        np.fmin(v, 255.0, out=v)
        if mode == "round":
            v += 0.5
        out[top : top + band] = v
    return out


def _check_metadata(metadata: dict | None) -> dict:
    if metadata is None:
        return {}
    if not isinstance(metadata, dict):
        raise ValueError(f"metadata must be a dict, got {type(metadata).__name__}")
    out = {}
    for key, value in metadata.items():
        if not isinstance(key, str) or not key:
            raise ValueError(f"metadata keys must be non-empty strings, got {key!r}")
        if isinstance(value, bool):
            value = int(value)
        elif isinstance(value, np.generic):
            value = value.item()
        if not isinstance(value, str | int | float):
            raise ValueError(
                f"metadata value for {key!r} must be str, int or float, got {type(value).__name__}"
            )
        out[key] = value
    return out


# Names TIFF and JPEG keep as tags of their own (OIIO maps them); others ride in _CARRIER
_STANDARD_TAGS = {"Software", "ImageDescription", "Artist", "Copyright", "DateTime"}
_STANDARD_PREFIXES = ("Exif:", "IPTC:", "XMP:", "GPS:", "tiff:", "jpeg:", "oiio:")
_CARRIER = "ImageDescription"
_CARRIER_KEY = "brass_metadata"


def _is_standard(key: str) -> bool:
    return key in _STANDARD_TAGS or key.startswith(_STANDARD_PREFIXES)


def _pack_custom(metadata: dict) -> dict:
    """TIFF/JPEG: the entries OIIO would drop, as one JSON object in ImageDescription."""
    custom = {k: v for k, v in metadata.items() if not _is_standard(k)}
    if not custom:
        return metadata
    packed = {k: v for k, v in metadata.items() if _is_standard(k)}
    if _CARRIER in metadata:
        custom[_CARRIER] = metadata[_CARRIER]
    packed[_CARRIER] = json.dumps({_CARRIER_KEY: custom}, sort_keys=True)
    return packed


def _unpack_custom(metadata: dict) -> dict:
    """The inverse of :func:`_pack_custom` on what a file gave back."""
    text = metadata.get(_CARRIER)
    if not isinstance(text, str) or not text.startswith("{"):
        return metadata
    try:
        wrapper = json.loads(text)
    except ValueError:
        return metadata  # an ordinary description that starts with a brace
    if not (isinstance(wrapper, dict) and isinstance(wrapper.get(_CARRIER_KEY), dict)):
        return metadata
    out = {k: v for k, v in metadata.items() if k != _CARRIER}
    out.update(wrapper[_CARRIER_KEY])
    return out


def _write_file(path: str, image: np.ndarray, fmt: str, metadata: dict, quantization: str) -> None:
    """Write ``image`` to ``path`` (not atomic; callers use a temporary path)."""
    if fmt == "png":  # the standard library's zlib, no OpenImageIO (kernels/png.py)
        from kernels.png import encode_png

        text = {k: v if isinstance(v, str) else str(v) for k, v in metadata.items()}
        with open(path, "xb") as f:
            f.write(encode_png(quantize(image, quantization), text))
        return
    import OpenImageIO as oiio  # imported only for the formats that need it

    info = FORMATS[fmt]
    height, width, _ = image.shape
    if info.is_float:
        pixels = np.ascontiguousarray(image, dtype=np.float32)
        spec = oiio.ImageSpec(width, height, 3, "float")
    else:
        pixels = np.ascontiguousarray(quantize(image, quantization))
        spec = oiio.ImageSpec(width, height, 3, "uint8")
    if fmt in ("tiff", "jpg"):
        metadata = _pack_custom(metadata)
    for key, value in metadata.items():
        spec.attribute(key, value)
    if fmt == "exr":
        spec.attribute("compression", EXR_COMPRESSION)
    elif fmt == "jpg":
        spec.attribute("Compression", f"jpeg:{JPEG_QUALITY}")
        spec.attribute("jpeg:subsampling", JPEG_SUBSAMPLING)

    out = oiio.ImageOutput.create(_OIIO_FORMAT[fmt])
    if out is None:
        raise ValueError(f"{fmt}: OpenImageIO has no writer: {oiio.geterror()}")
    try:
        if not out.open(path, spec):
            raise ValueError(f"{fmt}: cannot open {path!r} for writing: {out.geterror()}")
        if not out.write_image(pixels):
            raise ValueError(f"{fmt}: cannot write {path!r}: {out.geterror()}")
    finally:
        closed = out.close()
    if not closed:
        raise ValueError(f"{fmt}: cannot finish writing {path!r}: {out.geterror()}")


def write_image(
    path: str | os.PathLike,
    image: np.ndarray,
    *,
    format: str | None = None,
    metadata: dict | None = None,
    quantization: str = "round",
    durable: bool = True,
    once: bool = False,
) -> None:
    """Write ``image`` (float (H, W, 3), linear) to ``path`` atomically.

    ``format`` defaults to the one ``path``'s extension names. ``quantization``
    ("round" or "truncate") applies to 8-bit formats only. See the module docstring
    for which metadata each format keeps. ``durable`` and ``once`` are
    :func:`kernels.files.atomic_write`'s (a caller that fsyncs several files itself
    passes ``durable=False``).
    """
    path = os.fspath(path)
    fmt = normalize_format(format) if format is not None else format_from_path(path)
    image = _check_image(image)
    metadata = _check_metadata(metadata)
    check_quantization(quantization)

    # The temporary name ends in the format's extension, so that nothing
    # mistakes it for a finished image of another type
    atomic_write(
        path,
        lambda tmp: _write_file(tmp, image, fmt, metadata, quantization),
        suffix=FORMATS[fmt].extension,
        durable=durable,
        once=once,
    )


def encode_image(
    image: np.ndarray,
    format: str,
    *,
    metadata: dict | None = None,
    quantization: str = "round",
) -> bytes:
    """The bytes of ``image`` encoded as a ``format`` file (same rules as write_image)."""
    fmt = normalize_format(format)
    image = _check_image(image)
    metadata = _check_metadata(metadata)
    check_quantization(quantization)
    # The Python binding has no in-memory IOProxy: go through a private temp dir.
    with tempfile.TemporaryDirectory(prefix="brass-encode-") as tmpdir:
        path = os.path.join(tmpdir, "image" + FORMATS[fmt].extension)
        _write_file(path, image, fmt, metadata, quantization)
        with open(path, "rb") as f:
            return f.read()


def _sniff_format(data: bytes) -> str:
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if data.startswith(b"\xff\xd8\xff"):
        return "jpg"
    if data.startswith(b"\x76\x2f\x31\x01"):
        return "exr"
    if data[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "tiff"
    raise ValueError(
        f"cannot tell the image format of the given bytes; supported: {', '.join(FORMATS)}"
    )


def _read_file(path: str, fmt: str) -> tuple[np.ndarray, dict]:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise ValueError(f"{fmt}: cannot open {path!r}: {oiio.geterror()}")
    try:
        if inp.format_name() != _OIIO_FORMAT[fmt]:
            raise ValueError(f"{fmt}: {path!r} is a {inp.format_name()} file, not {fmt}")
        spec = inp.spec()
        nchannels = spec.nchannels
        if nchannels != 1 and nchannels < 3:
            raise ValueError(f"{fmt}: {path!r} has {nchannels} channels; expected 1 or >= 3")
        pixels = inp.read_image(0, 0, 0, min(nchannels, 3), "float")
        if pixels is None:
            raise ValueError(f"{fmt}: cannot read {path!r}: {inp.geterror()}")
        metadata = {attr.name: attr.value for attr in spec.extra_attribs}
        if fmt in ("tiff", "jpg"):
            metadata = _unpack_custom(metadata)
    finally:
        inp.close()
    pixels = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, -1)
    if pixels.shape[2] == 1:
        pixels = np.repeat(pixels, 3, axis=2)
    return np.ascontiguousarray(pixels), metadata


def read_image(
    path_or_bytes: str | os.PathLike | bytes, format: str | None = None
) -> tuple[np.ndarray, dict]:
    """Read an image: float32 (H, W, 3) pixels (8-bit formats scaled to [0, 1]) and
    its metadata dict (every attribute OIIO reports; see the module docstring).

    ``path_or_bytes`` is a path or the file's bytes; ``format`` defaults to the path's
    extension or, for bytes, the file signature.
    """
    if isinstance(path_or_bytes, bytes | bytearray | memoryview):
        data = bytes(path_or_bytes)
        fmt = normalize_format(format) if format is not None else _sniff_format(data)
        with tempfile.TemporaryDirectory(prefix="brass-decode-") as tmpdir:
            path = os.path.join(tmpdir, "image" + FORMATS[fmt].extension)
            with open(path, "wb") as f:
                f.write(data)
            return _read_file(path, fmt)
    path = os.fspath(path_or_bytes)
    fmt = normalize_format(format) if format is not None else format_from_path(path)
    if not os.path.exists(path):
        raise FileNotFoundError(path)
    return _read_file(path, fmt)
