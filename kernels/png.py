"""8-bit RGB (or RGBA) PNG files from the standard library's zlib: no image library
imported.

:mod:`kernels.image` writes PNG through here (``brass render`` to PNG then loads no
OpenImageIO, whose import and encoder took longer than this whole module's work;
``docs/benchmarks.md``, "``brass render`` whole process"). The file has the chunks
OpenImageIO's PNG writer gave: ``IHDR``, ``sRGB``/``gAMA``/``cHRM`` (so viewers and
OpenImageIO read it as sRGB, as before), one text chunk per metadata entry, ``IDAT``
and ``IEND``. Every row uses filter 0 (none): on renders it compressed within 3 % of
libpng's adaptive filters at zlib level 6, in a third of the time.

Metadata values are strings (PNG text has no types). A value that Latin-1 cannot
hold goes into an ``iTXt`` chunk (UTF-8); a key must be 1 to 79 printable Latin-1
characters without leading, trailing or double spaces (the PNG keyword rule), and a
value may not hold a NUL character.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

__all__ = ["ZLIB_LEVEL", "encode_png"]

ZLIB_LEVEL = 3
"""Measured by ``python -m benchmarks.latency --only codecs`` (docs/benchmarks.md,
"Latency"): 2.5–6× faster than level 6 on renders, for files at most twice the size."""

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# What libpng's png_set_sRGB_gAMA_and_cHRM writes (OpenImageIO's PNG writer calls it):
# rendering intent 3, gamma 1/2.2 and the sRGB primaries and white point, in 1e-5 units.
_SRGB = b"\x03"
_GAMA = struct.pack(">I", 45455)
_CHRM = struct.pack(">8I", 31270, 32900, 64000, 33000, 30000, 60000, 15000, 6000)


def _chunk(kind: bytes, body: bytes) -> bytes:
    return (
        struct.pack(">I", len(body))
        + kind
        + body
        + struct.pack(">I", zlib.crc32(body, zlib.crc32(kind)))
    )


def _keyword(key: str) -> bytes:
    try:
        raw = key.encode("latin-1")
    except UnicodeEncodeError:
        raw = b""
    printable = all(32 <= b <= 126 or b >= 161 for b in raw)
    if not (1 <= len(raw) <= 79 and printable) or key != key.strip() or "  " in key:
        raise ValueError(
            f"png: metadata key {key!r} is not a PNG keyword: use 1 to 79 printable "
            "Latin-1 characters without leading, trailing or double spaces"
        )
    return raw


def _text_chunk(key: str, value: str) -> bytes:
    if "\0" in value:
        raise ValueError(f"png: metadata value of {key!r} holds a NUL character (remove it)")
    keyword = _keyword(key)
    try:
        return _chunk(b"tEXt", keyword + b"\0" + value.encode("latin-1"))
    except UnicodeEncodeError:
        # iTXt: keyword, no compression (flag 0, method 0), no language, no
        # translated keyword, then the UTF-8 text.
        return _chunk(b"iTXt", keyword + b"\0\0\0\0\0" + value.encode("utf-8"))


def encode_png(pixels: np.ndarray, metadata: dict[str, str] | None = None) -> bytes:
    """The bytes of a PNG file of ``pixels`` (uint8, shape (H, W, 3) for RGB or
    (H, W, 4) for RGBA with straight alpha, H and W ≥ 1) with one text chunk per
    ``metadata`` entry."""
    if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] not in (3, 4):
        raise ValueError(
            f"png: pixels must be uint8 (H, W, 3) or (H, W, 4), got {pixels.dtype} {pixels.shape}"
        )
    height, width, channels = pixels.shape
    rows = np.empty((height, 1 + channels * width), dtype=np.uint8)
    rows[:, 0] = 0  # filter type 0 (none) on every row
    rows[:, 1:] = pixels.reshape(height, channels * width)
    colour = 2 if channels == 3 else 6  # 8-bit RGB, or RGBA
    header = struct.pack(">IIBBBBB", width, height, 8, colour, 0, 0, 0)
    parts = [
        _SIGNATURE,
        _chunk(b"IHDR", header),
        _chunk(b"sRGB", _SRGB),
        _chunk(b"gAMA", _GAMA),
        _chunk(b"cHRM", _CHRM),
        *(_text_chunk(k, v) for k, v in (metadata or {}).items()),
        _chunk(b"IDAT", zlib.compress(rows, ZLIB_LEVEL)),
        _chunk(b"IEND", b""),
    ]
    return b"".join(parts)
