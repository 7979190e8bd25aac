"""Finished images, under names this module makes: on disk, or in the database.

Two stores behind one :class:`ImageStore` protocol; :func:`open_image_store` picks
one by the job store's database: files for SQLite (one machine), the database for
PostgreSQL, so that every API host serves every image and no directory is shared
between hosts. Both go through the public database layer (:mod:`jobs.db`); this
module imports OpenImageIO only when it encodes or converts an image, so the API
process stays free of it until it converts one.

Files (:class:`FileImageStore`)
-------------------------------

Layout (``<data_dir>/images/``)::

    images/<id[:2]>/<id>-<attempt>/master.exr    the render, float32 linear, written once
    images/<id[:2]>/<id>-<attempt>/image.png     the job's format, written with the master;
                                                 other formats made on first request, cached

The image key is ``<job id>-<attempt>``: the job id is a uuid4 hex string and the
attempt a positive integer, both checked against a pattern before any path is
built, so no user text ever reaches the file system. Each attempt has its own
directory, so a worker that lost its lease can never overwrite (or delete) the image
of the attempt that replaced it.

Files are written with :func:`kernels.files.atomic_write` (``once=True``): under a
temporary name, then hard-linked into place, which fails if the name exists: the
master is written once and never replaced. :meth:`FileImageStore.put` writes the
master and the job's own format (``formats``, encoded from the float image in
memory while the master is written, the same bytes a conversion would make) and
fsyncs both files and their directories before it returns: the worker completes the
job only after that, so a succeeded job always has its image on disk. A crash before
then leaves an attempt directory no job points at, which the sweep removes as an
orphan. Conversions made on request are caches (not fsynced; an empty one, which a
crash can leave, is made again).

The database store, :class:`~jobs.db_images.DatabaseImageStore`, is in :mod:`jobs.db_images`.

Conversions
-----------
Converting decodes the whole float master (12 bytes a pixel) and encodes it again:
:data:`MAX_CONVERT_PIXELS` bounds what ``get_bytes`` converts on demand; a larger
image raises :class:`ImageTooLarge` (its EXR master is still served as it is).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import sqlalchemy as sa

from jobs.db import Database
from jobs.defaults import MAX_CONVERT_PIXELS
from jobs.schema import jobs as jobs_t
from jobs.schema import tasks as tasks_t
from kernels.files import atomic_write, fsync_dir, fsync_file
from kernels.formats import FORMATS, normalize_format

if TYPE_CHECKING:
    from jobs.db_images import DatabaseImageStore

__all__ = [
    "MAX_CONVERT_PIXELS",
    "DatabaseImageStore",
    "FileImageStore",
    "ImageStore",
    "ImageTooLarge",
    "NotOwned",
    "image_key",
    "open_image_store",
    "parse_image_key",
]


def __getattr__(name: str):
    # DatabaseImageStore lives in jobs.db_images, which imports this module: loaded on
    # first use, so ``from jobs.images import DatabaseImageStore`` keeps working.
    if name == "DatabaseImageStore":
        from jobs.db_images import DatabaseImageStore

        return DatabaseImageStore
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class NotOwned(Exception):
    """The attempt no longer holds its job (cancelled or taken up again): its image
    was not stored."""


class ImageTooLarge(Exception):
    """The image has more pixels than a conversion on demand may decode."""

    def __init__(self, width: int, height: int, max_pixels: int):
        super().__init__(
            f"the image is {width}x{height} = {width * height} pixels, more than the "
            f"{max_pixels} converted on demand: fetch it as exr (the stored master) and "
            f"convert it locally"
        )
        self.width, self.height, self.max_pixels = width, height, max_pixels


@runtime_checkable
class ImageStore(Protocol):
    """What workers, the API and the sweep need of an image store."""

    def put(
        self, job_id: str, attempt: int, image, metadata: dict, *, formats: tuple = ()
    ) -> str: ...
    def get_bytes(self, image_key: str, format: str, *, max_pixels: int = ...) -> bytes: ...
    def exists(self, image_key: str) -> bool: ...
    def created(self, image_key: str) -> float | None: ...
    def delete(self, image_key: str) -> None: ...
    def keys(self) -> Iterator[str]: ...
    def orphans(self, db: Database, created_before: float) -> list[str]: ...
    def prune_cache(self) -> int: ...


_JOB_ID = re.compile(r"[0-9a-f]{32}")
_KEY = re.compile(r"([0-9a-f]{32})-([1-9][0-9]{0,9})")
MASTER = "master.exr"
# Metadata carried from the master into conversions (PNG keeps all as text; TIFF
# and JPEG keep only the standard tags, see kernels.image). DateTime is the time the
# image was stored, the same in every format (else OpenImageIO writes each file's
# own write time, and a conversion would not be the file put wrote).
_CARRIED = ("DateTime", "Software", "ImageDescription")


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


def _task_keys(which) -> sa.Select:
    """The image keys of the frames and tiles (jobs.tasks) that ``which`` selects."""
    return sa.select(tasks_t.c.image_key).where(which, tasks_t.c.image_key.is_not(None))


def _database(store) -> Database:
    """The :class:`Database` of a JobStore (or a Database itself)."""
    return store if isinstance(store, Database) else store.db


def stamped(metadata: dict) -> dict:
    """``metadata`` with ``DateTime`` (now, UTC, as TIFF and EXIF write it) unless it
    has one: what every format of one stored image carries."""
    if "DateTime" in metadata:
        return metadata
    return {**metadata, "DateTime": datetime.now(UTC).strftime("%Y:%m:%d %H:%M:%S")}


def _carried(metadata: dict) -> dict:
    """What a conversion keeps of the master's metadata, in the master's (sorted) order,
    so an image encoded at ``put`` is the same file a conversion makes."""
    return {k: metadata[k] for k in sorted(metadata) if k.startswith("brass:") or k in _CARRIED}


def _extra_formats(formats) -> list[str]:
    """The formats besides the master to encode at ``put``: normalised, once each."""
    out: list[str] = []
    for f in formats:
        name = normalize_format(f)
        if name != "exr" and name not in out:
            out.append(name)
    return out


_encoder: ThreadPoolExecutor | None = None


def _in_background(fn, *args) -> Future:
    """Run ``fn`` on the encoder thread (OpenImageIO releases the GIL while it encodes)."""
    global _encoder
    if _encoder is None:
        _encoder = ThreadPoolExecutor(1, thread_name_prefix="brass-encode")
    return _encoder.submit(fn, *args)


def _write_attempt(directory: Path, image, metadata: dict, formats: list[str]) -> None:
    """The master and ``formats`` of one attempt into ``directory``, each created once
    (FileExistsError if the master exists), then fsynced with the directory."""
    from kernels.image import write_image

    def encode(fmt: str) -> Path:
        path = directory / f"image{FORMATS[fmt].extension}"
        write_image(path, image, format=fmt, metadata=_carried(metadata), durable=False, once=True)
        return path

    master = directory / MASTER
    pending = [_in_background(encode, fmt) for fmt in formats]
    try:
        write_image(master, image, format="exr", metadata=metadata, durable=False, once=True)
    except BaseException:
        for f in pending:  # wait for them; the master's error is the one to report
            f.exception()
        raise
    written = [f.result() for f in pending]
    for path in (master, *written):
        fsync_file(path)
    fsync_dir(directory)


def _convert(master: Path, format: str, max_pixels: int) -> bytes:
    """``master`` (EXR) encoded as ``format``, refusing more than ``max_pixels``
    before decoding any (the header says how many)."""
    import OpenImageIO as oiio

    from kernels.image import encode_image, read_image

    inp = oiio.ImageInput.open(str(master))
    if inp is None:
        message = oiio.geterror()  # always retrieve it: OIIO complains at exit otherwise
        if not master.exists():
            raise FileNotFoundError(master)
        raise ValueError(f"cannot read the image master {master}: {message}")
    width, height = inp.spec().width, inp.spec().height
    inp.close()
    if width * height > max_pixels:
        raise ImageTooLarge(width, height, max_pixels)
    pixels, found = read_image(master, "exr")
    return encode_image(pixels, format, metadata=_carried(found))


class FileImageStore:
    """Images as files under ``<data_dir>/images``."""

    def __init__(self, data_dir: str | os.PathLike):
        self.root = Path(data_dir) / "images"
        self.root.mkdir(parents=True, exist_ok=True)

    def _dir(self, key: str) -> Path:
        job_id, _ = parse_image_key(key)
        return self.root / job_id[:2] / key

    def put(self, job_id: str, attempt: int, image, metadata: dict, *, formats: tuple = ()) -> str:
        """Write the float master of ``job_id``'s ``attempt`` once, as EXR, and the image
        in each of ``formats`` (the job's format: its first fetch is then a file read);
        its key. Durable when this returns. FileExistsError if it exists already."""
        key = image_key(job_id, attempt)
        extra = _extra_formats(formats)
        directory = self._dir(key)
        directory.mkdir(parents=True, exist_ok=True)
        fsync_dir(directory.parent)
        _write_attempt(directory, image, stamped(metadata), extra)
        return key

    def cache_format(self, image_key: str, image, metadata: dict, format: str) -> None:
        """Cache ``image`` in ``format`` under ``image_key`` (a database store's cache,
        next to the master it caches): not fsynced; no error if cached already."""
        from kernels.image import write_image

        directory = self._dir(image_key)
        directory.mkdir(parents=True, exist_ok=True)
        path = directory / f"image{FORMATS[format].extension}"
        with contextlib.suppress(FileExistsError):
            write_image(path, image, format=format, metadata=_carried(metadata), durable=False,
                        once=True)  # fmt: skip

    def put_master(self, image_key: str, data: bytes) -> None:
        """Cache an EXR master's bytes under ``image_key`` (a database store's cache);
        no error if a concurrent request cached it first (the same bytes)."""
        directory = self._dir(image_key)
        directory.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(FileExistsError):
            atomic_write(directory / MASTER, data, once=True, durable=False)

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

    def get_bytes(
        self, image_key: str, format: str, *, max_pixels: int = MAX_CONVERT_PIXELS
    ) -> bytes:
        """The image as a ``format`` file (png, jpg, exr, tiff; aliases too),
        converted from the master on first request and cached. FileNotFoundError once
        deleted; :class:`ImageTooLarge` for a conversion over ``max_pixels``."""

        format = normalize_format(format)
        master = self.path(image_key)
        if format == "exr":
            return master.read_bytes()
        cached = master.with_name(f"image{FORMATS[format].extension}")
        with contextlib.suppress(FileNotFoundError):
            if data := cached.read_bytes():
                return data
            cached.unlink()  # an empty cache file (a crash before it reached the disk)
        data = _convert(master, format, max_pixels)  # FileNotFoundError if deleted
        try:
            atomic_write(cached, data, once=True, durable=False)
        except FileExistsError:
            pass  # a concurrent request converted it first: same bytes
        except OSError:
            if not master.exists():  # deleted while converting
                raise FileNotFoundError(master) from None
            # The cache cannot be written (a read-only or full disk): serve it uncached.
        return data

    def delete(self, image_key: str) -> None:
        """Remove the image and its conversions (no error if already gone)."""
        # The shard directory stays (at most 256 of them): removing it could race
        # with a put into the same shard.
        shutil.rmtree(self._dir(image_key), ignore_errors=True)

    def keys(self) -> Iterator[str]:
        """Every image key on disk."""
        for shard in self.root.iterdir():
            if not shard.is_dir():
                continue
            for entry in shard.iterdir():
                if _KEY.fullmatch(entry.name) and entry.name[:2] == shard.name:
                    yield entry.name

    def orphans(self, db: Database, created_before: float) -> list[str]:
        """Keys of images stored before ``created_before`` (POSIX seconds) that no job
        in ``db`` points at, or whose job's image has expired."""
        keys = list(self.keys())
        live: set[str] = set()
        for i in range(0, len(keys), 500):
            ids = [parse_image_key(k)[0] for k in keys[i : i + 500]]
            stmt = sa.select(jobs_t.c.image_key).where(
                jobs_t.c.id.in_(ids), jobs_t.c.expired == sa.false()
            )
            live.update(k for (k,) in db.all(stmt) if k)
            unexpired = sa.select(jobs_t.c.id).where(
                jobs_t.c.id.in_(ids), jobs_t.c.expired == sa.false()
            )
            live.update(k for (k,) in db.all(_task_keys(tasks_t.c.job_id.in_(unexpired))))
        return [
            k
            for k in keys
            if k not in live
            and (created := self.created(k)) is not None
            and created <= created_before
        ]

    def prune_cache(self) -> int:
        """Nothing to do: the files are the images themselves."""
        return 0


def open_image_store(store, data_dir: str | os.PathLike, *, cache_puts: bool = True) -> ImageStore:
    """The image store that goes with ``store`` (a JobStore or its Database): files
    under ``data_dir`` for SQLite, the database (with a cache under ``data_dir``, and
    with ``cache_puts`` the images ``put`` stores cached there too) for PostgreSQL."""
    db = _database(store)
    if db.backend.name == "postgresql":
        from jobs.db_images import DatabaseImageStore

        return DatabaseImageStore(db, data_dir, cache_puts=cache_puts)
    return FileImageStore(data_dir)
