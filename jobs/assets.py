"""Uploaded mesh files ("assets"), stored by content hash: on disk, or in the database.

Two stores behind one :class:`AssetStore` protocol, picked like the image stores
(:func:`open_asset_store`): files under the data directory for SQLite (one
machine), the database for PostgreSQL, so that every worker on every host can
render every asset.

An asset's id is ``sha256:`` and the 64 hex digits of its bytes; nothing else
names it, so no user text reaches the file system. ``put_stream`` writes the
upload to a temporary file under a random name while hashing it, refuses it past
``max_bytes`` (:class:`AssetTooLarge`), reads it as a mesh (``kernels.meshio``)
and refuses a file that is not one (:class:`BadAsset`, naming the problem): only
a valid mesh is stored, with its description (format, triangles, vertices,
bounds, normals). The same bytes again are a no-op (``created`` False).

Files (:class:`FileAssetStore`), ``<data_dir>/assets/``::

    assets/<hex[:2]>/<hex>.json   the description, written first
    assets/<hex[:2]>/<hex>        the bytes; an asset exists once this does
    assets/tmp/                   uploads in progress (random names)

Both are written once with :func:`kernels.files.atomic_write` (``once=True``).

The database (:class:`DatabaseAssetStore`): the ``assets`` table holds the
description, ``asset_chunks`` the bytes in :data:`CHUNK_BYTES` rows (one 256 MiB
``bytea`` is too much for one message), inserted in one transaction. Each host
caches what it read under ``<data_dir>/asset-cache/`` (a :class:`FileAssetStore`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import time
import uuid
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError

from jobs.db import Database
from jobs.schema import asset_chunks as chunks_t
from jobs.schema import assets as assets_t
from kernels.files import atomic_write, fsync_dir
from kernels.meshio import FORMATS, MeshFileError, MeshFileLimits, read_mesh, sniff_format
from kernels.scene import FieldError, Mesh, Scene, SceneError, SceneLimits

__all__ = [
    "CHUNK_BYTES",
    "DEFAULT_MAX_ASSET_BYTES",
    "AssetInfo",
    "AssetStore",
    "AssetTooLarge",
    "BadAsset",
    "DatabaseAssetStore",
    "FileAssetStore",
    "asset_hex",
    "check_scene_assets",
    "open_asset_store",
]

CHUNK_BYTES = 8 << 20
DEFAULT_MAX_ASSET_BYTES = 256 << 20
_ID = re.compile(r"sha256:([0-9a-f]{64})")


class AssetTooLarge(Exception):
    """The upload passed the size limit (nothing was stored)."""

    def __init__(self, max_bytes: int):
        super().__init__(f"the asset exceeds the limit of {max_bytes} bytes (max_asset_bytes)")
        self.max_bytes = max_bytes


class BadAsset(ValueError):
    """The upload is not a mesh file this server reads (nothing was stored)."""


@dataclass(frozen=True)
class AssetInfo:
    """What is known of a stored asset; ``created``: whether this call stored it."""

    id: str
    size: int
    format: str
    triangles: int
    vertices: int
    bounds: list
    normals: bool
    created: bool = field(default=False, compare=False)

    def describe(self) -> dict:
        """The description as stored (and as the API shows it)."""
        out = asdict(self)
        del out["created"]
        return out

    @classmethod
    def from_description(cls, doc: dict) -> AssetInfo:
        return cls(**{k: doc[k] for k in cls.__dataclass_fields__ if k != "created"})


def asset_hex(asset_id: str) -> str:
    """The hex digest of an asset id; ValueError for anything else."""
    m = _ID.fullmatch(asset_id) if isinstance(asset_id, str) else None
    if m is None:
        raise ValueError(f"not an asset id (sha256: and 64 lowercase hex digits): {asset_id!r}")
    return m.group(1)


@runtime_checkable
class AssetStore(Protocol):
    """What the API and the workers need of an asset store."""

    def put_stream(
        self, chunks: Iterable[bytes], max_bytes: int, format: str | None = None
    ) -> AssetInfo: ...
    def info(self, asset_id: str) -> AssetInfo | None: ...
    def exists(self, asset_id: str) -> bool: ...
    def open(self, asset_id: str) -> Path: ...
    def bytes(self, asset_id: str) -> bytes: ...


def _spool(tmp_dir: Path, chunks: Iterable[bytes], max_bytes: int) -> tuple[Path, str]:
    """Write ``chunks`` to a new file in ``tmp_dir`` while hashing them; (path, hex).
    AssetTooLarge (the file removed) as soon as they pass ``max_bytes``."""
    tmp_dir.mkdir(parents=True, exist_ok=True)
    path = tmp_dir / f"upload-{uuid.uuid4().hex}"
    digest, size = hashlib.sha256(), 0
    try:
        with open(path, "xb") as f:
            for chunk in chunks:
                size += len(chunk)
                if size > max_bytes:
                    raise AssetTooLarge(max_bytes)
                digest.update(chunk)
                f.write(chunk)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return path, digest.hexdigest()


def _describe(path: Path, hexdigest: str, format: str | None, max_bytes: int) -> AssetInfo:
    """Read the spooled file as a mesh; BadAsset naming the problem if it is not one.
    The format is what the bytes look like (what a worker will read them as); a
    declared ``format`` must agree."""
    data = path.read_bytes()
    sniffed = sniff_format(data)
    if format is not None:
        format = format.lower().lstrip(".")
        if format not in FORMATS:
            raise BadAsset(f"format: {format!r} is not a mesh format: use one of {FORMATS}")
        # glTF as text and as binary are one format to the reader (the bytes decide);
        # OBJ is what sniffing falls back to, so a broken file of another declared
        # format is read as that format, to name its problem.
        if sniffed == "obj":
            sniffed = format
        elif sniffed != format and {sniffed, format} != {"gltf", "glb"}:
            raise BadAsset(f"the file was declared {format} but its bytes are {sniffed}")
    try:
        mesh = read_mesh(data, sniffed, limits=MeshFileLimits(max_bytes=max_bytes))
    except MeshFileError as exc:
        raise BadAsset(str(exc)) from None
    summary = mesh.summary()
    return AssetInfo(id=f"sha256:{hexdigest}", size=len(data), format=sniffed, **summary)


class FileAssetStore:
    """Assets as files under ``<data_dir>/assets``."""

    def __init__(self, data_dir: str | os.PathLike, *, dirname: str = "assets"):
        self.root = Path(data_dir) / dirname
        self.root.mkdir(parents=True, exist_ok=True)
        self.tmp = self.root / "tmp"
        self._sweep_tmp()

    def _sweep_tmp(self, older_than_seconds: float = 86400) -> None:
        """Remove uploads a crash left in ``tmp``: one older than a day is no upload in
        progress (a body must arrive within ``body_timeout_seconds``)."""
        cutoff = time.time() - older_than_seconds
        with contextlib.suppress(FileNotFoundError):
            for entry in self.tmp.iterdir():
                with contextlib.suppress(FileNotFoundError):
                    if entry.name.startswith("upload-") and entry.stat().st_mtime < cutoff:
                        entry.unlink()

    def _paths(self, asset_id: str) -> tuple[Path, Path]:
        hexdigest = asset_hex(asset_id)
        data = self.root / hexdigest[:2] / hexdigest
        return data, data.with_name(hexdigest + ".json")

    def put_stream(
        self, chunks: Iterable[bytes], max_bytes: int, format: str | None = None
    ) -> AssetInfo:
        """Store a mesh file by its hash (see the module docstring); its description."""
        spooled, hexdigest = _spool(self.tmp, chunks, max_bytes)
        try:
            existing = self.info(f"sha256:{hexdigest}")
            if existing is not None:
                return existing
            info = _describe(spooled, hexdigest, format, max_bytes)
            return self.put_file(spooled, info)
        finally:
            spooled.unlink(missing_ok=True)

    def put_file(self, path: Path, info: AssetInfo) -> AssetInfo:
        """Store ``path`` (already hashed and described as ``info``) under its id, by a
        hard link (no copy); ``created`` False if it is there already."""
        data, desc = self._paths(info.id)
        data.parent.mkdir(parents=True, exist_ok=True)
        fsync_dir(data.parent.parent)
        with contextlib.suppress(FileExistsError):  # a concurrent upload of the same bytes
            atomic_write(desc, json.dumps(info.describe()).encode(), once=True)
        try:
            atomic_write(data, lambda tmp: os.link(path, tmp), once=True)
        except FileExistsError:
            return info
        return AssetInfo(**{**info.describe(), "created": True})

    def info(self, asset_id: str) -> AssetInfo | None:
        data, desc = self._paths(asset_id)
        if not data.is_file():
            return None
        return AssetInfo.from_description(json.loads(desc.read_text()))

    def exists(self, asset_id: str) -> bool:
        return self._paths(asset_id)[0].is_file()

    def open(self, asset_id: str) -> Path:
        """The asset's file; FileNotFoundError if there is none."""
        data = self._paths(asset_id)[0]
        if not data.is_file():
            raise FileNotFoundError(asset_id)
        return data

    def bytes(self, asset_id: str) -> bytes:
        return self.open(asset_id).read_bytes()


class DatabaseAssetStore:
    """Assets in the job store's database; read ones cached under
    ``<data_dir>/asset-cache`` on this host. ``store``: a JobStore or its Database."""

    def __init__(self, store, data_dir: str | os.PathLike):
        self.db: Database = store if isinstance(store, Database) else store.db
        self.cache = FileAssetStore(data_dir, dirname="asset-cache")

    def put_stream(
        self, chunks: Iterable[bytes], max_bytes: int, format: str | None = None
    ) -> AssetInfo:
        """Store a mesh file by its hash, in chunks, in one transaction; its description."""
        spooled, hexdigest = _spool(self.cache.tmp, chunks, max_bytes)
        try:
            existing = self.info(f"sha256:{hexdigest}")
            if existing is not None:
                return existing
            info = _describe(spooled, hexdigest, format, max_bytes)
            try:
                self.db.run(lambda _retrying: self._insert(spooled, info))
            except IntegrityError:  # a concurrent upload of the same bytes won
                return info
            with contextlib.suppress(OSError):  # the cache is only a cache
                self.cache.put_file(spooled, info)
            return AssetInfo(**{**info.describe(), "created": True})
        finally:
            spooled.unlink(missing_ok=True)

    def _insert(self, path: Path, info: AssetInfo) -> None:
        with self.db.write() as conn, open(path, "rb") as f:
            if conn.execute(sa.select(assets_t.c.id).where(assets_t.c.id == info.id)).first():
                return  # a retry after a commit that went through
            conn.execute(
                assets_t.insert().values(
                    id=info.id,
                    size=info.size,
                    description=info.describe(),
                    created_at=self.db.now(conn),
                )
            )
            seq = 0
            while chunk := f.read(CHUNK_BYTES):
                conn.execute(chunks_t.insert().values(asset_id=info.id, seq=seq, bytes=chunk))
                seq += 1

    def info(self, asset_id: str) -> AssetInfo | None:
        asset_hex(asset_id)
        rows = self.db.all(sa.select(assets_t.c.description).where(assets_t.c.id == asset_id))
        return AssetInfo.from_description(rows[0][0]) if rows else None

    def exists(self, asset_id: str) -> bool:
        return self.info(asset_id) is not None

    def open(self, asset_id: str) -> Path:
        """The asset's file in this host's cache, fetched from the database first if
        need be; FileNotFoundError if the database has no such asset."""
        if self.cache.exists(asset_id):
            return self.cache.open(asset_id)
        info = self.info(asset_id)
        if info is None:
            raise FileNotFoundError(asset_id)
        spooled, hexdigest = _spool(self.cache.tmp, self._chunks(asset_id), info.size)
        try:
            if f"sha256:{hexdigest}" != asset_id:
                raise OSError(f"asset {asset_id}: the database's bytes do not match the hash")
            self.cache.put_file(spooled, info)
        finally:
            spooled.unlink(missing_ok=True)
        return self.cache.open(asset_id)

    def _chunks(self, asset_id: str):
        """The asset's chunk rows, one query each (so at most one chunk in memory)."""
        seq = 0
        while True:
            stmt = sa.select(chunks_t.c.bytes).where(
                chunks_t.c.asset_id == asset_id, chunks_t.c.seq == seq
            )
            rows = self.db.all(stmt)
            if not rows:
                return
            yield bytes(rows[0][0])
            seq += 1

    def bytes(self, asset_id: str) -> bytes:
        """The asset's bytes: through this host's cache, or straight from the database
        where the cache cannot be written (a full or read-only disk)."""
        try:
            return self.open(asset_id).read_bytes()
        except FileNotFoundError:
            raise
        except OSError:
            if self.info(asset_id) is None:
                raise FileNotFoundError(asset_id) from None
            return b"".join(self._chunks(asset_id))


def open_asset_store(store, data_dir: str | os.PathLike) -> AssetStore:
    """The asset store that goes with ``store`` (a JobStore or its Database): files
    under ``data_dir`` for SQLite, the database (cached under ``data_dir``) for
    PostgreSQL."""
    db = store if isinstance(store, Database) else store.db
    if db.backend.name == "postgresql":
        return DatabaseAssetStore(db, data_dir)
    return FileAssetStore(data_dir)


def check_scene_assets(scene: Scene, store: AssetStore, limits: SceneLimits) -> None:
    """Refuse (SceneError, naming each object's field) a submitted scene whose meshes
    name a client ``file`` (the server never reads client paths) or an asset ``store``
    lacks, or whose assets' faces and vertices (from their stored descriptions, each
    asset once, as it is one shape) take it past ``limits``."""
    errors: list[FieldError] = []
    found: dict[str, AssetInfo | None] = {}
    for i, obj in enumerate(scene.objects):
        if not isinstance(obj, Mesh) or obj.resolved:
            continue
        if obj.file:
            errors.append(
                FieldError(
                    f"objects[{i}].file",
                    "the server never reads client paths: upload the file as an asset "
                    "(POST /v1/assets; `brass submit` does it) and name it by its id",
                )
            )
            continue
        if obj.asset not in found:
            found[obj.asset] = store.info(obj.asset)
        if found[obj.asset] is None:
            errors.append(
                FieldError(
                    f"objects[{i}].asset",
                    f"no asset {obj.asset} on this server: upload the file first (POST /v1/assets)",
                )
            )
    if errors:
        raise SceneError(errors)
    described = [info for info in found.values() if info is not None]
    primitives = scene.primitive_count + sum(info.triangles for info in described)
    vertices = scene.vertex_count + sum(info.vertices for info in described)
    if primitives > limits.max_primitives:
        errors.append(
            FieldError(
                "objects",
                f"{primitives} primitives (asset faces counted, each shape once) exceed the "
                f"limit of {limits.max_primitives} (max_primitives)",
            )
        )
    if vertices > limits.max_vertices:
        errors.append(
            FieldError(
                "objects",
                f"{vertices} mesh vertices (assets' counted, each shape once) exceed the "
                f"limit of {limits.max_vertices} (max_vertices)",
            )
        )
    if errors:
        raise SceneError(errors)
