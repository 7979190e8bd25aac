"""Triangle faces gathered into the kernel's rows, whole arrays at a time.

A :class:`Faces` is one mesh's (or triangle's) vertices and kept faces,
component-major; :func:`triangle_rows` turns a list of them into the
kernel's ``triangles`` rows (v0, e1, e2, the unit normal in w) and, where
any has vertex normals, its corner-normal rows.  The only Python loop runs
over the objects, never over faces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kernels.scene import Mesh, Triangle
from kernels.scene_arrays import MeshArrays

__all__ = ["Faces", "triangle_rows"]


def _columns(transform, points: np.ndarray, *, normals: bool = False) -> np.ndarray:
    """(3, V): points (V, 3) under M·p + t, or normals under (M⁻¹)ᵀ made unit per vertex.

    The same maps as ``apply_transform`` and ``normal_transform`` (and
    Mesh.normal_array()'s normalisation), as one (3, 3) @ (3, V) product on
    the transposed points: several times faster than (V, 3) @ (3, 3).
    """
    cols = np.ascontiguousarray(points.T)
    if transform is not None:
        a = np.array(transform, np.float64)
        cols = np.linalg.inv(a[:, :3]).T @ cols if normals else a[:, :3] @ cols + a[:, 3:]
    if normals:
        cols = cols / np.sqrt(np.einsum("ij,ij->j", cols, cols))
    return cols


@dataclass
class Faces:
    """One mesh's (or triangle's) faces, component-major for contiguous gathers."""

    world: np.ndarray  # float64 (3, V): the vertices (after the transform, if any)
    index: np.ndarray  # int64 (3, k): corner j of each kept face, in face order
    normals: np.ndarray | None  # float64 (3, V): unit vertex normals, or None

    @property
    def count(self) -> int:
        return self.index.shape[1]

    @classmethod
    def of(cls, obj: Mesh | Triangle) -> Faces:
        """The object's faces in world space: vertices transformed, normals by (M⁻¹)ᵀ."""
        if isinstance(obj, Triangle):
            return cls(obj.world_vertices().T.copy(), np.arange(3)[:, None], None)
        arr = obj.arrays
        normals = None
        if arr.normals is not None:
            normals = _columns(obj.transform, arr.normals, normals=True)
        return cls(_columns(obj.transform, arr.vertices),
                   np.ascontiguousarray(arr.kept_faces().T), normals)  # fmt: skip

    @classmethod
    def shape(cls, arr: MeshArrays) -> Faces:
        """A shape's faces in its own (object) space, for instancing."""
        normals = None if arr.normals is None else _columns(None, arr.normals, normals=True)
        return cls(_columns(None, arr.vertices),
                   np.ascontiguousarray(arr.kept_faces().T), normals)  # fmt: skip


def triangle_rows(faces: list[Faces], shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(triangles (3n, 4), corner normals (3n, 4) or (0, 4)) in the kernel's layout.

    Rows per triangle: (v0 - shift, n.x), (e1, n.y), (e2, n.z) with n the
    unit normal of cross(e1, e2); corner rows (unit normal at v0, v1, v2;
    w 1), or all 0 for a face without vertex normals.
    """
    if not faces:
        return np.zeros((0, 4)), np.zeros((0, 4))
    # Component-major [column][row v0, e1, e2][triangle] arrays: every gather
    # and product runs on contiguous rows (the (n, 3) columns of row-major
    # arrays are strided and several times slower); one transposing copy at
    # the end makes the kernel's layout.
    total = sum(f.count for f in faces)
    smooth = any(f.normals is not None for f in faces)
    cols = np.empty((4, 3, total))
    corners = np.zeros((4, 3, total if smooth else 0))
    start = 0
    for f in faces:  # per object, not per face
        end = start + f.count
        for j in range(3):
            # mode="clip" skips numpy's buffering; the indices are already checked
            np.take(f.world, f.index[j], axis=1, out=cols[:3, j, start:end], mode="clip")
            if f.normals is not None:
                np.take(f.normals, f.index[j], axis=1, out=corners[:3, j, start:end], mode="clip")
                corners[3, j, start:end] = 1.0
        start = end
    v0, e1, e2 = cols[:3, 0], cols[:3, 1], cols[:3, 2]
    e1 -= v0
    e2 -= v0
    v0 -= shift[:, None]
    n = cols[3]  # the unit normal cross(e1, e2), in the w column of the three rows
    np.subtract(e1[1] * e2[2], e1[2] * e2[1], out=n[0])
    np.subtract(e1[2] * e2[0], e1[0] * e2[2], out=n[1])
    np.subtract(e1[0] * e2[1], e1[1] * e2[0], out=n[2])
    n /= np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])

    def rows(a):  # [column][row][triangle] -> (3 triangles, 4)
        return np.ascontiguousarray(a.transpose(2, 1, 0)).reshape(-1, 4)

    return rows(cols), rows(corners)
