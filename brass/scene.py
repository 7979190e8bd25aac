"""``brass.load_scene`` and ``brass.render``: the scene document and this machine's renderer.

Overrides name a field by its error path (``camera.fov_y``, ``objects[2].radius``,
``materials.floor.shininess``), the syntax of every :class:`SceneError`, and are
applied to the document before it is validated: a bad value is reported at its path
like any other field.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from kernels.scene import FieldError, Scene, SceneError, SceneLimits, parse_scene

__all__ = [
    "Rendered",
    "Scene",
    "SceneError",
    "apply_overrides",
    "load_scene",
    "parse_value",
    "read_document",
    "render",
    "set_path",
]

MAX_SCENE_BYTES = 16 << 20
"""A scene file larger than this is refused before it is read (the server's default
body limit is smaller; this only stops a wrong path from reading a huge file)."""

_STEP = re.compile(r"\.?([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")


def parse_path(path: str) -> list[str | int]:
    """``"objects[2].radius"`` -> ``["objects", 2, "radius"]``; ValueError naming ``path``."""
    steps: list[str | int] = []
    pos = 0
    while pos < len(path):
        m = _STEP.match(path, pos)
        if not m or (m.group(1) and pos > 0 and not path.startswith(".", pos)):
            raise ValueError(
                f"{path!r} is not a field path (write it as camera.fov_y or objects[2].radius)"
            )
        steps.append(m.group(1) if m.group(1) else int(m.group(2)))
        pos = m.end()
    if not steps or not isinstance(steps[0], str) or path.startswith("."):
        raise ValueError(f"{path!r} is not a field path (write it as camera.fov_y)")
    return steps


def set_path(doc: dict, path: str, value: Any) -> None:
    """Set the field at ``path`` in the document ``doc`` (in place).

    Missing objects on the way are created (``render.max_depth`` in a scene without
    ``render``); a list index must name an existing element. Raises ValueError
    naming the path."""
    steps = parse_path(path)
    node: Any = doc
    for i, step in enumerate(steps):
        last = i == len(steps) - 1
        where = _path_text(steps[: i + 1])
        if isinstance(step, int):
            if not isinstance(node, list):
                raise ValueError(f"{where}: {_path_text(steps[:i]) or 'the scene'} is not a list")
            if step >= len(node):
                raise ValueError(f"{where}: there are only {len(node)} elements")
        elif not isinstance(node, dict):
            raise ValueError(f"{where}: {_path_text(steps[:i])} is not an object")
        if last:
            node[step] = value
        else:
            if isinstance(step, str) and step not in node:
                node[step] = {}
            node = node[step]


def _path_text(steps: list[str | int]) -> str:
    text = ""
    for s in steps:
        text += f"[{s}]" if isinstance(s, int) else (f".{s}" if text else s)
    return text


def parse_value(text: str) -> Any:
    """A ``-D`` value: JSON (``30``, ``[0, 1, 0]``, ``true``, ``"x"``), else the text as a string."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def apply_overrides(doc: dict, overrides: Mapping[str, Any]) -> dict:
    """``doc`` with each ``path: value`` set, in order (a deep copy; ``doc`` is untouched).

    A field set so holds in every frame: a track of ``animate`` that animates it is
    dropped."""
    from kernels.animation import without_tracks

    doc = json.loads(json.dumps(doc))
    for path, value in overrides.items():
        set_path(doc, path, value)
    return without_tracks(doc, overrides)


def read_document(source: str | os.PathLike | bytes | Mapping) -> dict:
    """The scene document of a path, JSON bytes or a mapping (not yet validated).

    Raises :class:`SceneError` for unreadable or non-JSON input, OSError for a file
    that cannot be read."""
    if isinstance(source, Mapping):
        return json.loads(json.dumps(dict(source)))
    if isinstance(source, bytes | bytearray):
        data = bytes(source)
    else:
        path = Path(source)
        if path.stat().st_size > MAX_SCENE_BYTES:
            raise SceneError([FieldError("", f"{path} is over {MAX_SCENE_BYTES} bytes")])
        data = path.read_bytes()
    try:
        doc = json.loads(data)
    except ValueError as exc:
        raise SceneError([FieldError("", f"not JSON: {exc}")]) from None
    if not isinstance(doc, dict):
        raise SceneError([FieldError("", "a scene must be a JSON object")])
    return doc


def load_scene(
    source: str | os.PathLike | bytes | Mapping | Scene,
    overrides: Mapping[str, Any] | None = None,
    *,
    limits: SceneLimits | None = None,
    base_dir: str | os.PathLike | None = None,
) -> Scene:
    """A validated scene from a file path, JSON bytes, a dict or a :class:`Scene`.

    ``overrides`` maps field paths to values (``{"camera.fov_y": 30}``), set before
    validation. The ``file`` of each mesh is read from ``base_dir``: by default the scene
    file's folder, else the current directory (``kernels.meshresolve``: a file must
    stay inside it). Raises :class:`SceneError` naming each bad field by its path."""
    if isinstance(source, Scene):
        if not overrides and limits is None:
            return source
        source = source.model_dump(mode="json")
    if base_dir is None and isinstance(source, str | os.PathLike):
        base_dir = Path(source).resolve().parent
    doc = read_document(source)
    if overrides:
        try:
            doc = apply_overrides(doc, overrides)
        except ValueError as exc:
            raise SceneError([FieldError("", str(exc))]) from None
    return _resolved(parse_scene(doc, limits), base_dir or Path.cwd(), limits)


def _resolved(scene: Scene, base_dir, limits: SceneLimits | None) -> Scene:
    from kernels.scene import Mesh

    if not any(isinstance(o, Mesh) and not o.resolved for o in scene.objects):
        return scene  # nothing to read: skip the mesh readers' imports
    from kernels.meshresolve import resolve_meshes

    return resolve_meshes(scene, base_dir=base_dir, limits=limits)


class Rendered(NamedTuple):
    """``image, stats = brass.render(scene)``.

    ``image``: float32 ``(height, width, 3)``, linear, unclamped; ``stats``: the
    renderer's (``render_seconds``, ``mrays_per_s``, ``device``, ``kernel``, …)."""

    image: np.ndarray
    stats: dict


_renderers: dict[str | None, Any] = {}


def render(
    scene: Scene | str | os.PathLike | Mapping,
    *,
    device: str | None = None,
    progress: Callable[[float], None] | None = None,
    cancelled: Callable[[], bool] | None = None,
) -> Rendered:
    """Render ``scene`` (a :class:`Scene`, or anything :func:`load_scene` takes) here.

    ``device`` is a case-insensitive substring of "platform: device" (None: the best
    CPU device). ``progress(fraction)`` is called after each tile; ``cancelled()``
    returning true stops within one tile (``kernels.render.RenderCancelled``).
    One OpenCL context per device is kept for the process's lifetime."""
    from kernels.render import Renderer

    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    renderer = _renderers.get(device)
    if renderer is None:
        renderer = _renderers[device] = Renderer(device)
    result = renderer.render(scene, progress=progress, cancelled=cancelled)
    return Rendered(result.image, result.stats)
