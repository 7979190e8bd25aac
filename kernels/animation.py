"""Animation: ``frames`` and ``animate`` tracks (``shared/spec/scene.md``, Revision 2).

A track names one field by its error path (``objects[2].transform``) and gives keys
``[[frame, value], …]`` sorted by frame. The scene of frame f is the document with
each animated field set to the linear interpolation of its two neighbouring keys,
element by element, clamped to the first and last key outside them.

Three layers, each used by the next:

* :class:`FrameRange` and :class:`Track` are the document's models; :func:`check_tracks`
  (run by the ``Scene`` model) refuses a path that names no animatable field, keys
  out of order and values of the wrong shape, each at its JSON path.
* :func:`interpolate` computes a track's values at many frames at once (numpy).
* :func:`scene_for_frame` builds one frame's scene: it re-validates only the models
  an animated field belongs to, with the pydantic models of a still scene, so a frame
  is accepted exactly when the equivalent still document would be. A mesh is never
  re-parsed: its arrays are shared and only its ``transform`` changes.
  :func:`check_animation` (run by ``parse_scene``) validates every frame: numpy
  screens over all frames, and the same models for the frames they flag
  (:mod:`kernels.animation_check`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
from pydantic import Field, PlainValidator, Strict, TypeAdapter, ValidationError, model_validator
from pydantic.json_schema import WithJsonSchema
from pydantic_core import PydanticCustomError

from kernels.scene_arrays import check_transform
from kernels.scene_errors import FieldError, PathError, SceneError, errors_of, format_loc, join_path
from kernels.scene_objects import Mesh
from kernels.scene_types import RGB, Model, integer, json_type

if TYPE_CHECKING:
    from kernels.scene import Scene, SceneLimits

__all__ = [
    "FrameRange",
    "Track",
    "animatable_fields",
    "check_animation",
    "check_tracks",
    "frame_numbers",
    "interpolate",
    "scene_for_frame",
    "without_tracks",
]

MAX_FRAME = 999_999_999
"""The largest frame number: nine digits, exact in float64, and a sane file name."""

NUMBER, VEC3, TRANSFORM = (), (3,), (3, 4)
_SHAPE_NAMES = {
    NUMBER: "a number",
    VEC3: "a vec3 (a list of 3 numbers)",
    TRANSFORM: "a transform (3 rows of 4 numbers)",
}

# The fields a track may animate, per kind of thing: every number, vec3/rgb and
# transform of the document except the integers and switches (image size, render
# settings), which would change what is rendered rather than where.
_FIELDS: dict[str, dict[str, tuple]] = {
    "camera": {"position": VEC3, "look_at": VEC3, "up": VEC3, "fov_y": NUMBER},
    "scene": {"background": VEC3, "ambient_light": VEC3},
    "point": {"position": VEC3, "color": VEC3, "intensity": NUMBER},
    "directional": {"direction": VEC3, "color": VEC3, "intensity": NUMBER},
    "material": {
        "ambient": VEC3,
        "diffuse": VEC3,
        "specular": VEC3,
        "shininess": NUMBER,
        "reflectivity": NUMBER,
    },
    "sphere": {"center": VEC3, "radius": NUMBER, "transform": TRANSFORM},
    "plane": {"point": VEC3, "normal": VEC3},
    "triangle": {"transform": TRANSFORM},
    "mesh": {"transform": TRANSFORM},
}


def animatable_fields() -> dict[str, dict[str, str]]:
    """{kind: {field: "a number" | "a vec3 …" | "a transform …"}}: what a path may name."""
    return {k: {f: _SHAPE_NAMES[s] for f, s in fs.items()} for k, fs in _FIELDS.items()}


# ---------------------------------------------------------------------------
# The document's models

_FrameNumber = integer(ge=0, le=MAX_FRAME)


class FrameRange(Model):
    """``"frames": {"start": s, "end": e, "step": 1}``: frames s, s + step, … up to e."""

    start: _FrameNumber
    end: _FrameNumber
    step: integer(ge=1, le=MAX_FRAME) = 1

    @model_validator(mode="after")
    def _ordered(self) -> FrameRange:
        if self.end < self.start:
            raise PathError("end", f"must be ≥ frames.start ({self.start}), got {self.end}")
        return self

    @property
    def count(self) -> int:
        return (self.end - self.start) // self.step + 1

    def numbers(self) -> list[int]:
        """The frame numbers, in order (``count`` of them)."""
        return list(range(self.start, self.end + 1, self.step))


def _key_value(v: Any) -> Any:
    """A key's value as a float, a 3-tuple or 3 rows of 4: the shape is checked per path."""
    if type(v) in (int, float):
        return _finite(float(v))
    rows = v if isinstance(v, (list, tuple)) else None
    if rows is not None and len(rows) == 3 and all(type(x) in (int, float) for x in rows):
        return tuple(_finite(float(x)) for x in rows)
    if (
        rows is not None
        and len(rows) == 3
        and all(isinstance(r, (list, tuple)) and len(r) == 4 for r in rows)
        and all(type(x) in (int, float) for r in rows for x in r)
    ):
        return tuple(tuple(_finite(float(x)) for x in r) for r in rows)
    got = f"a list of {len(v)} items" if rows is not None else json_type(v)
    raise PydanticCustomError(
        "key_value",
        f"must be a number, a vec3 (3 numbers) or a transform (3 rows of 4 numbers), got {got}",
    )


def _finite(x: float) -> float:
    if not math.isfinite(x):  # the message of every other number field (message_of)
        raise PydanticCustomError("finite_number", "must be a finite number")
    return x


_NUM = {"type": "number"}
_VALUE_SCHEMA = {
    "anyOf": [
        _NUM,
        {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3},
        {
            "type": "array",
            "items": {"type": "array", "items": _NUM, "minItems": 4, "maxItems": 4},
            "minItems": 3,
            "maxItems": 3,
        },
    ],
    "description": "the field's value at this frame: the kind of the field the path names",
}
KeyValue = Annotated[Any, PlainValidator(_key_value), WithJsonSchema(_VALUE_SCHEMA)]
# Key frames may lie outside frames (a track may start before the first frame).
_KeyFrame = integer(ge=-MAX_FRAME, le=MAX_FRAME)
_FRAME_SCHEMA = {"type": "integer", "minimum": -MAX_FRAME, "maximum": MAX_FRAME}
Key = Annotated[
    tuple[_KeyFrame, KeyValue],
    WithJsonSchema(
        {
            "type": "array",
            "prefixItems": [_FRAME_SCHEMA, _VALUE_SCHEMA],
            "minItems": 2,
            "maxItems": 2,
            "description": "[frame, value]",
        }
    ),
]


class Track(Model):
    """One animated field: ``{"path": "objects[2].transform", "keys": [[frame, value], …]}``."""

    path: Annotated[str, Strict(), Field(min_length=1, max_length=200)]
    keys: Annotated[list[Key], Field(min_length=1)]

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(key frames (K,) float64, values (K, n) float64, each value flattened)."""
        frames = np.array([k[0] for k in self.keys], np.float64)
        values = np.array([k[1] for k in self.keys], np.float64).reshape(len(self.keys), -1)
        return frames, values


# ---------------------------------------------------------------------------
# What a path names


@dataclass(frozen=True)
class Target:
    """The field a track animates: ``group`` is the model it belongs to
    (``("camera",)``, ``("objects", 2)``, ``("lights", 0)``, ``("materials", name)``,
    ``("background",)``), ``field`` its name there (None for a top-level field)."""

    path: str
    group: tuple
    field: str | None
    shape: tuple


_CAMERA = re.compile(r"camera\.(\w+)")
_LISTED = re.compile(r"(objects|lights)\[(\d+)\]\.(\w+)")
_MATERIAL = re.compile(r"materials\.(.+)\.(\w+)")


def resolve_path(scene: Scene, path: str) -> Target:
    """The animatable field ``path`` names in ``scene``; ValueError saying what to write."""
    if path in _FIELDS["scene"]:
        return Target(path, (path,), None, VEC3)
    if m := _CAMERA.fullmatch(path):
        return _target(path, ("camera",), "camera", m.group(1), "camera")
    if m := _LISTED.fullmatch(path):
        name, index, field = m.group(1), int(m.group(2)), m.group(3)
        items = getattr(scene, name)
        if f"{name}[{index}].{field}" != path:  # one spelling per field: no leading zeros
            raise ValueError(f"write the index without leading zeros: {name}[{index}].{field}")
        if index >= len(items):
            raise ValueError(f"{name}[{index}] does not exist: the scene has {len(items)} {name}")
        kind = items[index].type
        return _target(path, (name, index), kind, field, f"{name}[{index}] (a {kind})")
    if m := _MATERIAL.fullmatch(path):
        name, field = m.group(1), m.group(2)
        if name not in scene.materials:
            raise ValueError(
                f"the scene defines no material {name!r}: animate one of its own materials "
                "(a preset must be copied into materials first)"
            )
        return _target(path, ("materials", name), "material", field, f"materials.{name}")
    raise ValueError(
        "must name an animatable field by its JSON path: camera.position, camera.fov_y, "
        "background, lights[0].intensity, materials.NAME.diffuse, objects[2].transform, …"
    )


def _target(path: str, group: tuple, kind: str, field: str, what: str) -> Target:
    fields = _FIELDS[kind]
    if field not in fields:
        raise ValueError(
            f"{what} has no animatable field {field!r}: animate one of {', '.join(fields)}"
        )
    return Target(path, group, field, fields[field])


def _shape(value: Any) -> tuple:
    if isinstance(value, float):
        return NUMBER
    return TRANSFORM if isinstance(value[0], tuple) else VEC3


def check_tracks(scene: Scene) -> None:
    """Refuse tracks the document cannot have (raises :class:`PathError`, paths from
    the scene's root): a bad path, a path animated twice, keys not in increasing
    frame order, a value not of the field's kind, and tracks without ``frames``."""
    if scene.animate and scene.frames is None:
        raise PathError(
            "animate",
            'needs frames to animate over: add "frames": {"start": 1, "end": N} to the scene',
        )
    errors: list[tuple[str, str]] = []
    seen: dict[str, int] = {}
    for i, track in enumerate(scene.animate):
        at = f"animate[{i}]"
        try:
            target = resolve_path(scene, track.path)
        except ValueError as exc:
            errors.append((f"{at}.path", str(exc)))
            continue
        if track.path in seen:
            message = f"{track.path} is animated by animate[{seen[track.path]}] already"
            errors.append((f"{at}.path", message + ": one track a field"))
            continue
        seen[track.path] = i
        errors.extend(_key_errors(at, track, target))
    if errors:
        raise PathError(errors)


def _key_errors(at: str, track: Track, target: Target) -> Iterable[tuple[str, str]]:
    for j, (frame, value) in enumerate(track.keys):
        if j and frame <= track.keys[j - 1][0]:
            yield (
                f"{at}.keys[{j}][0]",
                f"frame {frame} does not come after the previous key's frame "
                f"{track.keys[j - 1][0]}: sort the keys by frame, one key a frame",
            )
            return
        if _shape(value) != target.shape:
            got = _SHAPE_NAMES[_shape(value)]
            yield (
                f"{at}.keys[{j}][1]",
                f"must be {_SHAPE_NAMES[target.shape]}, as {target.path} is, got {got}",
            )
            return


# ---------------------------------------------------------------------------
# Interpolation


def interpolate(key_frames: np.ndarray, values: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Values (F, n) at the frames ``at`` (F,): linear between the neighbouring keys,
    element by element, clamped to the first and last key outside them.

    ``key_frames`` (K,) increasing, ``values`` (K, n). The mix is (1 − t)·a + t·b, which
    gives a key's value exactly at its frame."""
    at = np.asarray(at, np.float64)
    if len(key_frames) == 1:
        return np.repeat(values[:1], len(at), axis=0)
    j = np.clip(np.searchsorted(key_frames, at, side="right") - 1, 0, len(key_frames) - 2)
    k0, k1 = key_frames[j], key_frames[j + 1]
    t = np.clip((at - k0) / (k1 - k0), 0.0, 1.0)[:, None]
    return (1.0 - t) * values[j] + t * values[j + 1]


# ---------------------------------------------------------------------------
# The scene of a frame


def frame_numbers(scene: Scene) -> list[int]:
    """The scene's frame numbers; ``[]`` for a still scene (render it as one image)."""
    return scene.frames.numbers() if scene.frames is not None else []


class Plan:
    """The tracks of a scene resolved and grouped by the model they change.

    ``tracks``: (index in animate, :class:`Target`, key frames, key values) each;
    ``groups``: {Target.group: those of its tracks}."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self.tracks = [
            (i, resolve_path(scene, t.path), *t.arrays()) for i, t in enumerate(scene.animate)
        ]
        self.groups: dict[tuple, list] = {}
        for entry in self.tracks:
            self.groups.setdefault(entry[1].group, []).append(entry)
        self._extents: dict[int, np.ndarray | None] = {}

    def values(self, at: np.ndarray, entries: list | None = None) -> dict[int, np.ndarray]:
        """{track index: (F, n) values at the frames ``at``}, of ``entries`` (default: all)."""
        return {i: interpolate(kf, v, at) for i, _t, kf, v in entries or self.tracks}

    def extent(self, mesh: Mesh) -> np.ndarray | None:
        """max |vertex| per axis of a resolved mesh (once per shape), else None."""
        key = id(mesh)
        if key not in self._extents:
            self._extents[key] = np.abs(mesh.arrays.vertices).max(axis=0) if mesh.resolved else None
        return self._extents[key]


def model_of(scene: Scene, group: tuple) -> Any:
    if group[0] in ("objects", "lights"):
        return getattr(scene, group[0])[group[1]]
    if group[0] == "materials":
        return scene.materials[group[1]]
    return getattr(scene, group[0])


_RGB = TypeAdapter(RGB)


def rebuilt(plan: Plan, group: tuple, updates: dict[str, Any]) -> Any:
    """The model of ``group`` with the fields in ``updates`` (plain floats and lists)
    set, validated as a still scene's; raises ValidationError or PathError."""
    model = model_of(plan.scene, group)
    if group[0] in _FIELDS["scene"]:
        return _RGB.validate_python(updates[None])
    if isinstance(model, Mesh):
        return _transformed(plan, model, updates["transform"])
    return type(model).model_validate({**model.model_dump(), **updates})


def _transformed(plan: Plan, mesh: Mesh, rows: list) -> Mesh:
    """``mesh`` (its arrays shared) under ``rows``, checked as the mesh's field is."""
    transform = tuple(tuple(r) for r in rows)
    try:
        check_transform(transform)
    except ValueError as exc:
        raise PathError("transform", str(exc)) from None
    moved = mesh.model_copy(update={"transform": transform})
    extent = plan.extent(mesh)
    if extent is None:
        return moved  # a file or asset mesh not read yet: resolve_meshes checks its image
    a = np.abs(np.array(transform))
    with np.errstate(over="ignore"):
        bound = a[:, :3] @ extent + a[:, 3]
    if bound.max() < 1e300:  # every vertex's image is finite: skip the pass over them
        return moved
    return moved.with_arrays(mesh.arrays)  # the exact check; raises PathError


def updates_at(entries: list, values: dict[int, np.ndarray], row: int) -> dict[str, Any]:
    return {
        target.field: values[i][row].reshape(target.shape).tolist()
        for i, target, _kf, _v in entries
    }


def frame_error(entries: list, group_path: str, frame: int, exc: Exception) -> FieldError:
    """One error for a frame whose group failed, at the track of the failing field."""
    if isinstance(exc, ValidationError):
        items = [(e.path, e.message) for e in errors_of(exc)]
    else:
        items = list(exc.items) if isinstance(exc, PathError) else [("", str(exc))]
    rel, message = items[0]
    path = join_path(group_path, rel)
    index = next((i for i, t, _k, _v in entries if path.startswith(t.path)), entries[0][0])
    return FieldError(f"animate[{index}].keys", f"frame {frame}: {path}: {message}")


def group_path(group: tuple) -> str:
    if group[0] == "materials":
        return f"materials.{group[1]}"
    return format_loc(group)


def scene_for_frame(scene: Scene, frame: int, *, limits: SceneLimits | None = None) -> Scene:
    """The validated still scene of frame ``frame`` (no ``frames``, no ``animate``).

    Raises :class:`SceneError` at ``frames`` for a frame the scene does not have, and at
    ``animate[i].keys`` naming the frame and the field for a frame that is not a valid
    scene."""
    from kernels.scene import check_limits

    frames = scene.frames
    if frames is None or frame not in range(frames.start, frames.end + 1, frames.step):
        have = f"{frames.start} to {frames.end}, step {frames.step}" if frames else "none"
        message = f"frame {frame} is not one of the scene's frames ({have})"
        raise SceneError([FieldError("frames", message)])
    plan = Plan(scene)
    values = plan.values(np.array([frame], np.float64))
    changed: dict[tuple, Any] = {}
    errors = []
    for group, entries in plan.groups.items():
        try:
            changed[group] = rebuilt(plan, group, updates_at(entries, values, 0))
        except (ValidationError, PathError, ValueError) as exc:
            errors.append(frame_error(entries, group_path(group), frame, exc))
    if errors:
        raise SceneError(errors)
    still = scene.model_copy(update={**_assembled(scene, changed), "frames": None, "animate": []})
    if limits is not None:
        check_limits(still, limits)
    return still


def _assembled(scene: Scene, changed: dict[tuple, Any]) -> dict[str, Any]:
    """The Scene fields to replace: whole lists and dicts with the changed items in."""
    update: dict[str, Any] = {}
    for group, model in changed.items():
        name = group[0]
        if len(group) == 1:
            update[name] = model
            continue
        if name not in update:
            items = getattr(scene, name)
            update[name] = dict(items) if name == "materials" else list(items)
        update[name][group[1]] = model
    return update


# ---------------------------------------------------------------------------
# Every frame at submit


def check_animation(scene: Scene, limits: SceneLimits | None = None) -> None:
    """Refuse a scene with too many frames or tracks, or with a frame that is not a
    valid scene: :class:`SceneError` at ``frames``, ``animate``, or ``animate[i].keys``
    naming the frame and the field (the first bad frame of each animated model).
    ``parse_scene`` calls it; see :mod:`kernels.animation_check`."""
    from kernels.animation_check import check_every_frame

    check_every_frame(scene, limits)


# ---------------------------------------------------------------------------
# Overrides


def without_tracks(doc: dict, paths: Iterable[str]) -> dict:
    """The document ``doc`` (changed in place) without the tracks that animate one of
    ``paths``: a value set by an override (``-D camera.fov_y=30``) holds in every frame."""
    paths = set(paths)
    animate = doc.get("animate")
    if isinstance(animate, list):
        doc["animate"] = [
            t for t in animate if not (isinstance(t, dict) and t.get("path") in paths)
        ]
    return doc
