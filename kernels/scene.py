"""The scene document, version 1 (``shared/spec/scene.md``), as typed models.

A scene is parsed once, here, into frozen pydantic models with explicit
defaults; everything downstream (the OpenCL host code, the float64 reference,
the service) reads these models and never the raw JSON.  Every error names
the field by its JSON path, e.g. ``objects[3].radius: must be > 0``.

Use :func:`parse_scene` for untrusted input (bytes, str or an already decoded
object); it raises :class:`SceneError` with the list of field errors.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    PrivateAttr,
    Strict,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic.json_schema import WithJsonSchema
from pydantic_core import PydanticCustomError

from kernels.scene_arrays import (
    PARALLEL_EPS,
    MeshArrays,
    apply_transform,
    check_transform,
    first_bad_index,
    index_array,
    normal_transform,
    vector_array,
)
from kernels.scene_errors import FieldError, PathError, SceneError, errors_of, shown

__all__ = [
    "Camera",
    "DirectionalLight",
    "FieldError",
    "Material",
    "Mesh",
    "Output",
    "Plane",
    "PointLight",
    "RenderSettings",
    "Scene",
    "SceneError",
    "SceneLimits",
    "Sphere",
    "Transform",
    "Triangle",
    "check_limits",
    "parse_scene",
    "presets",
    "scene_json_schema",
]

# ---------------------------------------------------------------------------
# Scalar and vector types

Real = Annotated[float, Strict(), Field(allow_inf_nan=False)]
"""A finite JSON number (ints accepted, strings and booleans refused)."""

Int = Annotated[int, Strict()]
"""A JSON integer: ``1.0``, ``1.5``, ``"2"`` and ``true`` are all refused."""


def _triple(what: str):
    """Refuse anything but a list of exactly 3 items with one error at the list itself."""

    def check(v: Any) -> Any:
        # Any sized sequence (a list from JSON; a tuple or numpy array from Python code).
        sized = hasattr(v, "__len__") and not isinstance(v, (str, bytes, dict))
        if not sized or len(v) != 3:
            got = f"{len(v)} items" if sized else _json_type(v)
            raise PydanticCustomError("triple", f"must be a list of 3 {what}, got {got}")
        return v

    return BeforeValidator(check)


def _json_type(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, (int, float)):
        return "a number"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, dict):
        return "an object"
    return type(v).__name__


Vec3 = Annotated[tuple[Real, Real, Real], _triple("numbers")]
_Channel = Annotated[Real, Field(ge=0)]
RGB = Annotated[tuple[_Channel, _Channel, _Channel], _triple("numbers (r, g, b)")]
Name = Annotated[str, Strict(), Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]


def _norm(v: tuple[float, float, float]) -> float:
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def _sub(a, b) -> tuple[float, float, float]:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _cross(a, b) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


# Relative tolerance below which two directions count as parallel and a
# triangle as degenerate (|a x b| <= _PARALLEL_EPS * |a| |b|).
_PARALLEL_EPS = PARALLEL_EPS


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# ---------------------------------------------------------------------------
# Camera, lights, materials


class Camera(_Model):
    position: Vec3
    look_at: Vec3
    up: Vec3 = (0.0, 1.0, 0.0)
    fov_y: Annotated[Real, Field(gt=0, lt=180)] = 45.0
    width: Annotated[Int, Field(ge=1)]
    height: Annotated[Int, Field(ge=1)]

    @model_validator(mode="after")
    def _check_frame(self) -> Camera:
        forward = _sub(self.look_at, self.position)
        if _norm(forward) == 0.0:
            raise PathError("look_at", "must differ from camera.position")
        if _norm(self.up) == 0.0:
            raise PathError("up", "must be non-zero")
        if _norm(_cross(forward, self.up)) <= _PARALLEL_EPS * _norm(forward) * _norm(self.up):
            raise PathError("up", "must not be parallel to look_at - position")
        return self


class PointLight(_Model):
    type: Literal["point"]
    position: Vec3
    color: RGB = (1.0, 1.0, 1.0)
    intensity: Annotated[Real, Field(ge=0)] = 1.0


class DirectionalLight(_Model):
    type: Literal["directional"]
    direction: Vec3
    """The way the light travels (from the light into the scene)."""
    color: RGB = (1.0, 1.0, 1.0)
    intensity: Annotated[Real, Field(ge=0)] = 1.0

    @field_validator("direction")
    @classmethod
    def _nonzero(cls, v):
        if _norm(v) == 0.0:
            raise ValueError("must be non-zero")
        return v


Light = Annotated[PointLight | DirectionalLight, Field(discriminator="type")]


class Material(_Model):
    ambient: RGB
    diffuse: RGB
    specular: RGB
    shininess: Annotated[Real, Field(ge=0)]
    reflectivity: Annotated[Real, Field(ge=0, le=1)] = 0.0


# ---------------------------------------------------------------------------
# Objects


def _rows_of_4(v: Any) -> Any:
    sized = hasattr(v, "__len__") and not isinstance(v, (str, bytes, dict))
    if not sized or len(v) != 4:
        got = f"{len(v)} items" if sized else _json_type(v)
        raise PydanticCustomError("quad", f"must be a row of 4 numbers [a, b, c, t], got {got}")
    return v


_Row = Annotated[tuple[Real, Real, Real, Real], BeforeValidator(_rows_of_4)]
Transform = Annotated[
    tuple[_Row, _Row, _Row],
    _triple("rows of 4 numbers (a 3 × 4 row-major affine matrix)"),
    AfterValidator(check_transform),
]
"""An affine map [[a, b, c, tx], [d, e, f, ty], [g, h, i, tz]]: p → M·p + t, M invertible."""


class Sphere(_Model):
    """A sphere; under ``transform`` its image, an ellipsoid when the scale is not uniform."""

    type: Literal["sphere"]
    center: Vec3
    radius: Annotated[Real, Field(gt=0)]
    material: Name
    transform: Transform | None = None


class Plane(_Model):
    type: Literal["plane"]
    point: Vec3
    normal: Vec3
    material: Name

    @field_validator("normal")
    @classmethod
    def _nonzero(cls, v):
        if _norm(v) == 0.0:
            raise ValueError("must be non-zero")
        return v


def _degenerate(v0, v1, v2) -> bool:
    e1, e2 = _sub(v1, v0), _sub(v2, v0)
    return _norm(_cross(e1, e2)) <= _PARALLEL_EPS * _norm(e1) * _norm(e2) or _norm(e1) == 0.0


def _finite_image(transform, points: np.ndarray) -> None:
    """Refuse a transform that sends a vertex to a non-finite coordinate (overflow)."""
    if transform is not None and not np.isfinite(apply_transform(transform, points)).all():
        raise PathError("transform", "maps a vertex to a coordinate beyond the float64 range")


class Triangle(_Model):
    type: Literal["triangle"]
    vertices: Annotated[tuple[Vec3, Vec3, Vec3], _triple("vertices")]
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


def _array_schema(what: str, item: dict) -> WithJsonSchema:
    return WithJsonSchema(
        {
            "type": "array",
            "description": what,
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
    _array_schema("a list of vec3, read into a float64 array", _NUMBER),
]
Indices = Annotated[
    Any,
    PlainValidator(index_array),
    PlainSerializer(_as_list),
    _array_schema("a list of faces, each 3 vertex indices (0-based)", {"type": "integer"}),
]
AssetId = Annotated[
    str,
    Strict(),
    Field(pattern=r"^sha256:[0-9a-f]{64}$", description="content hash of an uploaded mesh file"),
]
MESH_SUFFIXES = (".ply", ".obj", ".gltf", ".glb")
MeshPath = Annotated[
    str,
    Strict(),
    Field(
        max_length=255,
        pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*(/[A-Za-z0-9_][A-Za-z0-9_.\-]*)*$",
        description="a path relative to the scene file's folder: no leading /, no .. or hidden parts",
    ),
]


class Mesh(_Model):
    """An indexed triangle mesh, inline or from a file.  Zero-area faces are dropped.

    Exactly one source: ``vertices`` + ``faces`` (+ optional ``normals``), ``asset``
    or ``file``.  A file or asset mesh has no arrays until
    :func:`kernels.meshio.resolve_meshes` reads it (:attr:`resolved` says so).
    """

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
                f"the mesh's {source} has not been read: call kernels.meshio.resolve_meshes first"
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
        return world[arr.faces[arr.kept]]

    def normal_array(self) -> np.ndarray | None:
        """Per-corner vertex normals (k, 3, 3) of the kept faces, transformed and unit, or None."""
        arr = self.arrays
        if arr.normals is None:
            return None
        n = normal_transform(self.transform, arr.normals)
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
        return n[arr.faces[arr.kept]]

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


# ---------------------------------------------------------------------------
# Render settings and the document


class RenderSettings(_Model):
    samples_per_pixel: Annotated[Int, Field(ge=1, le=256)] = 1
    max_depth: Annotated[Int, Field(ge=0, le=16)] = 0
    shadows: Annotated[bool, Strict()] = False
    precision: Literal["fp32", "fp64"] = "fp32"

    @field_validator("samples_per_pixel")
    @classmethod
    def _perfect_square(cls, v: int) -> int:
        k = math.isqrt(v)
        if k * k != v:
            raise ValueError(f"must be a perfect square k² (1, 4, 9, …, 256), got {v}")
        return v

    @property
    def grid(self) -> int:
        """k, the side of the regular k × k sample grid."""
        return math.isqrt(self.samples_per_pixel)


class Output(_Model):
    format: Literal["png", "exr", "tiff", "jpg"] = "png"


def _version_int(v: Any) -> Any:
    if isinstance(v, bool) or not isinstance(v, int):
        raise PydanticCustomError("version", f"must be the integer 1, got {shown(v)}")
    return v


class Scene(_Model):
    version: Annotated[Literal[1], BeforeValidator(_version_int)]
    camera: Camera
    background: RGB = (0.0, 0.0, 0.0)
    ambient_light: RGB = (1.0, 1.0, 1.0)
    lights: list[Light] = []
    materials: dict[Name, Material] = {}
    objects: list[SceneObject]
    render: RenderSettings = RenderSettings()
    output: Output = Output()

    @model_validator(mode="after")
    def _check_materials(self) -> Scene:
        table = presets()
        unknown = [
            (f"objects[{i}].material", obj.material)
            for i, obj in enumerate(self.objects)
            if obj.material not in self.materials and obj.material not in table
        ]
        if unknown:
            own = ", ".join(sorted(self.materials)) or "none"
            raise PathError(
                [
                    (
                        path,
                        f"unknown material {name!r}: name one of the scene's materials ({own}) "
                        f"or a preset ({', '.join(table)})",
                    )
                    for path, name in unknown
                ]
            )
        return self

    def material(self, name: str) -> Material:
        """The material called ``name``: the scene's own entry wins over a preset."""
        if name in self.materials:
            return self.materials[name]
        return presets()[name]

    @property
    def pixel_samples(self) -> int:
        return self.camera.width * self.camera.height * self.render.samples_per_pixel

    def shapes(self) -> dict[str, Mesh]:
        """One mesh per shape key (instances of a shape share one entry), in document order."""
        out: dict[str, Mesh] = {}
        for obj in self.objects:
            if isinstance(obj, Mesh):
                out.setdefault(obj.shape_key, obj)
        return out

    @property
    def primitive_count(self) -> int:
        """Spheres, planes and triangles, plus each shape's faces as written, counted once.

        A file or asset mesh not yet read counts 0 faces; the resolver checks again.
        """
        simple = sum(1 for o in self.objects if not isinstance(o, Mesh))
        return simple + sum(len(m.arrays.faces) for m in self.shapes().values() if m.resolved)

    @property
    def vertex_count(self) -> int:
        """Each shape's vertices counted once (file or asset meshes once read)."""
        return sum(len(m.arrays.vertices) for m in self.shapes().values() if m.resolved)


# ---------------------------------------------------------------------------
# Presets


@cache
def presets() -> dict[str, Material]:
    """The classic OpenGL material table (``materials.json``), reflectivity 0."""
    raw = json.loads(resources.files("kernels").joinpath("materials.json").read_text())
    return {name: Material(**m) for name, m in raw["materials"].items()}


# ---------------------------------------------------------------------------
# Parsing and errors


@dataclass(frozen=True)
class SceneLimits:
    """Sizes a scene may reach; the service passes its own settings.

    Meshes that share a shape key (instances) count their faces and vertices
    once: they share one copy of the shape.
    """

    max_pixel_samples: int = 1 << 27  # width × height × samples_per_pixel (4K at 16 spp)
    max_primitives: int = 20_000_000  # spheres + planes + triangles + each shape's faces
    max_vertices: int = 20_000_000  # each shape's vertices
    max_image_side: int = 16384  # camera.width and camera.height each
    max_lights: int = 64
    max_materials: int = 1024


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a valid JSON number: every number must be finite")


def _decode(data: bytes | str) -> Any:
    try:
        return json.loads(data, parse_constant=_refuse_constant)
    except ValueError as exc:  # json.JSONDecodeError is a ValueError
        raise SceneError([FieldError("", f"the body is not valid JSON: {exc}")]) from None


_SCENE = TypeAdapter(Scene)


def parse_scene(data: bytes | str | dict | Any, limits: SceneLimits | None = None) -> Scene:
    """Parse and validate an untrusted scene document.

    Raises :class:`SceneError` listing every bad field by its JSON path.
    """
    if isinstance(data, (bytes, bytearray, str)):
        data = _decode(data)
    if not isinstance(data, dict):
        raise SceneError([FieldError("", "a scene must be a JSON object")])
    try:
        scene = _SCENE.validate_python(data)
    except ValidationError as exc:
        raise SceneError(errors_of(exc)) from None
    check_limits(scene, limits or SceneLimits())
    return scene


def check_limits(scene: Scene, limits: SceneLimits) -> None:
    """Refuse a valid scene that exceeds ``limits``, naming the field and the limit."""
    errors = [*_image_errors(scene, limits)]
    if scene.primitive_count > limits.max_primitives:
        errors.append(
            FieldError(
                "objects",
                f"{scene.primitive_count} primitives (mesh faces counted, each shape once) exceed "
                f"the limit of {limits.max_primitives} (max_primitives)",
            )
        )
    if scene.vertex_count > limits.max_vertices:
        errors.append(
            FieldError(
                "objects",
                f"{scene.vertex_count} mesh vertices (each shape once) exceed the limit of "
                f"{limits.max_vertices} (max_vertices)",
            )
        )
    counted = (
        ("lights", scene.lights, limits.max_lights),
        ("materials", scene.materials, limits.max_materials),
    )
    for name, items, limit in counted:
        if len(items) > limit:
            errors.append(
                FieldError(name, f"{len(items)} {name} exceed the limit of {limit} (max_{name})")
            )
    if errors:
        raise SceneError(errors)


def _image_errors(scene: Scene, limits: SceneLimits) -> list[FieldError]:
    errors = []
    if scene.pixel_samples > limits.max_pixel_samples:
        errors.append(
            FieldError(
                "camera.width",
                f"width × height × samples_per_pixel = {scene.pixel_samples} exceeds the "
                f"limit of {limits.max_pixel_samples} (max_pixel_samples): lower the "
                "resolution or the samples",
            )
        )
    for side in ("width", "height"):
        value = getattr(scene.camera, side)
        if value > limits.max_image_side:
            errors.append(
                FieldError(
                    f"camera.{side}",
                    f"{value} exceeds the limit of {limits.max_image_side} pixels a side "
                    "(max_image_side): render at most that, or in parts",
                )
            )
    return errors


def scene_json_schema() -> dict:
    """The JSON Schema (draft 2020-12) of the scene document."""
    schema = _SCENE.json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "Brass scene document, version 1"
    return schema
