"""Instancing: meshes of one shape under different transforms share one bottom-level BVH.

Two or more ``mesh`` objects with the same :attr:`~kernels.scene.Mesh.shape_key`
(the same inline arrays, file or asset) are *instances* of one shape
(scene.md, Revision 2).  The shape's triangles (and corner normals) are
packed once, in object space, under one BVH (the "bottom level"); each
instance is three rows (A⁻¹ | b), camera-relative, and an ``int4``
(root node, material, first triangle, count); a top-level BVH goes over
the instances' world boxes.  The kernel maps a ray into an instance's
object space (o' = A⁻¹ (o − b), d' = A⁻¹ d: the same t) and brings the
hit's normal back by (A⁻¹)ᵀ.  So 100 instances of a mesh cost the memory
of one and 100 × 64 bytes.

A mesh read from a file or an asset (shape key ``sha256:…``) is a *prepared
shape* even when it is used once: its object-space arrays and BVH depend on
its bytes alone, so they can be kept between jobs (:mod:`kernels.geocache`).
Each shape is stored relative to the centre of its box (the instance's b
takes the offset, in float64), so its rounding is as fine as its own size
allows wherever its file places it.
"""

from __future__ import annotations

import weakref
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from kernels.bvh import build_bvh, outward
from kernels.faces import Faces, triangle_rows
from kernels.scene import Mesh, Scene

__all__ = [
    "DeviceInstances",
    "Instances",
    "PreparedShape",
    "ShapeSet",
    "device_instances",
    "instanced_keys",
    "join_shapes",
    "pack_instances",
    "prepare_shape",
]

# Shape keys of meshes read from bytes (a file or an asset): the content hash.
PREPARED_PREFIX = "sha256:"


def instanced_keys(scene: Scene) -> set[str]:
    """The shape keys drawn as instances: shared by two or more meshes, or a file's or asset's."""
    counts = Counter(o.shape_key for o in scene.objects if isinstance(o, Mesh))
    return {key for key, n in counts.items() if n > 1 or key.startswith(PREPARED_PREFIX)}


@dataclass
class Instances:
    """The instanced shapes and their instances in float64 (host side).

    The shapes' triangles are made later, per precision (:func:`prepare_shape`),
    or taken from a cache by their key.
    """

    shapes: list  # MeshArrays of each shape, in order of first use
    keys: list  # the shape key of each shape
    centres: np.ndarray  # (s, 3) float64: the centre of each shape's box, its origin
    shape_ranges: np.ndarray  # int64 (s, 2): first triangle, count of each shape
    rows: np.ndarray  # (3i, 4): rows of A⁻¹ with b in w, camera-relative
    shape: np.ndarray  # int32 (i,): the shape of each instance
    mat: np.ndarray  # int32 (i,)
    ids: np.ndarray  # int32 (i,): the flat document id of the instance's first face

    @classmethod
    def empty(cls) -> Instances:
        z4, zi = np.zeros((0, 4)), np.zeros(0, np.int32)
        return cls([], [], np.zeros((0, 3)), np.zeros((0, 2), np.int64), z4, zi, zi, zi)


def pack_instances(entries: list[tuple[Mesh, int, int]], shift: np.ndarray) -> Instances:
    """Pack (mesh, material index, first flat id) of every instanced mesh, in document order."""
    if not entries:
        return Instances.empty()
    keys: dict[str, int] = {}
    shapes = []
    for mesh, _, _ in entries:
        if mesh.shape_key not in keys:
            keys[mesh.shape_key] = len(shapes)
            shapes.append(mesh.arrays)
    centres = np.array([shape_centre(a) for a in shapes], np.float64).reshape(-1, 3)
    counts = np.array([len(a.kept) for a in shapes], np.int64)
    ranges = np.stack([np.cumsum(counts) - counts, counts], axis=1)
    shape = np.array([keys[m.shape_key] for m, _, _ in entries], np.int32)
    maps = np.array([_transform(m) for m, _, _ in entries], np.float64)  # (i, 3, 4)
    rows = np.empty_like(maps)
    rows[:, :, :3] = np.linalg.inv(maps[:, :, :3])
    # The shape's origin is its centre c: x = M (c + u) + t, so b = M c + t
    rows[:, :, 3] = np.einsum("nij,nj->ni", maps[:, :, :3], centres[shape]) + maps[:, :, 3] - shift
    return Instances(
        shapes, list(keys), centres, ranges, rows.reshape(-1, 4), shape,
        np.array([mat for _, mat, _ in entries], np.int32),
        np.array([flat for _, _, flat in entries], np.int32),
    )  # fmt: skip


# The centre of each shape's box, by its MeshArrays (kernels/geocache.py sets it
# from a cache entry): min/max over a million vertices is tens of milliseconds.
_CENTRES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def shape_centre(arrays) -> np.ndarray:
    """The centre of the box of a shape's vertices, float64 (3,): its origin in the kernel."""
    centre = _CENTRES.get(arrays)
    if centre is None:
        cols = np.ascontiguousarray(
            arrays.vertices.T
        )  # contiguous rows reduce several times faster
        centre = (cols.min(axis=1) + cols.max(axis=1)) / 2
        _CENTRES[arrays] = centre
    return centre


def remember_centre(arrays, centre) -> None:
    _CENTRES[arrays] = np.asarray(centre, np.float64)


def _transform(mesh: Mesh) -> np.ndarray:
    if mesh.transform is None:
        return np.hstack([np.eye(3), np.zeros((3, 1))])
    return np.array(mesh.transform, np.float64)


def affine_bounds(rows: np.ndarray, lo: np.ndarray, hi: np.ndarray, real):
    """World (lo, hi) (i, 3) of object boxes lo/hi (i, 3) under rows (A⁻¹ | b) as rounded.

    The map the kernel applies is the exact inverse of the rounded A⁻¹; its
    arithmetic in ``real`` may move a point a few ulps of the extent and of
    |b|, so the box is widened by that.
    """
    m = rows.astype(np.float64).reshape(-1, 3, 4)
    a = np.linalg.inv(m[:, :, :3])
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    c = np.einsum("nij,nj->ni", a, centre) + m[:, :, 3]
    ext = np.einsum("nij,nj->ni", np.abs(a), half)
    pad = 16 * np.finfo(real).eps * (ext + np.abs(c))
    return c - ext - pad, c + ext + pad


def _offset_links(link: np.ndarray, node_base: int, tri_base: int) -> np.ndarray:
    """A shape's BVH links moved into the shared arrays (see kernels/bvh.py's layout)."""
    out = link.astype(np.int64).copy()
    inner = out[:, 1] < 0
    out[inner, 0] += node_base
    out[inner, 1] -= node_base
    out[~inner, 0] += tri_base
    return out.astype(np.int32)


@dataclass
class DeviceInstances:
    arrays: dict  # the kernel's shape_* and instance_* arrays
    instance_ids: np.ndarray  # int32 per instance slot: its first flat id
    shape_faces: np.ndarray  # int32 per shape-triangle slot: its face number within the shape
    geometry: list = field(default_factory=list)  # per shape: where it came from (ShapeSet)


@dataclass
class PreparedShape:
    """One shape in the kernel's precision, object space about its centre, in BVH order.

    Depends only on the shape's arrays, the precision and the BVH builder, so it
    can be cached by (shape key, precision, builder version).
    """

    triangles: np.ndarray  # (3n, 4) real: v0, e1, e2 (w: unit normal)
    normals: np.ndarray  # (3n, 4) real corner normals, or (0, 4)
    order: np.ndarray  # int32 (n,): the face number (within the shape) of each slot
    boxes: np.ndarray  # (2m, 4) real: lo, hi of each node, rounded outwards
    links: np.ndarray  # int32 (m, 2): the shape's own node numbering (kernels/bvh.py)

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.triangles, self.normals, self.order, self.boxes,
                                      self.links))  # fmt: skip


def prepare_shape(arrays, centre: np.ndarray, real, *, bvh: bool = True) -> PreparedShape:
    """The shape's rows in ``real`` about ``centre`` and, with ``bvh``, its BVH (whole arrays)."""
    tris, corners = triangle_rows([Faces.shape(arrays)], centre)
    tris = tris.astype(real).reshape(-1, 3, 4)
    corners = corners.astype(real).reshape(-1, 3, 4)
    order = np.arange(len(tris), dtype=np.int32)
    boxes, links = np.zeros((0, 4), real), np.zeros((0, 2), np.int32)
    if bvh and len(tris):
        # The corners as rounded, in float64; elementwise min/max of three (n, 3)
        # arrays, several times faster than reducing (n, 3, 3) along its short axis
        v0 = tris[:, 0, :3].astype(np.float64)
        v1, v2 = v0 + tris[:, 1, :3], v0 + tris[:, 2, :3]
        lo = np.minimum(np.minimum(v0, v1), v2)
        hi = np.maximum(np.maximum(v0, v1), v2)
        tree = build_bvh(lo, hi)
        blo, bhi = outward(tree.lo, tree.hi, real)
        boxes = np.zeros((2 * len(tree.lo), 4), real)
        boxes[0::2, :3], boxes[1::2, :3] = blo, bhi
        order, links = tree.order.astype(np.int32), tree.link.astype(np.int32)
        # np.take: 4x faster than tris[order] for a million (3, 4) rows
        tris = np.take(tris, order, axis=0)
        if len(corners):
            corners = np.take(corners, order, axis=0)
    return PreparedShape(tris.reshape(-1, 4), corners.reshape(-1, 4), order, boxes, links)


@dataclass
class ShapeSet:
    """Every shape of a scene joined into the kernel's ``shape_*`` arrays.

    ``arrays`` values are numpy arrays or ready device buffers (a cache hit);
    ``geometry`` says per shape where it came from (the stats' ``geometry``).
    """

    arrays: dict  # shape_triangles, shape_normals, shape_box, shape_link
    n_normals: int
    roots: np.ndarray  # int64 (s,): each shape's root node in shape_box
    lo: np.ndarray  # (s, 3) float64: each shape's root box, as rounded
    hi: np.ndarray
    faces: np.ndarray  # int32 per shape-triangle slot: its face number in its shape
    geometry: list = field(default_factory=list)


def join_shapes(shapes: list[PreparedShape], real) -> ShapeSet:
    """The shapes in turn in shared arrays, their links moved by the nodes and faces before."""
    smooth = any(len(p.normals) for p in shapes)
    counts = [len(p.order) for p in shapes]
    nodes = [len(p.links) for p in shapes]
    tri_base = np.cumsum([0, *counts])[:-1]
    node_base = np.cumsum([0, *nodes])[:-1]
    z4 = np.zeros((0, 4), real)

    def joined(parts, empty):
        return parts[0] if len(parts) == 1 else np.concatenate(parts or [empty])

    normals = [p.normals if len(p.normals) else np.zeros_like(p.triangles) for p in shapes]
    links = [_offset_links(p.links, int(n), int(t)) if n or t else p.links
             for p, n, t in zip(shapes, node_base, tri_base, strict=True)]  # fmt: skip
    lo = np.array([p.boxes[0, :3] if len(p.boxes) else np.zeros(3) for p in shapes], np.float64)
    hi = np.array([p.boxes[1, :3] if len(p.boxes) else np.zeros(3) for p in shapes], np.float64)
    arrays = {
        "shape_triangles": joined([p.triangles for p in shapes], z4),
        "shape_normals": joined(normals, z4) if smooth else z4,
        "shape_box": joined([p.boxes for p in shapes], z4),
        "shape_link": joined(links, np.zeros((0, 2), np.int32)),
    }
    faces = joined([p.order for p in shapes], np.zeros(0, np.int32))
    return ShapeSet(arrays, sum(counts) if smooth else 0, node_base.astype(np.int64),
                    lo.reshape(-1, 3), hi.reshape(-1, 3), faces)  # fmt: skip


def device_instances(inst: Instances, real, *, bvh: bool, shapes=None) -> DeviceInstances:
    """The kernel's instance arrays in ``real``; with ``bvh``, both levels of BVH.

    ``shapes(inst, real, bvh) -> ShapeSet`` supplies the prepared shapes (a
    cache); without it they are prepared here.
    """
    if shapes is not None:
        joined = shapes(inst, real, bvh)
    else:
        prepared = [prepare_shape(a, c, real, bvh=bvh)
                    for a, c in zip(inst.shapes, inst.centres, strict=True)]  # fmt: skip
        joined = join_shapes(prepared, real)
    rows = inst.rows.astype(real).reshape(-1, 3, 4)
    n = len(inst.shape)
    roots = joined.roots if bvh else np.zeros(len(inst.shape_ranges), np.int64)
    arrays = {**joined.arrays, "instance_box": np.zeros((0, 4), real),
              "instance_link": np.zeros((0, 2), np.int32)}  # fmt: skip
    ids, shape, mat = inst.ids, inst.shape, inst.mat
    if bvh and n:
        lo, hi = affine_bounds(rows.reshape(-1, 4), joined.lo[shape], joined.hi[shape], real)
        tree = build_bvh(lo, hi)
        blo, bhi = outward(tree.lo, tree.hi, real)
        top = np.zeros((2 * len(tree.lo), 4), real)
        top[0::2, :3], top[1::2, :3] = blo, bhi
        arrays["instance_box"], arrays["instance_link"] = top, tree.link
        rows, ids, shape, mat = (
            rows[tree.order],
            ids[tree.order],
            shape[tree.order],
            mat[tree.order],
        )
    info = np.zeros((n, 4), np.int32)
    if n:
        info[:, 0] = roots[shape]
        info[:, 1] = mat
        info[:, 2:] = inst.shape_ranges[shape]
    arrays.update(
        n_shape_normals=joined.n_normals, instances=rows.reshape(-1, 4), instance_info=info,
        n_instances=n,
    )  # fmt: skip
    return DeviceInstances(arrays, ids, joined.faces, joined.geometry)
