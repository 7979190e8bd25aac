"""Array-native checks of a mesh's numbers (``vertices``, ``faces``, ``normals``).

A mesh of a million faces must not cost a Python call per vertex: a JSON list
of lists is turned into one numpy array in C (``np.array``) and checked with
whole-array operations.  Only when that fast path sees something wrong (a
ragged row, a string, a boolean, a non-finite number) is the list run through
the strict per-item pydantic check, whose only purpose is to name the first
bad item by its path (``vertices[7][2]: must be a number``).

The shape, once valid, is summarised by :class:`MeshArrays`: the arrays in
object space, the faces that survive the degenerate-face filter and a stable
*shape key* that instances of one shape share.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from itertools import chain
from typing import Any

import numpy as np
from pydantic import TypeAdapter, ValidationError

from kernels.scene_errors import PathError, format_loc, message_of
from kernels.scene_types import PARALLEL_EPS, Int, Real

__all__ = [
    "PARALLEL_EPS",
    "SINGULAR_EPS",
    "MeshArrays",
    "apply_transform",
    "check_transform",
    "degenerate_mask",
    "index_array",
    "normal_transform",
    "vector_array",
]

SINGULAR_EPS = 1e-12
"""A transform's 3 × 3 part M counts as singular when
|det M| <= SINGULAR_EPS · |m₀| |m₁| |m₂| (its rows' norms).  By Hadamard's
inequality the ratio lies in [0, 1], is 1 for any rotation or axis-aligned
scale, whatever the scale, and falls to 0 as the rows approach a plane: a
scale-free test of how far M is from flattening space."""

# Indices beyond ±2**62 are clamped to it: out of range either way, and within int64.
_BIG_INDEX = 1 << 62


@cache
def _strict_rows(kind: str) -> TypeAdapter:
    item = Real if kind == "real" else Int
    return TypeAdapter(list[tuple[item, item, item]])


def _fast_rows(v: Any, kind: str) -> np.ndarray | None:
    """A JSON list of 3-number rows as an (n, 3) array, or None when it is anything else.

    Every pass runs in C (``map``, ``set``, ``np.fromiter``): no Python
    bytecode per number.  The type check refuses booleans (which numpy would
    read as 0 and 1), strings and nested lists; faces that hold a float go
    through :func:`_whole_rows`.
    """
    if type(v) is not list or not v:
        return None
    if not set(map(type, v)) <= {list, tuple} or set(map(len, v)) != {3}:
        return None
    types = set(map(type, chain.from_iterable(v)))
    if not types <= {float, int}:
        return None
    if kind == "int" and float in types:
        return _whole_rows(v)
    dtype = np.float64 if kind == "real" else np.int64
    try:
        a = np.fromiter(chain.from_iterable(v), dtype, 3 * len(v)).reshape(-1, 3)
    except OverflowError:  # an int beyond int64 or float64
        return None
    if kind == "real" and not np.isfinite(a).all():
        return None
    return a


def _whole_rows(v: list) -> np.ndarray | None:
    """Faces that hold floats as int64 when every float is whole (``2.0``, as
    :data:`~kernels.scene_types.Int` takes it), else None (the slow path names the first).

    Read through float64, which is exact for every index below 2**53; a larger one is
    out of range for any mesh, and is clamped like the slow path's big integers.
    """
    try:
        a = np.fromiter(chain.from_iterable(v), np.float64, 3 * len(v)).reshape(-1, 3)
    except OverflowError:  # an int beyond float64
        return None
    if not (np.isfinite(a).all() and (a == np.trunc(a)).all()):
        return None
    big = float(_BIG_INDEX)
    return np.clip(a, -big, big).astype(np.int64)


def _slow_errors(v: Any, kind: str, what: str) -> PathError | None:
    """The first bad items of ``v`` by path, from the strict per-item check."""
    if not isinstance(v, (list, tuple)):
        return PathError("", f"must be a list of {what}")
    for i, row in enumerate(v):
        if not isinstance(row, (list, tuple, np.ndarray)) or len(row) != 3:
            got = (
                f"{len(row)} items" if isinstance(row, (list, tuple, np.ndarray)) else "not a list"
            )
            return PathError(f"[{i}]", f"must be a list of 3 {what}, got {got}")
    try:
        _strict_rows(kind).validate_python(v)
    except ValidationError as exc:
        items = [(format_loc(e["loc"]), message_of(e)) for e in exc.errors()[:10]]
        return PathError(items)
    return None


def _rows(v: Any, kind: str, what: str) -> np.ndarray:
    """``v`` as an (n, 3) array (float64 for "real", int64 for "int"), or a PathError."""
    dtype = np.float64 if kind == "real" else np.int64
    kinds = "fiu" if kind == "real" else "iu"
    if isinstance(v, np.ndarray):
        if v.ndim == 2 and v.shape[1] == 3 and v.dtype.kind in kinds:
            a = v.astype(dtype)
            if kind == "int" or np.isfinite(a).all():
                return a
        v = v.tolist()
    if isinstance(v, (list, tuple)) and len(v) == 0:
        return np.zeros((0, 3), dtype)
    a = _fast_rows(v, kind)
    if a is not None:
        return a
    error = _slow_errors(v, kind, what)
    if error is not None:
        raise error
    # Valid but outside numpy's fast path (ints beyond int64): clamp indices,
    # which the range check then refuses by position.
    if kind == "int":
        big = _BIG_INDEX
        return np.array([[max(-big, min(big, int(x))) for x in row] for row in v], np.int64)
    try:
        return np.array(v, np.float64)
    except OverflowError:
        raise PathError("", "holds a number beyond the float64 range (about 1.8e308)") from None


def vector_array(v: Any) -> np.ndarray:
    """A list of vec3 (vertices, normals) as a read-only float64 (n, 3) array."""
    a = np.ascontiguousarray(_rows(v, "real", "numbers"))
    a.flags.writeable = False
    return a


def index_array(v: Any) -> np.ndarray:
    """A list of faces (3 integer indices each) as a read-only int64 (m, 3) array."""
    a = np.ascontiguousarray(_rows(v, "int", "vertex indices"))
    a.flags.writeable = False
    return a


def first_bad_index(faces: np.ndarray, n: int) -> tuple[int, int] | None:
    """(face, corner) of the first index outside 0 ≤ index < n, or None."""
    bad = (faces < 0) | (faces >= n)
    if not bad.any():
        return None
    flat = int(np.argmax(bad.ravel()))
    return divmod(flat, 3)


def degenerate_mask(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """True for each face whose vertices are collinear or repeated (the relative test above)."""
    if len(faces) == 0:
        return np.zeros(0, bool)
    # Component-major (3, m) arrays: every gather and product below runs on
    # contiguous memory (row-major (m, 3) columns are strided and much slower).
    cols = np.ascontiguousarray(vertices.T)
    index = np.ascontiguousarray(faces.T)
    # np.take, not cols[:, index[j]]: numpy's fancy indexing is 4-6x slower here
    v0 = np.take(cols, index[0], axis=1)
    e1 = np.take(cols, index[1], axis=1) - v0
    e2 = np.take(cols, index[2], axis=1) - v0
    cross = np.stack(
        [
            e1[1] * e2[2] - e1[2] * e2[1],
            e1[2] * e2[0] - e1[0] * e2[2],
            e1[0] * e2[1] - e1[1] * e2[0],
        ]
    )
    n1 = np.sqrt(np.einsum("ij,ij->j", e1, e1))
    n2 = np.sqrt(np.einsum("ij,ij->j", e2, e2))
    area = np.sqrt(np.einsum("ij,ij->j", cross, cross))
    return (area <= PARALLEL_EPS * n1 * n2) | (n1 == 0.0)


# ---------------------------------------------------------------------------
# Transforms


def check_transform(rows: tuple) -> tuple:
    """Refuse a 3 × 4 affine map whose 3 × 3 part is singular (see SINGULAR_EPS)."""
    m = np.array(rows, np.float64)[:, :3]
    peak = np.abs(m).max(axis=1, keepdims=True)
    ratio = 0.0
    if np.all(peak > 0):
        # Rows scaled to unit length first (via their largest entry, so that no
        # square overflows): the ratio is then the determinant of the unit rows.
        unit = m / peak
        unit /= np.linalg.norm(unit, axis=1, keepdims=True)
        ratio = abs(float(np.linalg.det(unit)))
    if not ratio > SINGULAR_EPS:
        raise ValueError(
            "must be invertible: |det M| / (product of its rows' lengths) is "
            f"{ratio:.3g}, must exceed {SINGULAR_EPS:g} (a zero scale, or rows in one plane, "
            "flattens the object)"
        )
    return rows


def apply_transform(transform: tuple | None, points: np.ndarray) -> np.ndarray:
    """Points (n, 3) mapped by p → M·p + t; the points themselves without a transform."""
    if transform is None:
        return points
    a = np.array(transform, np.float64)
    return points @ a[:, :3].T + a[:, 3]


def normal_transform(transform: tuple | None, normals: np.ndarray) -> np.ndarray:
    """Normals (n, 3) mapped by n → (M⁻¹)ᵀ·n, not normalised (a row vector nᵀ M⁻¹)."""
    if transform is None:
        return normals
    m = np.array(transform, np.float64)[:, :3]
    return normals @ np.linalg.inv(m)


# ---------------------------------------------------------------------------
# A validated shape


@dataclass(frozen=True, eq=False)
class MeshArrays:
    """A mesh's arrays in object space (untransformed), all read-only.

    ``faces`` are every face as written (the limits count them); ``kept`` the
    indices of the non-degenerate ones, in face order.  ``key`` is the shape
    key: the asset's content hash, or a hash of the inline arrays, equal for
    every mesh that names the same shape.
    """

    vertices: np.ndarray  # float64 (n, 3)
    faces: np.ndarray  # int64 (m, 3)
    normals: np.ndarray | None  # float64 (n, 3), non-zero rows
    kept: np.ndarray  # int64 (k,), indices into faces
    key: str

    @classmethod
    def build(
        cls, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None, key: str = ""
    ) -> MeshArrays:
        """Arrays already checked for shape, range and finiteness; ``key`` "" hashes them."""
        kept = np.flatnonzero(~degenerate_mask(vertices, faces))
        if not key:
            key = shape_key(vertices, faces, normals)
        for a in (vertices, faces, normals, kept):
            if a is not None:
                a.flags.writeable = False
        return cls(vertices, faces, normals, kept, key)

    def kept_faces(self) -> np.ndarray:
        """int64 (k, 3): the non-degenerate faces, in face order."""
        return np.take(self.faces, self.kept, axis=0)


def shape_key(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None) -> str:
    """``inline:<sha256>`` of the arrays in a fixed dtype and byte order."""
    import hashlib  # here: loading OpenSSL's hashes is wasted on scenes without meshes

    h = hashlib.sha256()
    h.update(np.ascontiguousarray(vertices, "<f8").tobytes())
    h.update(b"|faces|")
    h.update(np.ascontiguousarray(faces, "<i8").tobytes())
    if normals is not None:
        h.update(b"|normals|")
        h.update(np.ascontiguousarray(normals, "<f8").tobytes())
    return "inline:" + h.hexdigest()
