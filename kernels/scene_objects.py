"""The objects of a scene: spheres, planes, triangles and meshes (inline or from files)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    PrivateAttr,
    SerializerFunctionWrapHandler,
    Strict,
    field_validator,
    model_serializer,
    model_validator,
)
from pydantic.json_schema import WithJsonSchema

from kernels.scene_arrays import (
    MeshArrays,
    apply_transform,
    check_transform,
    first_bad_index,
    index_array,
    normal_transform,
    vector_array,
)
from kernels.scene_errors import PathError
from kernels.scene_types import (
    PARALLEL_EPS,
    Model,
    Name,
    Real,
    Vec3,
    cross,
    exactly,
    norm,
    sub,
    triple,
)

# ---------------------------------------------------------------------------
# Objects


_Row = Annotated[tuple[Real, Real, Real, Real], exactly(4, "a row of 4 numbers [a, b, c, t]")]
Transform = Annotated[
    tuple[_Row, _Row, _Row],
    triple("rows of 4 numbers (a 3 × 4 row-major affine matrix)"),
    AfterValidator(check_transform),
]
"""An affine map [[a, b, c, tx], [d, e, f, ty], [g, h, i, tz]]: p → M·p + t, M invertible."""


class _Optional(Model):
    """An object whose Revision 2 fields are left out of a dump when unset.

    A scene without them then dumps exactly as before Revision 2, and every
    dump is valid against the JSON schema (which has no nulls).
    """

    @model_serializer(mode="wrap")
    def _drop_unset(self, handler: SerializerFunctionWrapHandler) -> dict:
        return {k: v for k, v in handler(self).items() if v is not None}


class Sphere(_Optional):
    """A sphere; under ``transform`` its image, an ellipsoid when the scale is not uniform."""

    type: Literal["sphere"]
    center: Vec3
    radius: Annotated[Real, Field(gt=0)]
    material: Name
    transform: Transform | None = None


class Plane(Model):
    type: Literal["plane"]
    point: Vec3
    normal: Vec3
    material: Name

    @field_validator("normal")
    @classmethod
    def _nonzero(cls, v):
        if norm(v) == 0.0:
            raise ValueError("must be non-zero")
        return v


def _degenerate(v0, v1, v2) -> bool:
    e1, e2 = sub(v1, v0), sub(v2, v0)
    return norm(cross(e1, e2)) <= PARALLEL_EPS * norm(e1) * norm(e2) or norm(e1) == 0.0


def _finite_image(transform, points: np.ndarray) -> None:
    """Refuse a transform that sends a vertex to a non-finite coordinate (overflow)."""
    if transform is None:
        return
    with np.errstate(over="ignore", invalid="ignore"):
        image = apply_transform(transform, points)
    if not np.isfinite(image).all():
        raise PathError("transform", "maps a vertex to a coordinate beyond the float64 range")


class Triangle(_Optional):
    type: Literal["triangle"]
    vertices: Annotated[tuple[Vec3, Vec3, Vec3], triple("vertices")]
    material: Name
    transform: Transform | None = None

    @field_validator("vertices")
    @classmethod
    def _non_degenerate(cls, v):
        if _degenerate(*v):
            raise ValueError("triangle is degenerate (its vertices are collinear or repeated)")
        return v

    @model_validator(mode="after")
    def _check_image(self) -> Triangle:
        _finite_image(self.transform, np.array(self.vertices, np.float64))
        return self

    def world_vertices(self) -> np.ndarray:
        """The three vertices (3, 3) in float64 after ``transform``."""
        return apply_transform(self.transform, np.array(self.vertices, np.float64))


def _array_schema(what: str, item: dict, min_items: int) -> WithJsonSchema:
    return WithJsonSchema(
        {
            "type": "array",
            "description": what,
            "minItems": min_items,
            "items": {"type": "array", "items": item, "minItems": 3, "maxItems": 3},
        }
    )


def _as_list(a: np.ndarray | None) -> list | None:
    return None if a is None else a.tolist()


_NUMBER = {"type": "number"}
Vectors = Annotated[
    Any,
    PlainValidator(vector_array),
    PlainSerializer(_as_list),
    # At least 3: a mesh has 3 vertices or more, and normals one per vertex.
    _array_schema("a list of vec3, read into a float64 array", _NUMBER, 3),
]
Indices = Annotated[
    Any,
    PlainValidator(index_array),
    PlainSerializer(_as_list),
    _array_schema("a list of faces, each 3 vertex indices (0-based)", {"type": "integer"}, 1),
]
AssetId = Annotated[
    str,
    Strict(),
    Field(pattern=r"^sha256:[0-9a-f]{64}$", description="content hash of an uploaded mesh file"),
]
MESH_SUFFIXES = (".ply", ".obj", ".gltf", ".glb")
# The suffix rule for the schema, in any case as the parser's check (_check_source).
_SUFFIX_PATTERN = (
    r"\.(" + "|".join("".join(f"[{c}{c.upper()}]" for c in s[1:]) for s in MESH_SUFFIXES) + ")$"
)
MeshPath = Annotated[
    str,
    Strict(),
    Field(
        max_length=255,
        pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*(/[A-Za-z0-9_][A-Za-z0-9_.\-]*)*$",
        description="a path relative to the scene file's folder: no leading /, no .. or "
        f"hidden parts, ending in {', '.join(MESH_SUFFIXES)}",
        json_schema_extra={"allOf": [{"pattern": _SUFFIX_PATTERN}]},
    ),
]


def _given(name: str) -> dict:
    return {"required": [name], "properties": {name: {"not": {"type": "null"}}}}


def _only(source: dict, *others: dict) -> dict:
    return {**source, "not": {"anyOf": list(others)}}


_INLINE_PARTS = [{"required": [name]} for name in ("vertices", "faces", "normals")]
# The parser's one-source rule (_check_source) in JSON Schema: vertices + faces (normals
# optional), or asset, or file, where a field set to null counts as absent.
_ONE_SOURCE = {
    "anyOf": [
        _only({"required": ["vertices", "faces"]}, _given("asset"), _given("file")),
        _only(_given("asset"), *_INLINE_PARTS, _given("file")),
        _only(_given("file"), *_INLINE_PARTS, _given("asset")),
    ]
}


class Mesh(_Optional):
    """An indexed triangle mesh, inline or from a file.  Zero-area faces are dropped.

    Exactly one source: ``vertices`` + ``faces`` (+ optional ``normals``), ``asset``
    or ``file``.  A file or asset mesh has no arrays until
    :func:`kernels.meshresolve.resolve_meshes` reads it (:attr:`resolved` says so).
    """

    model_config = ConfigDict(json_schema_extra=_ONE_SOURCE)

    type: Literal["mesh"]
    vertices: Vectors = None
    faces: Indices = None
    normals: Vectors = None
    asset: AssetId | None = None
    file: MeshPath | None = None
    transform: Transform | None = None
    material: Name

    _arrays: MeshArrays | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _check_arrays(self) -> Mesh:
        _check_source(self)
        if self.vertices is None:
            return self
        n, m = len(self.vertices), len(self.faces)
        if n < 3:
            raise PathError("vertices", f"must have at least 3 items, got {n}")
        if m < 1:
            raise PathError("faces", "must have at least 1 items")
        bad = first_bad_index(self.faces, n)
        if bad is not None:
            i, j = bad
            index = int(self.faces[i, j])
            raise PathError(f"faces[{i}][{j}]", f"index {index} is out of range (0 ≤ index < {n})")
        if self.normals is not None:
            _check_normals(self.normals, n)
        _finite_image(self.transform, self.vertices)
        self._arrays = MeshArrays.build(self.vertices, self.faces, self.normals)
        return self

    def _identity(self) -> tuple:
        # The arrays compare through their hash (numpy arrays have no truth value).
        return (self.shape_key, self.asset, self.file, self.transform, self.material)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Mesh):
            return NotImplemented
        return self._identity() == other._identity()

    def __hash__(self) -> int:
        return hash(self._identity())

    def with_arrays(self, arrays: MeshArrays) -> Mesh:
        """This file or asset mesh with the arrays read from its file (already checked)."""
        if arrays.normals is not None and not np.isfinite(arrays.normals).all():
            raise ValueError("normals must be finite")
        _finite_image(self.transform, arrays.vertices)
        mesh = self.model_copy()
        mesh._arrays = arrays
        return mesh

    @property
    def resolved(self) -> bool:
        return self._arrays is not None

    @property
    def arrays(self) -> MeshArrays:
        """The shape in object space; raises for a file or asset mesh not yet read."""
        if self._arrays is None:
            source = f"file {self.file!r}" if self.file else f"asset {self.asset}"
            raise ValueError(
                f"the mesh's {source} has not been read: call kernels.meshresolve.resolve_meshes first"
            )
        return self._arrays

    @property
    def shape_key(self) -> str:
        """Equal for meshes of one shape (instances): the asset id or a hash of the arrays."""
        if self._arrays is None:
            return self.asset or f"file:{self.file}"
        return self._arrays.key

    def triangle_array(self) -> np.ndarray:
        """Non-degenerate faces as float64 (k, 3 vertices, 3) after ``transform``, in face order."""
        arr = self.arrays
        world = apply_transform(self.transform, arr.vertices)
        # np.take: the same row gather as world[faces], 2-4x faster (docs/benchmarks.md,
        # "Row gathers with np.take")
        return np.take(world, arr.kept_faces(), axis=0)

    def normal_array(self) -> np.ndarray | None:
        """Per-corner vertex normals (k, 3, 3) of the kept faces, transformed and unit, or None."""
        arr = self.arrays
        if arr.normals is None:
            return None
        n = normal_transform(self.transform, arr.normals)
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
        return np.take(n, arr.kept_faces(), axis=0)

    def triangles(self) -> list[tuple[Vec3, Vec3, Vec3]]:
        """The non-degenerate faces as vertex triples (tuples), as ``triangle_array()``.

        Kept for callers that want plain tuples; array code should use
        :meth:`triangle_array`, which has no per-face Python work.
        """
        return [tuple(map(tuple, t)) for t in self.triangle_array().tolist()]


def _check_source(mesh: Mesh) -> None:
    inline = mesh.vertices is not None or mesh.faces is not None
    sources = [name for name, on in (("asset", mesh.asset), ("file", mesh.file)) if on]
    if inline:
        sources.insert(0, "vertices")
    if len(sources) > 1:
        raise PathError(
            sources[1],
            f"a mesh takes one source: {' or '.join(sources)} given; keep vertices + faces, "
            "asset or file",
        )
    if not sources:
        raise PathError(
            "vertices", "is required (or give faces with it, or name an asset or a file instead)"
        )
    if inline and (mesh.vertices is None or mesh.faces is None):
        missing = "faces" if mesh.faces is None else "vertices"
        raise PathError(
            missing, "is required with " + ("vertices" if missing == "faces" else "faces")
        )
    if not inline and mesh.normals is not None:
        raise PathError(
            "normals", "only goes with inline vertices: a file's normals come from the file"
        )
    if mesh.file and not mesh.file.lower().endswith(MESH_SUFFIXES):
        raise PathError("file", f"must end in one of {', '.join(MESH_SUFFIXES)}")


def _check_normals(normals: np.ndarray, n: int) -> None:
    if len(normals) != n:
        raise PathError("normals", f"has {len(normals)} vectors: give one per vertex ({n})")
    zero = ~np.any(normals != 0.0, axis=1)
    if zero.any():
        i = int(np.argmax(zero))
        raise PathError(f"normals[{i}]", "must be non-zero (a vertex normal gives a direction)")


SceneObject = Annotated[Sphere | Plane | Triangle | Mesh, Field(discriminator="type")]
