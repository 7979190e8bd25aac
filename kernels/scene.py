"""The scene document, version 1 (``shared/spec/scene.md``), as typed models.

A scene is parsed once, here, into frozen pydantic models with explicit
defaults; everything downstream (the OpenCL host code, the float64 reference,
the service) reads these models and never the raw JSON.  Every error names
the field by its JSON path, e.g. ``objects[3].radius: must be > 0``.

Use :func:`parse_scene` for untrusted input (bytes, str or an already decoded
object); it raises :class:`SceneError` with the list of field errors.
"""

from __future__ import annotations

import gc
import json
import math
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Annotated, Any, Literal

from pydantic import (
    BeforeValidator,
    Field,
    SerializerFunctionWrapHandler,
    Strict,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_serializer,
    model_validator,
)
from pydantic_core import PydanticCustomError

from kernels.animation import FrameRange, Track, check_animation, check_tracks
from kernels.scene_errors import FieldError, PathError, SceneError, errors_of, shown
from kernels.scene_objects import Mesh, Plane, SceneObject, Sphere, Transform, Triangle
from kernels.scene_types import (
    PARALLEL_EPS,
    RGB,
    Model,
    Name,
    Real,
    Vec3,
    cross,
    integer,
    norm,
    sub,
    whole_number,
)

__all__ = [
    "Camera",
    "DirectionalLight",
    "FieldError",
    "FrameRange",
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
    "Track",
    "Transform",
    "Triangle",
    "check_limits",
    "parse_scene",
    "presets",
    "scene_json_schema",
]

# ---------------------------------------------------------------------------
# Camera, lights, materials


class Camera(Model):
    position: Vec3
    look_at: Vec3
    up: Vec3 = (0.0, 1.0, 0.0)
    fov_y: Annotated[Real, Field(gt=0, lt=180)] = 45.0
    width: integer(ge=1)
    height: integer(ge=1)

    @model_validator(mode="after")
    def _check_frame(self) -> Camera:
        forward = sub(self.look_at, self.position)
        if norm(forward) == 0.0:
            raise PathError("look_at", "must differ from camera.position")
        if norm(self.up) == 0.0:
            raise PathError("up", "must be non-zero")
        if norm(cross(forward, self.up)) <= PARALLEL_EPS * norm(forward) * norm(self.up):
            raise PathError("up", "must not be parallel to look_at - position")
        return self


class PointLight(Model):
    type: Literal["point"]
    position: Vec3
    color: RGB = (1.0, 1.0, 1.0)
    intensity: Annotated[Real, Field(ge=0)] = 1.0


class DirectionalLight(Model):
    type: Literal["directional"]
    direction: Vec3
    """The way the light travels (from the light into the scene)."""
    color: RGB = (1.0, 1.0, 1.0)
    intensity: Annotated[Real, Field(ge=0)] = 1.0

    @field_validator("direction")
    @classmethod
    def _nonzero(cls, v):
        if norm(v) == 0.0:
            raise ValueError("must be non-zero")
        return v


Light = Annotated[PointLight | DirectionalLight, Field(discriminator="type")]


class Material(Model):
    ambient: RGB
    diffuse: RGB
    specular: RGB
    shininess: Annotated[Real, Field(ge=0)]
    reflectivity: Annotated[Real, Field(ge=0, le=1)] = 0.0


# ---------------------------------------------------------------------------
# Render settings and the document


# The squares k² for k = 1 … 16: the schema lists them, as no JSON Schema keyword
# states "a perfect square".
_SQUARES = [k * k for k in range(1, 17)]


class RenderSettings(Model):
    samples_per_pixel: integer(ge=1, le=256, json_schema_extra={"enum": _SQUARES}) = 1
    max_depth: integer(ge=0, le=16) = 0
    shadows: Annotated[bool, Strict()] = False
    precision: Literal["fp32", "fp64"] = "fp32"
    # error estimate (kernels/error_estimate.py): the share of pixels beyond 2/255
    # tolerated (None: any), and whether the service estimates at all
    max_error: Annotated[Real, Field(ge=0, le=1)] | None = None
    error_estimate: Annotated[bool, Strict()] = True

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

    @model_serializer(mode="wrap")
    def _drop_defaults(self, handler: SerializerFunctionWrapHandler) -> dict:
        """Without an error budget or opt-out, the settings dump as before."""
        out = handler(self)
        if out.get("max_error") is None:
            out.pop("max_error", None)
        if out.get("error_estimate") is True:
            out.pop("error_estimate", None)
        return out


class Output(Model):
    format: Literal["png", "exr", "tiff", "jpg"] = "png"


def _version_int(v: Any) -> Any:
    whole = whole_number(v)
    if isinstance(whole, bool) or not isinstance(whole, int):
        raise PydanticCustomError("version", f"must be the integer 1, got {shown(v)}")
    return whole


def _exact_names(schema: dict) -> None:
    """State the material-name rule for every key: pydantic writes a dict's key pattern
    as ``patternProperties``, which lets a key that does not match through unchecked,
    while the parser refuses it."""
    for pattern, value in schema.pop("patternProperties", {}).items():  # the one key rule
        schema["propertyNames"] = {**schema.get("propertyNames", {}), "pattern": pattern}
        schema["additionalProperties"] = value


class Scene(Model):
    version: Annotated[Literal[1], BeforeValidator(_version_int)]
    camera: Camera
    background: RGB = (0.0, 0.0, 0.0)
    ambient_light: RGB = (1.0, 1.0, 1.0)
    lights: list[Light] = []
    materials: Annotated[dict[Name, Material], Field(json_schema_extra=_exact_names)] = {}
    objects: list[SceneObject]
    render: RenderSettings = RenderSettings()
    output: Output = Output()
    # Animation (scene.md Revision 2; kernels/animation.py): a still scene has neither.
    frames: FrameRange | None = None
    animate: list[Track] = []

    @model_serializer(mode="wrap")
    def _drop_still(self, handler: SerializerFunctionWrapHandler) -> dict:
        """A still scene dumps as before Revision 2: no ``frames``, no ``animate``."""
        out = handler(self)
        if out.get("frames") is None:
            out.pop("frames", None)
        if not out.get("animate"):
            out.pop("animate", None)
        return out

    @model_validator(mode="after")
    def _check_tracks(self) -> Scene:
        check_tracks(self)
        return self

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
    # Animation: each frame is also held to the limits above, as a still scene.
    max_frames: int = 10_000
    max_animation_pixel_samples: int = 1 << 35  # frames × width × height × spp, all frames
    max_tracks: int = 64  # entries of animate


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a valid JSON number: every number must be finite")


def _decode(data: bytes | str) -> Any:
    # Decoding a big mesh creates millions of lists, each of which triggers the
    # cyclic garbage collector's passes over everything alive; JSON makes no
    # cycles, so pausing it is safe and halves the decode of a 72 MiB mesh.
    paused = gc.isenabled()
    gc.disable()
    try:
        return json.loads(data, parse_constant=_refuse_constant)
    except ValueError as exc:  # json.JSONDecodeError is a ValueError
        raise SceneError([FieldError("", f"the body is not valid JSON: {exc}")]) from None
    except RecursionError:  # nested deeper than the interpreter's stack: no scene is
        raise SceneError([FieldError("", "the JSON nests arrays or objects too deeply")]) from None
    finally:
        if paused:
            gc.enable()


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
    check_animation(scene, limits)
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
