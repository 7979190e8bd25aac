"""Finished images in the job store's database (PostgreSQL): :class:`DatabaseImageStore`.

The :class:`jobs.images.ImageStore` for PostgreSQL, which
:func:`jobs.images.open_image_store` picks there, so that every API host serves every
image and no directory is shared between hosts; keys, layout and conversions are
those of :mod:`jobs.images`.

The database (:class:`DatabaseImageStore`)
------------------------------------------
The float master, EXR-encoded once, is a row of the ``images`` table (``bytea`` on
PostgreSQL; durable once committed), inserted only while the attempt still holds its
job (the job row is share-locked meanwhile, so a reap cannot take the job up
mid-insert; a stale attempt gets :class:`~jobs.images.NotOwned`). The master, once
read or written, and its conversions (``formats`` at ``put``) are cached per host
under ``<data_dir>/image-cache/images/`` by a :class:`~jobs.images.FileImageStore`
(the same layout); :meth:`DatabaseImageStore.prune_cache` drops cached images the
database no longer has.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError

from jobs.db import Database
from jobs.defaults import MAX_CONVERT_PIXELS
from jobs.images import (
    MASTER,
    FileImageStore,
    NotOwned,
    _convert,
    _database,
    _extra_formats,
    _in_background,
    _task_keys,
    image_key,
    parse_image_key,
    stamped,
)
from jobs.schema import images as images_t
from jobs.schema import jobs as jobs_t
from jobs.schema import tasks as tasks_t
from jobs.tasks import owned as task_owned
from kernels.formats import normalize_format

__all__ = ["DatabaseImageStore"]


def _convert_bytes(master: bytes, format: str, max_pixels: int) -> bytes:
    """An EXR master given as bytes, encoded as ``format`` (as :func:`jobs.images._convert`)."""
    if format == "exr":
        return master
    with tempfile.TemporaryDirectory(prefix="brass-convert-") as tmp:
        path = Path(tmp) / MASTER
        path.write_bytes(master)
        return _convert(path, format, max_pixels)


class DatabaseImageStore:
    """Images in the job store's database (the ``images`` table); the master and its
    conversions cached under ``<data_dir>/image-cache`` on this host. ``put`` raises
    :class:`NotOwned` for a stale attempt. ``store``: a JobStore or its Database."""

    def __init__(self, store, data_dir: str | os.PathLike, *, cache_puts: bool = True):
        self.db = _database(store)
        self.cache = FileImageStore(Path(data_dir) / "image-cache")
        # Only a host whose API reads this data directory (``brass serve``'s own
        # workers) gains from caching what ``put`` stores; elsewhere it would only fill
        # a render host's disk with copies no one there fetches.
        self.cache_puts = cache_puts

    def put(self, job_id: str, attempt: int, image, metadata: dict, *, formats: tuple = ()) -> str:
        """Store the float master of ``job_id``'s ``attempt`` once, as EXR, if that
        attempt still holds the job; its key. FileExistsError if stored already. With
        ``formats`` (other than exr) the master and those go into this host's cache too
        (best effort: the API of ``brass serve`` on this host then reads a file)."""
        from kernels.image import encode_image

        key = image_key(job_id, attempt)
        metadata = stamped(metadata)
        extra = _extra_formats(formats) if self.cache_puts else ()
        # Encoded on the encoder thread meanwhile; a copy cached for a key that is then
        # not stored (NotOwned) is dropped by prune_cache.
        pending = [_in_background(self.cache.cache_format, key, image, metadata, f) for f in extra]
        try:
            data = encode_image(image, "exr", metadata=metadata)
            self.db.run(lambda retrying: self._insert(key, job_id, attempt, data, retrying))
        except IntegrityError:
            raise FileExistsError(key) from None
        finally:
            cached = [f.exception() is None for f in pending]  # a cache: its errors are not ours
        if extra and all(cached):
            with contextlib.suppress(OSError):  # a cache that cannot be written: convert later
                self.cache.put_master(key, data)
        return key

    def _insert(self, key: str, job_id: str, attempt: int, data: bytes, retrying: bool) -> None:
        t = images_t
        with self.db.write() as conn:
            # The claim's task (a frame or tile, jobs.tasks) must still run under it.
            owned = conn.execute(
                self.db.backend.share_rows(
                    sa.select(tasks_t.c.seq).where(task_owned(job_id, attempt))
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
                    created_at=self.db.now(conn),
                )
            )

    def exists(self, image_key: str) -> bool:
        parse_image_key(image_key)
        return self.created(image_key) is not None

    def created(self, image_key: str) -> float | None:
        rows = self.db.all(
            sa.select(images_t.c.created_at).where(images_t.c.image_key == image_key)
        )
        return rows[0][0].timestamp() if rows else None

    def get_bytes(
        self, image_key: str, format: str, *, max_pixels: int = MAX_CONVERT_PIXELS
    ) -> bytes:
        """The image as a ``format`` file: from this host's cache, else from the
        master read from the database (then cached, and converted from there).
        FileNotFoundError once deleted; :class:`ImageTooLarge` as the file store."""

        format = normalize_format(format)
        if not self.cache.exists(image_key):  # checks the key
            master = self.master(image_key)
            try:
                self.cache.put_master(image_key, master)
            except OSError:
                # This host's cache cannot be written (a read-only or full disk):
                # convert a private temporary copy, uncached.
                return _convert_bytes(master, format, max_pixels)
        return self.cache.get_bytes(image_key, format, max_pixels=max_pixels)

    def master(self, image_key: str) -> bytes:
        """The EXR master's bytes, from the database. FileNotFoundError if gone."""
        rows = self.db.all(sa.select(images_t.c.bytes).where(images_t.c.image_key == image_key))
        if not rows:
            raise FileNotFoundError(image_key)
        return bytes(rows[0][0])

    def delete(self, image_key: str) -> None:
        """Remove the image from the database and this host's cache (no error if gone)."""
        parse_image_key(image_key)

        def delete(_):
            with self.db.write() as conn:
                conn.execute(images_t.delete().where(images_t.c.image_key == image_key))

        self.db.run(delete)
        self.cache.delete(image_key)

    def keys(self) -> Iterator[str]:
        """Every image key in the database."""
        stmt = sa.select(images_t.c.image_key).order_by(images_t.c.image_key)
        for (key,) in self.db.all(stmt):
            yield key

    def orphans(self, db: Database, created_before: float) -> list[str]:
        """Keys of images stored before ``created_before`` (POSIX seconds) that no job
        points at, or whose job's image has expired (one query; ``db`` is the job
        store's database, which holds these images too)."""
        t, jobs = images_t, jobs_t
        cutoff = datetime.fromtimestamp(created_before, UTC)
        stmt = (
            sa.select(t.c.image_key)
            .select_from(t.outerjoin(jobs, jobs.c.id == t.c.job_id))
            .where(
                t.c.created_at < cutoff,
                sa.or_(
                    jobs.c.expired == sa.true(),
                    sa.and_(
                        sa.or_(jobs.c.image_key.is_(None), jobs.c.image_key != t.c.image_key),
                        t.c.image_key.not_in(_task_keys(tasks_t.c.job_id == t.c.job_id)),
                    ),
                ),
            )
        )
        return [key for (key,) in db.all(stmt)]

    def prune_cache(self) -> int:
        """Drop this host's cached copies of images the database no longer has (expired
        or deleted on another host); how many."""
        cached = list(self.cache.keys())
        pruned = 0
        for i in range(0, len(cached), 500):
            batch = cached[i : i + 500]
            stmt = sa.select(images_t.c.image_key).where(images_t.c.image_key.in_(batch))
            live = {k for (k,) in self.db.all(stmt)}
            for key in batch:
                if key not in live:
                    self.cache.delete(key)
                    pruned += 1
        return pruned
