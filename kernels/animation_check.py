"""Every frame of an animated scene checked at once (``kernels.animation.check_animation``).

A frame is judged by the models of a still scene (``kernels.animation.rebuilt``), but
running them for each model of each of 10 000 frames costs tens of µs a time. So the
rules are first *screened* over all frames at once with numpy: a screen flags every
frame that might break a rule (it may flag more, never fewer), and only the flagged
frames whose values changed from the frame before go through the models, which decide
and word the error. The screens:

* the number bounds (``> 0``, ``≥ 0``, ``< 180``, ``≤ 1``), read from the models' own
  field metadata, so they cannot drift from them;
* a direction that must be non-zero (a directional light's ``direction``, a plane's
  ``normal``, ``camera.up``): flagged when no component reaches 1e-150 in size, where its
  length might round to 0;
* the camera frame (``look_at`` = ``position``, ``up`` parallel to the view), with
  twice the models' tolerance;
* a transform whose singularity ratio (``kernels.scene_arrays.check_transform``) is
  below twice ``SINGULAR_EPS``, or that may map a vertex of its triangle or mesh beyond
  1e300 (a bound from the vertices' extent, computed once per shape).

:data:`SCREENED` lists the validators of each animatable model that these cover; a test
checks that the models have no others.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any, get_args, get_origin

import annotated_types as at
import numpy as np
from pydantic import ValidationError
from pydantic.fields import FieldInfo

from kernels.animation import Plan, frame_error, group_path, model_of, rebuilt, updates_at
from kernels.scene_arrays import SINGULAR_EPS
from kernels.scene_errors import FieldError, PathError, SceneError
from kernels.scene_objects import Mesh, Triangle
from kernels.scene_types import PARALLEL_EPS

if TYPE_CHECKING:
    from kernels.scene import Scene, SceneLimits

__all__ = ["SCREENED", "check_every_frame"]

SCREENED = {
    "Camera": {"_check_frame"},
    "PointLight": set(),
    "DirectionalLight": {"_nonzero"},
    "Material": set(),
    "Sphere": set(),
    "Plane": {"_nonzero"},
    "Triangle": {"_non_degenerate", "_check_image"},  # vertices are not animatable
    "Mesh": {"_check_arrays"},  # only its transform is animatable: see _transformed
}
"""The model and field validators (beyond bounds) each screen stands for, by model."""

_TINY = 1e-150  # below about 1.5e-162 a component's square underflows to 0
_NONZERO = {("directional", "direction"), ("plane", "normal"), ("camera", "up")}
_BOUND_OK = {
    at.Gt: lambda v, b: v > b.gt,
    at.Ge: lambda v, b: v >= b.ge,
    at.Lt: lambda v, b: v < b.lt,
    at.Le: lambda v, b: v <= b.le,
}


def check_every_frame(scene: Scene, limits: SceneLimits | None = None) -> None:
    """See :func:`kernels.animation.check_animation`."""
    from kernels.scene import SceneLimits

    limits = limits or SceneLimits()
    if scene.frames is None:
        return
    errors = _limit_errors(scene, limits)
    if errors:
        raise SceneError(errors)
    if not scene.animate:
        return
    plan = Plan(scene)
    numbers = np.array(scene.frames.numbers(), np.float64)
    for group, entries in plan.groups.items():
        # One model's tracks at a time: at most (frames × 17) floats in memory.
        values = plan.values(numbers, entries)
        error = _first_bad_frame(plan, group, entries, values, numbers)
        if error is not None:
            errors.append(error)
    if errors:
        raise SceneError(errors)


def _first_bad_frame(plan, group, entries, values, numbers) -> FieldError | None:
    stacked = np.concatenate([values[e[0]] for e in entries], axis=1)
    finite = np.isfinite(stacked).all(axis=1)
    if not finite.all():
        row = int(np.argmin(finite))
        overflow = ValueError("interpolates to a number beyond the float64 range")
        return frame_error(entries, group_path(group), int(numbers[row]), overflow)
    changed = np.r_[True, (stacked[1:] != stacked[:-1]).any(axis=1)]
    with np.errstate(all="ignore"):
        flags = _flags(plan, group, entries, values)
    for row in np.flatnonzero(flags & changed):
        try:
            rebuilt(plan, group, updates_at(entries, values, row))
        except (ValidationError, PathError, ValueError) as exc:
            return frame_error(entries, group_path(group), int(numbers[row]), exc)
    return None


def _flags(plan: Plan, group: tuple, entries: list, values: dict) -> np.ndarray:
    """True for each frame that may break a rule of the group's model."""
    scene = plan.scene
    model = model_of(scene, group)
    kind = _kind(group, model)
    count = len(next(iter(values.values())))
    flags = np.zeros(count, bool)
    cols = {target.field: values[i] for i, target, _kf, _v in entries}
    for field, v in cols.items():
        info = _field_info(scene, group, model, field)
        for bound in _bounds(info):
            flags |= ~_BOUND_OK[type(bound)](v, bound).all(axis=1)
        if (kind, field) in _NONZERO:
            flags |= ~(np.abs(v).max(axis=1) >= _TINY)
        if field == "transform":
            flags |= _transform_flags(plan, model, v)
    if kind == "camera" and cols.keys() & {"position", "look_at", "up"}:
        flags |= _camera_flags(model, cols)
    return flags


def _kind(group: tuple, model: Any) -> str:
    if group[0] in ("objects", "lights"):
        return model.type
    return {"materials": "material", "camera": "camera"}.get(group[0], "scene")


def _field_info(scene, group: tuple, model, field: str | None) -> FieldInfo:
    if field is None:  # background, ambient_light
        return type(scene).model_fields[group[0]]
    return type(model).model_fields[field]


def _bounds(info: FieldInfo) -> list:
    """The Gt/Ge/Lt/Le bounds of a number field, or of a tuple field's items."""
    found: list = []

    def walk(metadata) -> None:
        for m in metadata:
            if type(m) in _BOUND_OK:
                found.append(m)
            elif isinstance(m, FieldInfo):
                walk(m.metadata)

    walk(info.metadata)
    for item in get_args(info.annotation):
        if get_origin(item) is Annotated:
            walk(get_args(item)[1:])
    return found


def _camera_flags(camera, cols: dict) -> np.ndarray:
    """Camera._check_frame's rules, with twice its tolerance for parallel."""

    def col(name):
        return cols[name] if name in cols else np.array(getattr(camera, name))[None, :]

    forward = col("look_at") - col("position")
    up = col("up")
    nf, nu = _norm(forward), _norm(up)
    nc = _norm(np.cross(forward, up))
    return ~(nf > 0) | ~(nu > 0) | ~(nc > 2 * PARALLEL_EPS * nf * nu)


def _transform_flags(plan: Plan, model, flat: np.ndarray) -> np.ndarray:
    t = flat.reshape(-1, 3, 4)
    m = t[:, :, :3]
    peak = np.abs(m).max(axis=2, keepdims=True)
    unit = m / peak
    unit /= np.linalg.norm(unit, axis=2, keepdims=True)
    ratio = np.abs(np.linalg.det(unit))
    flags = ~(ratio > 2 * SINGULAR_EPS)  # NaN (a zero row) is flagged too
    extent = None
    if isinstance(model, Triangle):
        extent = np.abs(np.array(model.vertices)).max(axis=0)
    elif isinstance(model, Mesh):
        extent = plan.extent(model)
    if extent is not None:
        a = np.abs(t)
        bound = a[:, :, :3] @ extent + a[:, :, 3]
        flags |= ~(bound.max(axis=1) < 1e300)
    return flags


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])


def _limit_errors(scene: Scene, limits: SceneLimits) -> list[FieldError]:
    count = scene.frames.count
    errors = []
    if count > limits.max_frames:
        message = f"{count} frames exceed the limit of {limits.max_frames} (max_frames)"
        errors.append(FieldError("frames", message + ": render fewer, or in several jobs"))
    total = count * scene.pixel_samples
    if total > limits.max_animation_pixel_samples:
        errors.append(
            FieldError(
                "frames",
                f"{count} frames × width × height × samples_per_pixel = {total} exceeds the "
                f"limit of {limits.max_animation_pixel_samples} (max_animation_pixel_samples): "
                "fewer frames, a lower resolution or fewer samples",
            )
        )
    if len(scene.animate) > limits.max_tracks:
        message = f"{len(scene.animate)} tracks exceed the limit of {limits.max_tracks}"
        errors.append(FieldError("animate", message + " (max_tracks)"))
    return errors
