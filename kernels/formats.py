"""The image formats Brass writes, by name, alias and extension: no codec imported.

The API process checks and names formats through this module alone, so it loads
OpenImageIO (:mod:`kernels.image`) only when it encodes or converts an image.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "FORMATS",
    "FORMAT_NAMES",
    "QUANTIZATION_MODES",
    "ImageFormat",
    "check_quantization",
    "format_from_path",
    "normalize_format",
]

QUANTIZATION_MODES = ("round", "truncate")


@dataclass(frozen=True)
class ImageFormat:
    name: str
    extension: str
    content_type: str
    is_float: bool


FORMATS: dict[str, ImageFormat] = {
    "png": ImageFormat("png", ".png", "image/png", False),
    "jpg": ImageFormat("jpg", ".jpg", "image/jpeg", False),
    "exr": ImageFormat("exr", ".exr", "image/x-exr", True),
    "tiff": ImageFormat("tiff", ".tiff", "image/tiff", True),
}


_EXTENSIONS = {
    ".png": "png",
    ".jpg": "jpg",
    ".jpeg": "jpg",
    ".exr": "exr",
    ".tif": "tiff",
    ".tiff": "tiff",
}

_ALIASES = {"jpeg": "jpg", "tif": "tiff", "openexr": "exr"}

FORMAT_NAMES = (*FORMATS, *_ALIASES)
"""Every name :func:`normalize_format` accepts, in lower case and without leading dots."""

_SUPPORTED_TEXT = ", ".join(_EXTENSIONS)


def normalize_format(format: str) -> str:
    """The format key ("png", "jpg", "exr", "tiff") for a name or alias ("tif", "jpeg", ".png")."""
    if not isinstance(format, str):
        raise ValueError(f"image format must be a string, got {format!r}")
    key = format.lower().lstrip(".")
    key = _ALIASES.get(key, key)
    if key not in FORMATS:
        raise ValueError(f"unsupported image format {format!r}; supported: {', '.join(FORMATS)}")
    return key


def check_quantization(mode: str) -> str:
    """``mode`` if it is one of QUANTIZATION_MODES, else a ValueError naming them."""
    if mode not in QUANTIZATION_MODES:
        raise ValueError(
            f"unknown quantization mode {mode!r}; expected one of {QUANTIZATION_MODES}"
        )
    return mode


def format_from_path(path: str | os.PathLike) -> str:
    """The format key ("png", "jpg", "exr", "tiff") for ``path``'s extension."""
    ext = Path(path).suffix.lower()
    try:
        return _EXTENSIONS[ext]
    except KeyError:
        raise ValueError(
            f"cannot tell the image format of {os.fspath(path)!r} from its extension "
            f"{ext!r}; supported extensions: {_SUPPORTED_TEXT}"
        ) from None
