"""Finished images on disk, under names this module makes.

Layout (``<data_dir>/images/``)::

    images/<id[:2]>/<id>-<attempt>/master.exr    the render, float32 linear, written once
    images/<id[:2]>/<id>-<attempt>/image.png     conversions, made on first request, cached

The image key is ``<job id>-<attempt>``: the job id is a uuid4 hex string and the
attempt a positive integer, both checked against a pattern before any path is
built, so no user text ever reaches the file system. Each attempt has its own
directory, so a worker that lost its lease can never overwrite (or delete) the image
of the attempt that replaced it.

Files are written by OpenImageIO (:mod:`kernels.image`) to a temporary name and then
hard-linked into place, which fails if the name exists: the master is written once
and never replaced; the directory is fsynced so a finished image survives a crash.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from kernels.image import FORMATS, read_image, write_image

__all__ = ["ImageStore", "image_key", "parse_image_key"]

_JOB_ID = re.compile(r"[0-9a-f]{32}")
_KEY = re.compile(r"([0-9a-f]{32})-([1-9][0-9]{0,9})")
MASTER = "master.exr"
# Metadata carried from the master into conversions (PNG keeps all as text; TIFF
# and JPEG keep only the standard tags, see kernels.image).
_CARRIED = ("Software", "ImageDescription")


def image_key(job_id: str, attempt: int) -> str:
    if not isinstance(job_id, str) or not _JOB_ID.fullmatch(job_id):
        raise ValueError(f"not a job id: {job_id!r}")
    if isinstance(attempt, bool) or not isinstance(attempt, int) or attempt < 1:
        raise ValueError(f"not an attempt number: {attempt!r}")
    return f"{job_id}-{attempt}"


def parse_image_key(key: str) -> tuple[str, int]:
    """``(job_id, attempt)``; ValueError for anything this module did not make."""
    m = _KEY.fullmatch(key) if isinstance(key, str) else None
    if m is None:
        raise ValueError(f"not an image key: {key!r}")
    return m.group(1), int(m.group(2))


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class ImageStore:
    def __init__(self, data_dir: str | os.PathLike):
        self.root = Path(data_dir) / "images"
        self.root.mkdir(parents=True, exist_ok=True)

    def _dir(self, key: str) -> Path:
        job_id, _ = parse_image_key(key)
        return self.root / job_id[:2] / key

    def _write_once(self, path: Path, image: np.ndarray, fmt: str, metadata: dict) -> None:
        """Write ``path`` with OIIO; FileExistsError if it exists already."""
        tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex}{path.suffix}")
        try:
            write_image(tmp, image, format=fmt, metadata=metadata)
            os.link(tmp, path)
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        _fsync_dir(path.parent)

    def put(self, job_id: str, attempt: int, image: np.ndarray, metadata: dict) -> str:
        """Write the float master of ``job_id``'s ``attempt`` once, as EXR; its key."""
        key = image_key(job_id, attempt)
        directory = self._dir(key)
        directory.mkdir(parents=True, exist_ok=True)
        _fsync_dir(directory.parent)
        self._write_once(directory / MASTER, image, "exr", metadata)
        return key

    def path(self, image_key: str) -> Path:
        """The master's path (it may be gone)."""
        return self._dir(image_key) / MASTER

    def exists(self, image_key: str) -> bool:
        return self.path(image_key).is_file()

    def get_bytes(self, image_key: str, format: str) -> bytes:
        """The image as a ``format`` file (png, jpg, exr, tiff), converted from the
        master on first request and cached. FileNotFoundError once deleted."""
        if format not in FORMATS:
            raise ValueError(
                f"unsupported image format {format!r}; supported: {', '.join(FORMATS)}"
            )
        directory = self._dir(image_key)
        master = directory / MASTER
        if format == "exr":
            return master.read_bytes()
        cached = directory / f"image{FORMATS[format].extension}"
        with contextlib.suppress(FileNotFoundError):
            return cached.read_bytes()
        pixels, found = read_image(master)  # FileNotFoundError if deleted
        metadata = {k: v for k, v in found.items() if k.startswith("brass:") or k in _CARRIED}
        try:
            self._write_once(cached, pixels, format, metadata)
        except FileExistsError:
            pass  # a concurrent request converted it first: same bytes
        except (OSError, ValueError):
            if not master.exists():  # deleted while converting
                raise FileNotFoundError(master) from None
            raise
        return cached.read_bytes()

    def delete(self, image_key: str) -> None:
        """Remove the image and its conversions (no error if already gone)."""
        # The shard directory stays (at most 256 of them): removing it could race
        # with a put into the same shard.
        shutil.rmtree(self._dir(image_key), ignore_errors=True)

    def keys(self) -> Iterator[str]:
        """Every image key on disk (for sweeping orphans)."""
        for shard in self.root.iterdir():
            if not shard.is_dir():
                continue
            for entry in shard.iterdir():
                if _KEY.fullmatch(entry.name) and entry.name[:2] == shard.name:
                    yield entry.name
