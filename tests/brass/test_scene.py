"""``brass.load_scene``, field paths and ``brass.render`` (the real PoCL kernel)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import brass
from brass.scene import parse_path, set_path
from kernels.reference import render_reference
from tests.conftest import EXAMPLES, ROOT


def test_paths_in_the_error_syntax():
    assert parse_path("camera.fov_y") == ["camera", "fov_y"]
    assert parse_path("objects[2].radius") == ["objects", 2, "radius"]
    assert parse_path("materials.floor.shininess") == ["materials", "floor", "shininess"]
    for bad in ("", ".a", "a..b", "[0]", "a b", "a[x]", "a[0]b", "a.", "a[-1]"):
        with pytest.raises(ValueError, match="not a field path"):
            parse_path(bad)


def test_set_path_creates_objects_but_not_list_elements():
    doc = {"objects": [{"radius": 1}], "camera": {}}
    set_path(doc, "objects[0].radius", 2)
    set_path(doc, "render.max_depth", 3)
    assert doc == {"objects": [{"radius": 2}], "camera": {}, "render": {"max_depth": 3}}
    with pytest.raises(ValueError, match=r"objects\[5\]: there are only 1 elements"):
        set_path(doc, "objects[5].radius", 1)
    with pytest.raises(ValueError, match=r"camera\[0\]: camera is not a list"):
        set_path(doc, "camera[0]", 1)


def test_parse_value_is_json_else_a_string():
    assert brass.parse_value("30") == 30
    assert brass.parse_value("[0, 1, 0]") == [0, 1, 0]
    assert brass.parse_value("true") is True
    assert brass.parse_value("fp64") == "fp64"


def test_load_scene_from_a_path_a_dict_and_bytes_with_overrides():
    path = EXAMPLES / "spheres-floor.json"
    doc = json.loads(path.read_text())
    a = brass.load_scene(path, {"camera.fov_y": 30, "render.max_depth": 2})
    b = brass.load_scene(doc, {"camera.fov_y": 30, "render.max_depth": 2})
    c = brass.load_scene(path.read_bytes(), {"camera.fov_y": 30, "render.max_depth": 2})
    assert a == b == c
    assert a.camera.fov_y == 30 and a.render.max_depth == 2
    assert doc["camera"].get("fov_y") != 30  # the caller's dict is not changed
    assert brass.load_scene(a) is a


def test_a_bad_override_is_reported_at_its_path():
    path = EXAMPLES / "spheres-floor.json"
    with pytest.raises(brass.SceneError) as info:
        brass.load_scene(path, {"objects[0].radius": -1, "camera.fov_y": "wide"})
    paths = {e.path for e in info.value.errors}
    assert paths == {"objects[0].radius", "camera.fov_y"}, info.value.errors
    with pytest.raises(brass.SceneError, match=r"objects\[99\]: there are only"):
        brass.load_scene(path, {"objects[99].radius": 1})


def test_render_matches_the_float64_reference():
    """The default fp32 kernel against the float64 reference: the bound of
    docs/accuracy.md (at most 0.1 % of pixels off by more than 2/255)."""
    scene = brass.load_scene(
        EXAMPLES / "spheres-floor.json", {"camera.width": 96, "camera.height": 54}
    )
    seen = []
    image, stats = brass.render(scene, progress=seen.append)
    assert image.shape == (54, 96, 3) and image.dtype == np.float32
    assert seen and seen[-1] == 1.0 and seen == sorted(seen)
    assert stats["rays"] == 96 * 54 * scene.render.samples_per_pixel and stats["device"]
    ref = render_reference(scene)
    off = np.abs(np.clip(image, 0, 1) - np.clip(ref, 0, 1)).max(axis=2) > 2 / 255
    assert off.mean() <= 0.001, f"{off.mean():.3%} of pixels beyond 2/255"


def test_import_brass_is_light():
    """``import brass`` loads none of the heavy libraries; using a name loads only its part."""
    heavy = ("pyopencl", "OpenImageIO", "fastapi", "sqlalchemy", "httpx", "numpy")
    code = (
        f"import sys, brass; first = [m for m in {heavy!r} if m in sys.modules]; brass.Client; "
        f"second = [m for m in {heavy!r} if m in sys.modules]; print(first, second)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[] ['httpx']", out.stdout


def test_mesh_files_resolve_against_the_scene_files_folder():
    path = EXAMPLES / "meshes.json"
    scene = brass.load_scene(path, {"camera.width": 32, "camera.height": 18})
    assert all(getattr(o, "resolved", True) for o in scene.objects)
    doc = json.loads(path.read_text())
    with pytest.raises(brass.SceneError) as info:
        brass.load_scene(doc, base_dir=ROOT)  # the files are not in the repository's root
    assert "objects[1].file" in {e.path for e in info.value.errors}
    assert brass.load_scene(doc, base_dir=EXAMPLES).objects == brass.load_scene(path).objects
