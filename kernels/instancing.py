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
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from kernels.bvh import build_bvh, outward
from kernels.faces import Faces, triangle_rows
from kernels.scene import Mesh, Scene

__all__ = ["DeviceInstances", "Instances", "device_instances", "instanced_keys", "pack_instances"]


def instanced_keys(scene: Scene) -> set[str]:
    """The shape keys that two or more meshes of ``scene`` share."""
    counts = Counter(o.shape_key for o in scene.objects if isinstance(o, Mesh))
    return {key for key, n in counts.items() if n > 1}


@dataclass
class Instances:
    """The instanced shapes and their instances in float64 (host side)."""

    shape_triangles: np.ndarray  # (3n, 4) object space, every shape's triangles in turn
    shape_normals: np.ndarray  # (3n, 4) corner normals, or (0, 4) when no shape has them
    shape_ranges: np.ndarray  # int64 (s, 2): first triangle, count of each shape
    rows: np.ndarray  # (3i, 4): rows of A⁻¹ with b in w, camera-relative
    shape: np.ndarray  # int32 (i,): the shape of each instance
    mat: np.ndarray  # int32 (i,)
    ids: np.ndarray  # int32 (i,): the flat document id of the instance's first face

    @classmethod
    def empty(cls) -> Instances:
        z4, zi = np.zeros((0, 4)), np.zeros(0, np.int32)
        return cls(z4, z4, np.zeros((0, 2), np.int64), z4, zi, zi, zi)


def pack_instances(entries: list[tuple[Mesh, int, int]], shift: np.ndarray) -> Instances:
    """Pack (mesh, material index, first flat id) of every instanced mesh, in document order."""
    if not entries:
        return Instances.empty()
    keys: dict[str, int] = {}
    shapes: list[Faces] = []
    for mesh, _, _ in entries:
        if mesh.shape_key not in keys:
            keys[mesh.shape_key] = len(shapes)
            shapes.append(Faces.shape(mesh.arrays))
    tris, corners = triangle_rows(shapes, np.zeros(3))
    counts = np.array([f.count for f in shapes], np.int64)
    ranges = np.stack([np.cumsum(counts) - counts, counts], axis=1)
    maps = np.array([_transform(m) for m, _, _ in entries], np.float64)  # (i, 3, 4)
    rows = np.empty_like(maps)
    rows[:, :, :3] = np.linalg.inv(maps[:, :, :3])
    rows[:, :, 3] = maps[:, :, 3] - shift
    return Instances(
        tris, corners, ranges, rows.reshape(-1, 4),
        np.array([keys[m.shape_key] for m, _, _ in entries], np.int32),
        np.array([mat for _, mat, _ in entries], np.int32),
        np.array([flat for _, _, flat in entries], np.int32),
    )  # fmt: skip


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


@dataclass
class DeviceInstances:
    arrays: dict  # the kernel's shape_* and instance_* arrays
    instance_ids: np.ndarray  # int32 per instance slot: its first flat id
    shape_faces: np.ndarray  # int32 per shape-triangle slot: its face number within the shape


def _offset_links(link: np.ndarray, node_base: int, tri_base: int) -> np.ndarray:
    """A shape's BVH links moved into the shared arrays (see kernels/bvh.py's layout)."""
    out = link.astype(np.int64).copy()
    inner = out[:, 1] < 0
    out[inner, 0] += node_base
    out[inner, 1] -= node_base
    out[~inner, 0] += tri_base
    return out.astype(np.int32)


def _shape_bvhs(inst: Instances, tris: np.ndarray, real):
    """Per shape a BVH over its triangles: (order, boxes, links, roots, shape boxes)."""
    order, boxes, links, roots, s_lo, s_hi = [], [], [], [], [], []
    nodes = 0
    for first, count in inst.shape_ranges:
        v = tris[first : first + count, :, :3].astype(np.float64)
        v[:, 1] += v[:, 0]
        v[:, 2] += v[:, 0]
        tree = build_bvh(v.min(axis=1), v.max(axis=1))
        blo, bhi = outward(tree.lo, tree.hi, real)
        b = np.zeros((2 * len(tree.lo), 4), real)
        b[0::2, :3], b[1::2, :3] = blo, bhi
        order.append(first + tree.order)
        boxes.append(b)
        links.append(_offset_links(tree.link, nodes, first))
        roots.append(nodes)
        s_lo.append(blo[0].astype(np.float64))
        s_hi.append(bhi[0].astype(np.float64))
        nodes += len(tree.lo)
    return (np.concatenate(order), np.concatenate(boxes), np.concatenate(links),
            np.array(roots), np.array(s_lo), np.array(s_hi))  # fmt: skip


def device_instances(inst: Instances, real, *, bvh: bool) -> DeviceInstances:
    """The kernel's instance arrays in ``real``; with ``bvh``, both levels of BVH."""
    tris = inst.shape_triangles.astype(real).reshape(-1, 3, 4)
    corners = inst.shape_normals.astype(real).reshape(-1, 3, 4)
    rows = inst.rows.astype(real).reshape(-1, 3, 4)
    faces = np.concatenate([np.arange(c, dtype=np.int32) for c in inst.shape_ranges[:, 1]] or
                           [np.zeros(0, np.int32)])  # fmt: skip
    n = len(inst.shape)
    roots = np.zeros(len(inst.shape_ranges), np.int64)
    arrays = {"shape_box": np.zeros((0, 4), real), "shape_link": np.zeros((0, 2), np.int32),
              "instance_box": np.zeros((0, 4), real),
              "instance_link": np.zeros((0, 2), np.int32)}  # fmt: skip
    ids, shape, mat = inst.ids, inst.shape, inst.mat
    if bvh and n:
        order, boxes, links, roots, s_lo, s_hi = _shape_bvhs(inst, tris, real)
        tris, faces = tris[order], faces[order]
        if len(corners):
            corners = corners[order]
        arrays["shape_box"], arrays["shape_link"] = boxes, links
        lo, hi = affine_bounds(rows.reshape(-1, 4), s_lo[shape], s_hi[shape], real)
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
        shape_triangles=tris.reshape(-1, 4), shape_normals=corners.reshape(-1, 4),
        n_shape_normals=len(corners), instances=rows.reshape(-1, 4), instance_info=info,
        n_instances=n,
    )  # fmt: skip
    return DeviceInstances(arrays, ids, faces)
