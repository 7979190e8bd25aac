"""Finished images, under names this module makes: on disk, or in the database.

Two stores behind one interface (``put``, ``get_bytes``, ``exists``, ``delete``,
``keys``, ``created``, ``prune_cache``); :func:`open_image_store` picks one by the
job store's database: files for SQLite (one machine), the database for PostgreSQL,
so that every API host serves every image and no directory is shared between hosts.

Files (:class:`ImageStore`)
---------------------------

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

The database (:class:`DatabaseImageStore`)
------------------------------------------
The float master, EXR-encoded once, is a row of the ``images`` table (``bytea`` on
PostgreSQL), inserted only while the attempt still holds its job (the job row is
share-locked meanwhile, so a reap cannot take the job up mid-insert; a stale attempt
gets :class:`NotOwned`). Conversions (and the master itself, once read) are cached
per host under ``<data_dir>/image-cache/images/`` in the same layout as the file store;
:meth:`DatabaseImageStore.prune_cache` drops cached images the database no longer has.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError

from kernels.image import FORMATS, encode_image, read_image, write_image

if TYPE_CHECKING:
    from jobs.store import JobStore

__all__ = [
    "DatabaseImageStore",
    "ImageStore",
    "NotOwned",
    "image_key",
    "open_image_store",
    "parse_image_key",
]


class NotOwned(Exception):
    """The attempt no longer holds its job (cancelled or taken up again): its image
    was not stored."""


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

    def created(self, image_key: str) -> float | None:
        """When the image was stored (POSIX seconds); None if it is not there."""
        try:
            return self._dir(image_key).stat().st_mtime
        except FileNotFoundError:
            return None

    def prune_cache(self) -> int:
        """Nothing to do: the files are the images themselves."""
        return 0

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
            # The cache cannot be written (a read-only or full disk): serve the
            # conversion uncached (one that fails by itself raises here).
            return encode_image(pixels, format, metadata=metadata)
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


def _check_format(format: str) -> None:
    if format not in FORMATS:
        raise ValueError(f"unsupported image format {format!r}; supported: {', '.join(FORMATS)}")


class DatabaseImageStore:
    """Images in the job store's database (the ``images`` table); conversions cached
    under ``<data_dir>/image-cache`` on this host. The same interface as
    :class:`ImageStore`; ``put`` raises :class:`NotOwned` for a stale attempt."""

    def __init__(self, store: JobStore, data_dir: str | os.PathLike):
        from jobs.schema import images, jobs

        self.store = store
        self._images = images
        self._jobs = jobs
        # A file store used as this host's cache: the same names and layout.
        self.cache = ImageStore(Path(data_dir) / "image-cache")

    def put(self, job_id: str, attempt: int, image: np.ndarray, metadata: dict) -> str:
        """Store the float master of ``job_id``'s ``attempt`` once, as EXR, if that
        attempt still holds the job; its key. FileExistsError if stored already."""
        key = image_key(job_id, attempt)
        data = encode_image(image, "exr", metadata=metadata)
        t, jobs = self._images, self._jobs
        store = self.store

        def insert(retrying: bool) -> None:
            with store.backend.write(store.engine) as conn:
                owned = conn.execute(
                    store.backend.share_rows(
                        sa.select(jobs.c.id).where(
                            jobs.c.id == job_id,
                            jobs.c.attempts == attempt,
                            jobs.c.status == "running",
                        )
                    )
                ).first()
                if owned is None:
                    raise NotOwned(f"job {job_id} is no longer held by attempt {attempt}")
                if (
                    retrying
                    and conn.execute(sa.select(t.c.image_key).where(t.c.image_key == key)).first()
                ):
                    return  # the first try's commit went through
                conn.execute(
                    t.insert().values(
                        image_key=key,
                        job_id=job_id,
                        attempt=attempt,
                        format="exr",
                        bytes=data,
                        created_at=store.now(),
                    )
                )

        try:
            store._retrying(insert)
        except IntegrityError:
            raise FileExistsError(key) from None
        return key

    def _master(self, key: str) -> bytes:
        t = self._images
        stmt = sa.select(t.c.bytes).where(t.c.image_key == key)
        rows = self.store._retrying(lambda _: self.store._all(stmt))
        if not rows:
            raise FileNotFoundError(key)
        return bytes(rows[0][0])

    def exists(self, image_key: str) -> bool:
        parse_image_key(image_key)
        return self.created(image_key) is not None

    def created(self, image_key: str) -> float | None:
        t = self._images
        stmt = sa.select(t.c.created_at).where(t.c.image_key == image_key)
        rows = self.store._retrying(lambda _: self.store._all(stmt))
        return rows[0][0].timestamp() if rows else None

    def get_bytes(self, image_key: str, format: str) -> bytes:
        """The image as a ``format`` file: from this host's cache, else converted from
        the master read from the database (then cached). FileNotFoundError once deleted."""
        _check_format(format)
        directory = self.cache._dir(image_key)  # checks the key
        name = MASTER if format == "exr" else f"image{FORMATS[format].extension}"
        with contextlib.suppress(FileNotFoundError):
            return (directory / name).read_bytes()
        master = self._master(image_key)
        if format == "exr":
            data = master
        else:
            pixels, found = read_image(master, "exr")
            metadata = {k: v for k, v in found.items() if k.startswith("brass:") or k in _CARRIED}
            data = encode_image(pixels, format, metadata=metadata)
        tmp = directory / f".{name}.{uuid.uuid4().hex}"
        try:
            directory.mkdir(parents=True, exist_ok=True)
            tmp.write_bytes(data)
            os.link(tmp, directory / name)
        except OSError:
            pass  # cached first by a concurrent request, or a read-only or full disk
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        return data

    def delete(self, image_key: str) -> None:
        """Remove the image from the database and this host's cache (no error if gone)."""
        parse_image_key(image_key)
        t = self._images
        store = self.store

        def delete(_):
            with store.backend.write(store.engine) as conn:
                conn.execute(t.delete().where(t.c.image_key == image_key))

        store._retrying(delete)
        self.cache.delete(image_key)

    def keys(self) -> Iterator[str]:
        """Every image key in the database."""
        stmt = sa.select(self._images.c.image_key).order_by(self._images.c.image_key)
        for (key,) in self.store._retrying(lambda _: self.store._all(stmt)):
            yield key

    def orphans(self, created_before: float) -> list[str]:
        """Keys of images stored before ``created_before`` (POSIX seconds) that no job
        points at, or whose job's image has expired (one query, for the sweep)."""
        from datetime import UTC, datetime

        t, jobs = self._images, self._jobs
        cutoff = datetime.fromtimestamp(created_before, UTC)
        stmt = (
            sa.select(t.c.image_key)
            .select_from(t.outerjoin(jobs, jobs.c.id == t.c.job_id))
            .where(
                t.c.created_at < cutoff,
                sa.or_(
                    jobs.c.image_key.is_(None),
                    jobs.c.image_key != t.c.image_key,
                    jobs.c.expired == sa.true(),
                ),
            )
        )
        return [key for (key,) in self.store._retrying(lambda _: self.store._all(stmt))]

    def prune_cache(self) -> int:
        """Drop this host's cached copies of images the database no longer has (expired
        or deleted on another host); how many."""
        cached = list(self.cache.keys())
        pruned = 0
        t = self._images
        for i in range(0, len(cached), 500):
            batch = cached[i : i + 500]
            stmt = sa.select(t.c.image_key).where(t.c.image_key.in_(batch))
            live = {k for (k,) in self.store._retrying(lambda _, s=stmt: self.store._all(s))}
            for key in batch:
                if key not in live:
                    self.cache.delete(key)
                    pruned += 1
        return pruned


def open_image_store(store: JobStore, data_dir: str | os.PathLike):
    """The image store that goes with ``store``: files under ``data_dir`` for SQLite,
    the database (with a cache under ``data_dir``) for PostgreSQL."""
    if store.backend.name == "postgresql":
        return DatabaseImageStore(store, data_dir)
    return ImageStore(data_dir)
