"""The base scene document of the scene tests and their helpers: a document with
changes, and the refusal of one at a field."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from kernels.scene import FieldError, SceneError, SceneLimits, parse_scene

__all__ = ["BASE", "EXAMPLES", "MATERIAL", "ROOT", "doc", "errors_of", "refused"]

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = sorted((ROOT / "examples").glob("*.json"))

BASE = {
    "version": 1,
    "camera": {"position": [0, 0, 5], "look_at": [0, 0, 0], "width": 64, "height": 48},
    "lights": [{"type": "point", "position": [-5, 5, 5]}],
    "materials": {
        "floor": {"ambient": [0.1, 0.1, 0.1], "diffuse": [0.5, 0.5, 0.5], "specular": [0, 0, 0], "shininess": 1}
    },
    "objects": [
        {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "brass"},
        {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "floor"},
        {"type": "triangle", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "material": "ruby"},
        {"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
         "faces": [[0, 1, 2], [0, 1, 3]], "material": "jade"},
    ],
    "render": {"samples_per_pixel": 1, "max_depth": 0, "shadows": False, "precision": "fp32"},
    "output": {"format": "png"},
}  # fmt: skip

MATERIAL = {"ambient": [0, 0, 0], "diffuse": [0.5, 0.5, 0.5], "specular": [1, 1, 1], "shininess": 8}


def doc(**changes) -> dict:
    """BASE with ``changes`` applied; keys are dotted paths ("camera.fov_y", "objects.0.radius").

    A value of ``...`` deletes the field.
    """
    d = copy.deepcopy(BASE)
    for dotted, value in changes.items():
        *parents, last = dotted.split(".")
        node = d
        for p in parents:
            node = node[int(p)] if isinstance(node, list) else node[p]
        key = int(last) if isinstance(node, list) else last
        if value is ...:
            del node[key]
        else:
            node[key] = value
    return d


def errors_of(data, limits: SceneLimits | None = None) -> list[FieldError]:
    with pytest.raises(SceneError) as info:
        parse_scene(data, limits)
    assert info.value.errors, "a SceneError must list at least one field"
    return info.value.errors


def refused(data, path: str, *fragments: str, limits: SceneLimits | None = None) -> FieldError:
    """Assert ``data`` is refused with an error at ``path`` whose message has every fragment."""
    errors = errors_of(data, limits)
    at = [e for e in errors if e.path == path]
    assert at, f"no error at {path!r}; got {[str(e) for e in errors]}"
    for err in at:
        if all(f.lower() in err.message.lower() for f in fragments):
            for e in errors:  # no pydantic internals leak into any path
                assert "function-" not in e.path and "[key]" not in e.path, e.path
            return err
    raise AssertionError(f"no error at {path!r} mentions {fragments}; got {[str(e) for e in at]}")
