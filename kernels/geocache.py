"""Prepared geometry kept between jobs: on this host's disk, and in a renderer's device memory.

Two levels, both keyed by the shape key (an asset's ``sha256:…``, which a file
mesh shares, or an inline shape's ``inline:…`` hash), the precision and the
BVH builder's version (:data:`kernels.bvh.BUILDER_VERSION`), with a hash of
the code that makes the entries (:func:`code_version`):

* :class:`GeometryCache`, one folder per host (``data_dir/geometry-cache``),
  shared by every worker process there.  It holds two kinds of entry: a
  *mesh* (an asset's parsed arrays, so a hit skips reading the file) and a
  *shape* (:class:`kernels.instancing.PreparedShape`: the rows the kernel
  reads and the BVH, per precision).  Entries are written atomically
  (:func:`kernels.files.atomic_write`: a reader sees a whole file or none,
  two processes filling one entry each rename a whole file), read back with
  ``mmap`` (no copy), bounded by a byte budget with the least recently used
  entries evicted (access time is the file's mtime, set on each hit).  File
  names are hashes of the key; no user string reaches a path.
* :class:`DeviceShapes`, one per :class:`kernels.render.Renderer`: the
  uploaded buffers of the shapes of recent scenes, LRU within a byte budget,
  so a repeat job uploads only its small per-scene arrays.

An entry that fails any check (magic, format, key, sizes, dtypes, shapes,
index ranges: what would let the kernel read out of bounds) is deleted and
rebuilt, never trusted and never fatal to the job.  This module does not
import pyopencl: the renderer hands :class:`DeviceShapes` its upload function.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import mmap
import os
import sys
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from kernels.bvh import BUILDER_VERSION, LEAF_SIZE
from kernels.defaults import DEFAULT_DEVICE_BYTES, DEFAULT_HOST_BYTES
from kernels.files import atomic_write
from kernels.instancing import (
    PREPARED_PREFIX,
    Instances,
    PreparedShape,
    ShapeSet,
    join_shapes,
    prepare_shape,
)
from kernels.scene import Mesh, Scene
from kernels.scene_arrays import MeshArrays

__all__ = [
    "DEFAULT_DEVICE_BYTES",
    "DEFAULT_HOST_BYTES",
    "DeviceShapes",
    "GeometryCache",
    "resolve_with_cache",
]

log = logging.getLogger("brass.geocache")

# The entry layout: MAGIC, the header's length (u64 LE), the header (JSON),
# zero padding to _ALIGN, then each array's bytes at its (aligned) offset.
# FORMAT_VERSION changes whenever the layout or what prepare_shape makes does.
MAGIC = b"BRASSGEO"
FORMAT_VERSION = 1
_ALIGN = 64
_MAX_HEADER = 1 << 16
_DTYPES = {"<f4", "<f8", "<i4", "<i8"}
_SEEN = 8  # entries each process keeps mapped: an evicted one frees its disk space when let go
_STALE_TMP_SECONDS = 3600  # a temporary file this old was left by a crashed writer
SUFFIX = ".geo"


@functools.cache
def code_version() -> str:
    """A hash of the modules whose code decides what an entry holds.

    With it in every key, a change to the reader, the degenerate-face rule, the
    rows or the BVH builder can never serve entries the old code made, even
    when BUILDER_VERSION or FORMAT_VERSION was not bumped.
    """
    from kernels import bvh, faces, instancing, meshio, scene_arrays

    h = hashlib.sha256()
    for module in (bvh, faces, instancing, meshio, scene_arrays, sys.modules[__name__]):
        try:
            h.update(Path(module.__file__).read_bytes())
        except (OSError, TypeError):  # no source file (a frozen build): the name alone
            h.update(module.__name__.encode())
    return h.hexdigest()[:16]


class _Corrupt(ValueError):
    """The entry is not what its header and name promise."""


def _align(n: int) -> int:
    return -(-n // _ALIGN) * _ALIGN


def _layout(arrays: dict[str, np.ndarray]) -> tuple[list, int]:
    table, offset = [], 0
    for name, a in arrays.items():
        table.append([name, a.dtype.str, list(a.shape), offset, a.nbytes])
        offset = _align(offset + a.nbytes)
    return table, offset


def _write_entry(path: Path, key_hash: str, meta: dict, arrays: dict[str, np.ndarray]) -> None:
    arrays = {k: np.ascontiguousarray(a) for k, a in arrays.items()}
    table, size = _layout(arrays)
    header = json.dumps({"format": FORMAT_VERSION, "key": key_hash, "meta": meta,
                         "arrays": table, "size": size}).encode()  # fmt: skip
    start = _align(16 + len(header))

    def write(tmp: str) -> None:
        with open(tmp, "xb") as f:
            f.write(MAGIC + len(header).to_bytes(8, "little") + header)
            f.write(bytes(start - 16 - len(header)))
            for (_, _, _, offset, nbytes), a in zip(table, arrays.values(), strict=True):
                f.seek(start + offset)
                f.write(a.data if nbytes else b"")
            f.truncate(start + size)

    # A cache entry need not survive a power cut (it is rebuilt), so no fsync
    atomic_write(path, write, durable=False)


def _read_entry(path: Path, key_hash: str) -> tuple[dict, dict[str, np.ndarray]]:
    """(meta, arrays) of a whole entry; arrays are read-only views of its mapping."""
    with open(path, "rb") as f:
        try:
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except ValueError:  # an empty file cannot be mapped
            raise _Corrupt("empty file") from None
    if len(mm) < 16 or mm[:8] != MAGIC:
        raise _Corrupt("not a geometry cache entry")
    length = int.from_bytes(mm[8:16], "little")
    if length > _MAX_HEADER or 16 + length > len(mm):
        raise _Corrupt("header length out of range")
    try:
        header = json.loads(mm[16 : 16 + length])
        start, size = _align(16 + length), int(header["size"])
        if header["format"] != FORMAT_VERSION or header["key"] != key_hash:
            raise _Corrupt("another format or key")
        if len(mm) != start + size:
            raise _Corrupt(f"{len(mm)} bytes, the header says {start + size} (truncated?)")
        arrays = {}
        for name, dtype, shape, offset, nbytes in header["arrays"]:
            if dtype not in _DTYPES or any(int(d) < 0 for d in shape):
                raise _Corrupt(f"array {name}: bad dtype or shape")
            dt, count = np.dtype(dtype), int(np.prod(shape, dtype=np.int64))
            if count * dt.itemsize != nbytes or not 0 <= offset <= size - nbytes:
                raise _Corrupt(f"array {name}: size or offset out of range")
            arrays[name] = np.frombuffer(mm, dt, count, start + offset).reshape(shape)
        return header["meta"], arrays
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, _Corrupt):
            raise
        raise _Corrupt(f"unreadable header: {exc}") from None


def _check_links(links: np.ndarray, nodes: int, count: int) -> None:
    """Every child a node, every leaf inside the primitives (the kernel reads by them)."""
    if links.ndim != 2 or links.shape != (nodes, 2) or links.dtype != np.int32:
        raise _Corrupt("links: bad shape")
    inner = links[:, 1] < 0
    left, right = links[inner, 0].astype(np.int64), -links[inner, 1].astype(np.int64)
    first, n = links[~inner, 0].astype(np.int64), links[~inner, 1].astype(np.int64)
    if left.size and (left.min() < 1 or left.max() >= nodes or right.min() < 1
                      or right.max() >= nodes):  # fmt: skip
        raise _Corrupt("links: a child outside the tree")
    if first.size and (first.min() < 0 or n.min() < 1 or (first + n).max() > count):
        raise _Corrupt("links: a leaf outside the triangles")


def _check_range(a: np.ndarray, n: int, what: str) -> None:
    a = a.reshape(-1)  # a contiguous entry: a view, reduced far faster than along axis 0
    if a.size and (int(a.min()) < 0 or int(a.max()) >= n):
        raise _Corrupt(f"{what}: an index out of range")


def _precision(real) -> str:
    return "fp64" if np.dtype(real).itemsize == 8 else "fp32"


class GeometryCache:
    """This host's prepared meshes and shapes under ``root`` (see the module's notes).

    Safe for several processes on one folder: writes are atomic renames, a
    reader maps a whole file (an eviction by another process unlinks it, the
    mapping stays valid), and any failure to read or write is a miss.
    """

    def __init__(self, root: str | os.PathLike, max_bytes: int = DEFAULT_HOST_BYTES):
        self.root = Path(root)
        self.max_bytes = int(max_bytes)
        self.root.mkdir(parents=True, exist_ok=True, mode=0o700)
        # Entries this process checked, by file name: (file identity, value).  A
        # repeat job then skips the checks; a replaced file (another inode) is read anew.
        self._seen: OrderedDict[str, tuple[tuple, object]] = OrderedDict()

    def _path(self, *parts: str) -> tuple[Path, str]:
        key = "|".join((*parts, f"code={code_version()}"))
        key_hash = hashlib.sha256(key.encode()).hexdigest()
        return self.root / f"{key_hash}{SUFFIX}", key_hash

    def _load(self, parts: tuple[str, ...], check: Callable) -> object | None:
        path, key_hash = self._path(*parts)
        try:
            st = path.stat()
            identity = (st.st_dev, st.st_ino, st.st_size)
            seen = self._seen.get(path.name)
            if seen is not None and seen[0] == identity:
                value = seen[1]
                self._seen.move_to_end(path.name)
            else:
                meta, arrays = _read_entry(path, key_hash)
                value = check(meta, arrays)
                self._seen[path.name] = (identity, value)
                while len(self._seen) > _SEEN:
                    self._seen.popitem(last=False)
        except FileNotFoundError:
            return None
        except (_Corrupt, OSError) as exc:
            log.warning("geometry cache: %s is damaged (%s): rebuilding it", path.name, exc)
            with contextlib.suppress(OSError):
                path.unlink()
            return None
        now = time.time_ns()
        with contextlib.suppress(OSError):  # the mtime is the entry's last use
            os.utime(path, ns=(now, now))
        return value

    def _store(self, parts: tuple[str, ...], meta: dict, arrays: dict) -> bool:
        path, key_hash = self._path(*parts)
        size = sum(a.nbytes for a in arrays.values()) + _MAX_HEADER
        if size > self.max_bytes:
            return False
        try:
            _write_entry(path, key_hash, meta, arrays)
        except OSError as exc:  # a full or read-only disk: the job goes on uncached
            log.warning("geometry cache: cannot write %s: %s", path.name, exc)
            return False
        self.evict()
        return True

    def evict(self) -> int:
        """Delete the least recently used entries until they fit ``max_bytes``; the bytes freed."""
        entries, now = [], time.time()
        with contextlib.suppress(FileNotFoundError), os.scandir(self.root) as it:
            for e in it:
                with contextlib.suppress(FileNotFoundError):
                    st = e.stat()
                    if e.name.startswith(".") and e.name.endswith(".tmp"):
                        if now - st.st_mtime > _STALE_TMP_SECONDS:
                            os.unlink(e.path)
                    elif e.name.endswith(SUFFIX):
                        entries.append((st.st_mtime_ns, e.name, st.st_size, e.path))
        total, freed = sum(e[2] for e in entries), 0
        for _, _, size, path in sorted(entries):
            if total <= self.max_bytes:
                break
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
            total, freed = total - size, freed + size
        return freed

    # -- meshes: an asset's parsed arrays ---------------------------------------------

    def mesh(self, key: str) -> MeshArrays | None:
        """The arrays of the shape ``key`` as its file was read, or None."""

        def check(meta, a):
            v, f, k = a["vertices"], a["faces"], a["kept"]
            if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or k.ndim != 1:
                raise _Corrupt("mesh arrays: bad shapes")
            normals = a.get("normals")
            if normals is not None and normals.shape != v.shape:
                raise _Corrupt("normals: bad shape")
            _check_range(f, len(v), "faces")
            _check_range(k, len(f), "kept")
            return MeshArrays(v, f, normals, k, key)

        return self._load(("mesh", key, f"format={FORMAT_VERSION}"), check)

    def put_mesh(self, arrays: MeshArrays) -> bool:
        parts = {"vertices": arrays.vertices, "faces": arrays.faces, "kept": arrays.kept}
        if arrays.normals is not None:
            parts["normals"] = arrays.normals
        return self._store(("mesh", arrays.key, f"format={FORMAT_VERSION}"), {}, parts)

    # -- shapes: per precision, rows and BVH ---------------------------------------------

    @staticmethod
    def _shape_parts(key: str, real, bvh: bool) -> tuple[str, ...]:
        return ("shape", key, _precision(real), f"bvh={int(bvh)}", f"builder={BUILDER_VERSION}",
                f"leaf={LEAF_SIZE}", f"format={FORMAT_VERSION}")  # fmt: skip

    def shape(self, key: str, centre: np.ndarray, real, bvh: bool = True) -> PreparedShape | None:
        """The prepared shape ``key`` in ``real`` about ``centre``, or None."""

        def check(meta, a):
            if meta.get("centre") != [float(c) for c in centre]:
                raise _Corrupt("another centre")
            t, n, order, boxes = a["triangles"], a["normals"], a["order"], a["boxes"]
            count = len(order)
            if t.dtype != np.dtype(real) or t.shape != (3 * count, 4) or boxes.dtype != t.dtype:
                raise _Corrupt("triangles: bad dtype or shape")
            if n.shape not in ((0, 4), t.shape) or n.dtype != t.dtype or boxes.shape[1:] != (4,):
                raise _Corrupt("normals or boxes: bad shape")
            _check_range(order, count, "order")
            _check_links(a["links"], len(boxes) // 2, count)
            return PreparedShape(t, n, order, boxes, a["links"])

        return self._load(self._shape_parts(key, real, bvh), check)

    def put_shape(self, key: str, centre: np.ndarray, real, shape: PreparedShape,
                  bvh: bool = True) -> bool:  # fmt: skip
        arrays = {"triangles": shape.triangles, "normals": shape.normals, "order": shape.order,
                  "boxes": shape.boxes, "links": shape.links}  # fmt: skip
        meta = {"centre": [float(c) for c in centre]}
        return self._store(self._shape_parts(key, real, bvh), meta, arrays)


def resolve_with_cache(scene: Scene, cache: GeometryCache | None,
                       resolve: Callable[[Scene], Scene]) -> Scene:  # fmt: skip
    """``resolve(scene)`` with asset meshes taken from ``cache`` first (no file read).

    ``resolve`` (:func:`kernels.meshresolve.resolve_meshes` with the asset
    store) reads the rest and checks the limits; what it read is stored.
    """
    if cache is None:
        return resolve(scene)
    objects, hits = list(scene.objects), set()
    for i, obj in enumerate(objects):
        if not isinstance(obj, Mesh) or obj.resolved or not obj.asset:
            continue
        arrays = cache.mesh(obj.asset)
        if arrays is None:
            continue
        try:
            objects[i] = obj.with_arrays(arrays)
            hits.add(obj.asset)
        except ValueError:  # the transform overflows: resolve names the field
            continue
    out = resolve(scene.model_copy(update={"objects": objects}) if hits else scene)
    for key, mesh in out.shapes().items():
        if key.startswith(PREPARED_PREFIX) and key not in hits:
            cache.put_mesh(mesh.arrays)
    return out


class DeviceShapes:
    """A renderer's uploaded shape sets, least recently used first out past ``max_bytes``.

    Called as the ``shapes`` of :func:`kernels.pack.device_scene`: it returns
    the scene's :class:`ShapeSet` with device buffers in place of arrays, from
    its own memory, else from the host ``cache``, else built (and stored
    there).  ``upload(array) -> buffer`` makes a read-only device buffer.
    """

    def __init__(self, upload: Callable, max_bytes: int = DEFAULT_DEVICE_BYTES,
                 cache: GeometryCache | None = None):  # fmt: skip
        self.upload = upload
        self.max_bytes = int(max_bytes)
        self.cache = cache
        self._sets: OrderedDict[tuple, tuple[ShapeSet, int]] = OrderedDict()

    @property
    def nbytes(self) -> int:
        return sum(n for _, n in self._sets.values())

    def __len__(self) -> int:
        return len(self._sets)

    def __call__(self, inst: Instances, real, bvh: bool) -> ShapeSet:
        key = (tuple(inst.keys), _precision(real), bvh, BUILDER_VERSION, LEAF_SIZE)
        t0 = time.perf_counter()
        if key in self._sets:
            self._sets.move_to_end(key)
            held = self._sets[key][0]
            took = time.perf_counter() - t0
            geometry = [_report(k, int(n), "device", took)
                        for k, n in zip(inst.keys, inst.shape_ranges[:, 1], strict=True)]  # fmt: skip
            return replace(held, geometry=geometry)
        prepared, geometry = [], []
        for arrays, k, centre in zip(inst.shapes, inst.keys, inst.centres, strict=True):
            t = time.perf_counter()
            shape, source = self._host_or_build(arrays, k, centre, real, bvh)
            prepared.append(shape)
            geometry.append(_report(k, len(shape.order), source, time.perf_counter() - t))
        joined = join_shapes(prepared, real)
        joined.geometry = geometry
        size = sum(a.nbytes for a in joined.arrays.values())
        if size > self.max_bytes:  # uploaded with the scene, for this render only
            return joined
        buffers = {name: self.upload(a) for name, a in joined.arrays.items()}
        self._sets[key] = (replace(joined, arrays=buffers), size)
        while self.nbytes > self.max_bytes:
            self._sets.popitem(last=False)
        return replace(joined, arrays=buffers)

    def _host_or_build(self, arrays, key, centre, real, bvh) -> tuple[PreparedShape, str]:
        shape = self.cache.shape(key, centre, real, bvh) if self.cache is not None else None
        # The instances' ranges count the mesh's kept faces: the entry must agree
        if shape is not None and len(shape.order) == len(arrays.kept):
            return shape, "host"
        shape = prepare_shape(arrays, centre, real, bvh=bvh)
        if self.cache is not None:
            self.cache.put_shape(key, centre, real, shape, bvh)
        return shape, "built"


def _report(key: str, triangles: int, source: str, seconds: float) -> dict:
    return {"shape": key, "triangles": triangles, "source": source, "seconds": seconds}
