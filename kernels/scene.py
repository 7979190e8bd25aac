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

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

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
    "Triangle",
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
_PARALLEL_EPS = 1e-12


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
            raise _PathError("look_at", "must differ from camera.position")
        if _norm(self.up) == 0.0:
            raise _PathError("up", "must be non-zero")
        if _norm(_cross(forward, self.up)) <= _PARALLEL_EPS * _norm(forward) * _norm(self.up):
            raise _PathError("up", "must not be parallel to look_at - position")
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


class Sphere(_Model):
    type: Literal["sphere"]
    center: Vec3
    radius: Annotated[Real, Field(gt=0)]
    material: Name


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


class Triangle(_Model):
    type: Literal["triangle"]
    vertices: Annotated[tuple[Vec3, Vec3, Vec3], _triple("vertices")]
    material: Name

    @field_validator("vertices")
    @classmethod
    def _non_degenerate(cls, v):
        if _degenerate(*v):
            raise ValueError("triangle is degenerate (its vertices are collinear or repeated)")
        return v


class Mesh(_Model):
    """An indexed triangle mesh.  Zero-area faces are dropped (they are invisible)."""

    type: Literal["mesh"]
    vertices: Annotated[list[Vec3], Field(min_length=3)]
    faces: Annotated[
        list[Annotated[tuple[Int, Int, Int], _triple("vertex indices")]], Field(min_length=1)
    ]
    material: Name

    @model_validator(mode="after")
    def _check_faces(self) -> Mesh:
        n = len(self.vertices)
        for i, face in enumerate(self.faces):
            for j, index in enumerate(face):
                if not 0 <= index < n:
                    raise _PathError(
                        f"faces[{i}][{j}]", f"index {index} is out of range (0 ≤ index < {n})"
                    )
        return self

    def triangles(self) -> list[tuple[Vec3, Vec3, Vec3]]:
        """The mesh's non-degenerate faces as vertex triples."""
        vs = self.vertices
        tris = [(vs[a], vs[b], vs[c]) for a, b, c in self.faces]
        return [t for t in tris if not _degenerate(*t)]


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
        raise PydanticCustomError("version", f"must be the integer 1, got {_shown(v)}")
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
            raise _PathError(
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

    @property
    def primitive_count(self) -> int:
        """Spheres, planes and triangles, each mesh face counted."""
        return sum(len(o.faces) if isinstance(o, Mesh) else 1 for o in self.objects)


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
class FieldError:
    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}" if self.path else self.message


class SceneError(ValueError):
    """A scene document that breaks the contract; ``errors`` names each field."""

    def __init__(self, errors: list[FieldError]):
        self.errors = errors
        super().__init__("; ".join(str(e) for e in errors))


class _PathError(ValueError):
    """Raised inside a model validator to name sub-fields relative to the model.

    ``_PathError(path, message)`` names one field; ``_PathError([(path, message), ...])``
    several, so that every bad field is reported at once.
    """

    def __init__(self, path: str | list[tuple[str, str]], message: str = ""):
        self.items = [(path, message)] if isinstance(path, str) else list(path)
        super().__init__("; ".join(f"{p}: {m}" for p, m in self.items))


@dataclass(frozen=True)
class SceneLimits:
    """Sizes a scene may reach; the service passes its own settings."""

    max_pixel_samples: int = 1 << 27  # width × height × samples_per_pixel (4K at 16 spp)
    max_primitives: int = 100_000  # spheres + planes + triangles + mesh faces
    max_lights: int = 64
    max_materials: int = 1024


_TAGS = {"sphere", "plane", "triangle", "mesh", "point", "directional"}


def _format_loc(loc: tuple) -> str:
    out = ""
    prev_int = False
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
            prev_int = True
            continue
        # Drop the discriminator segment pydantic inserts after a list index.
        if prev_int and part in _TAGS:
            prev_int = False
            continue
        prev_int = False
        if part.startswith("function-") or part.endswith("]"):
            continue
        out += f".{part}" if out else part
    return out


_TYPE_MESSAGES = {
    "int_type": "must be an integer, written without a decimal point or exponent",
    "float_type": "must be a number",
    "bool_type": "must be true or false",
    "string_type": "must be a string",
    "list_type": "must be a list",
    "tuple_type": "must be a list",
    "dict_type": "must be an object",
    "model_type": "must be an object",
    "model_attributes_type": "must be an object",
    "finite_number": "must be a finite number (NaN, Infinity and overflows such as 1e999 are refused)",
}


def _shown(v: Any) -> str:
    """A short JSON rendering of a bad input for an error message."""
    try:
        text = json.dumps(v, allow_nan=True, default=str)
    except (TypeError, ValueError):
        text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


_UNION_TAGS = {
    "objects": "'sphere', 'plane', 'triangle' or 'mesh'",
    "lights": "'point' or 'directional'",
}


def _message(err: dict) -> str:
    kind, ctx = err["type"], err.get("ctx") or {}
    if kind in _TYPE_MESSAGES:
        return f"{_TYPE_MESSAGES[kind]}, got {_shown(err.get('input'))}"
    if kind == "missing":
        return "is required"
    if kind == "extra_forbidden":
        return "is not a field of the scene document (unknown fields are refused)"
    if kind == "greater_than":
        return f"must be > {ctx['gt']:g}"
    if kind == "greater_than_equal":
        return f"must be ≥ {ctx['ge']:g}"
    if kind == "less_than":
        return f"must be < {ctx['lt']:g}"
    if kind == "less_than_equal":
        return f"must be ≤ {ctx['le']:g}"
    if kind == "literal_error":
        return f"must be {ctx.get('expected')}"
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        tags = _UNION_TAGS.get(err["loc"][0] if err["loc"] else "", "")
        got = f", got {ctx['tag']!r}" if kind == "union_tag_invalid" and "tag" in ctx else ""
        return f"needs a 'type' field: one of {tags}{got}"
    if kind == "string_pattern_mismatch":
        return "a material name is 1 to 64 characters from A-Z a-z 0-9 _ . -"
    if kind in ("string_too_short", "string_too_long"):
        return "a material name is 1 to 64 characters from A-Z a-z 0-9 _ . -"
    if kind == "too_short":
        return f"must have at least {ctx.get('min_length')} items"
    if kind == "too_long":
        return f"must have at most {ctx.get('max_length')} items"
    if kind == "value_error":
        return str(ctx.get("error", err["msg"]))
    return err["msg"]


def _errors_of(exc: ValidationError) -> list[FieldError]:
    errors = []
    for err in exc.errors():
        path = _format_loc(err["loc"])
        error = (err.get("ctx") or {}).get("error")
        if isinstance(error, _PathError):
            for rel, message in error.items:
                errors.append(FieldError(f"{path}.{rel}" if path else rel, message))
        else:
            errors.append(FieldError(path, _message(err)))
    return errors


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a valid JSON number: every number must be finite")


def _decode(data: bytes | str) -> Any:
    try:
        return json.loads(data, parse_constant=_refuse_constant)
    except ValueError as exc:  # json.JSONDecodeError is a ValueError
        raise SceneError([FieldError("", f"the body is not valid JSON: {exc}")]) from None
    except RecursionError:  # nested deeper than the interpreter's stack: no scene is
        raise SceneError([FieldError("", "the JSON nests arrays or objects too deeply")]) from None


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
        raise SceneError(_errors_of(exc)) from None
    check_limits(scene, limits or SceneLimits())
    return scene


def check_limits(scene: Scene, limits: SceneLimits) -> None:
    """Refuse a valid scene that exceeds ``limits``, naming the field and the limit."""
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
    if scene.primitive_count > limits.max_primitives:
        errors.append(
            FieldError(
                "objects",
                f"{scene.primitive_count} primitives (mesh faces counted) exceed the limit "
                f"of {limits.max_primitives} (max_primitives)",
            )
        )
    if len(scene.lights) > limits.max_lights:
        errors.append(
            FieldError(
                "lights",
                f"{len(scene.lights)} lights exceed the limit of {limits.max_lights} (max_lights)",
            )
        )
    if len(scene.materials) > limits.max_materials:
        errors.append(
            FieldError(
                "materials",
                f"{len(scene.materials)} materials exceed the limit of {limits.max_materials} "
                "(max_materials)",
            )
        )
    if errors:
        raise SceneError(errors)


def scene_json_schema() -> dict:
    """The JSON Schema (draft 2020-12) of the scene document."""
    schema = _SCENE.json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["title"] = "Brass scene document, version 1"
    return schema
