"""The scene document (shared/spec/scene.md): every validation rule, defaults, presets."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import pytest

from kernels.scene import (
    Camera,
    DirectionalLight,
    FieldError,
    Material,
    Mesh,
    Plane,
    PointLight,
    RenderSettings,
    Scene,
    SceneError,
    SceneLimits,
    Sphere,
    Triangle,
    check_limits,
    parse_scene,
    presets,
    scene_json_schema,
)
from tests.kernels.schema_check import verdicts

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = sorted((ROOT / "examples").glob("*.json"))
SPEC_MATERIALS = ROOT.parent / "shared" / "spec" / "materials.json"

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


def test_base_document_parses():
    scene = parse_scene(BASE)
    assert isinstance(scene, Scene)
    assert [type(o) for o in scene.objects] == [Sphere, Plane, Triangle, Mesh]
    assert isinstance(scene.lights[0], PointLight)


# ---------------------------------------------------------------------------
# Field rules, one bad document each


BAD = [
    # version
    ("version", doc(version=2), "version", ["must be 1"]),
    ("version 0", doc(version=0), "version", ["must be 1"]),
    ("version missing", doc(version=...), "version", ["required"]),
    ("version string", doc(version="1"), "version", ["integer 1"]),
    ("version 1.5", doc(version=1.5), "version", ["integer 1", "1.5"]),
    ("version 2.0", doc(version=2.0), "version", ["must be 1"]),
    ("version bool", doc(version=True), "version", ["integer 1"]),
    # camera
    ("camera missing", doc(camera=...), "camera", ["required"]),
    ("camera not object", doc(camera=[0, 0, 5]), "camera", ["object"]),
    ("position missing", doc(**{"camera.position": ...}), "camera.position", ["required"]),
    ("look_at missing", doc(**{"camera.look_at": ...}), "camera.look_at", ["required"]),
    ("position == look_at", doc(**{"camera.look_at": [0, 0, 5]}), "camera.look_at", ["differ"]),
    ("up parallel", doc(**{"camera.up": [0, 0, 1]}), "camera.up", ["parallel"]),
    ("up antiparallel", doc(**{"camera.up": [0, 0, -3]}), "camera.up", ["parallel"]),
    ("up zero", doc(**{"camera.up": [0, 0, 0]}), "camera.up", ["non-zero"]),
    ("fov_y 0", doc(**{"camera.fov_y": 0}), "camera.fov_y", ["> 0"]),
    ("fov_y negative", doc(**{"camera.fov_y": -10}), "camera.fov_y", ["> 0"]),
    ("fov_y 180", doc(**{"camera.fov_y": 180}), "camera.fov_y", ["< 180"]),
    ("fov_y 200", doc(**{"camera.fov_y": 200.5}), "camera.fov_y", ["< 180"]),
    ("fov_y string", doc(**{"camera.fov_y": "45"}), "camera.fov_y", ["number"]),
    ("fov_y bool", doc(**{"camera.fov_y": True}), "camera.fov_y", ["number"]),
    ("width 0", doc(**{"camera.width": 0}), "camera.width", ["≥ 1"]),
    ("height -1", doc(**{"camera.height": -1}), "camera.height", ["≥ 1"]),
    ("width 1.5", doc(**{"camera.width": 1.5}), "camera.width", ["whole number", "1.5"]),
    ("width 64.5", doc(**{"camera.width": 64.5}), "camera.width", ["whole number", "64.5"]),
    ("width 0.0", doc(**{"camera.width": 0.0}), "camera.width", ["≥ 1"]),
    ("width '2'", doc(**{"camera.width": "2"}), "camera.width", ["whole number", '"2"']),
    ("width true", doc(**{"camera.width": True}), "camera.width", ["whole number", "true"]),
    ("width nan", doc(**{"camera.width": math.nan}), "camera.width", ["whole number", "NaN"]),
    ("width inf", doc(**{"camera.width": math.inf}), "camera.width", ["whole number", "Infinity"]),
    ("height null", doc(**{"camera.height": None}), "camera.height", ["whole number", "null"]),
    ("width missing", doc(**{"camera.width": ...}), "camera.width", ["required"]),
    # non-finite numbers given as Python floats (the JSON text cases are below)
    ("fov_y nan", doc(**{"camera.fov_y": math.nan}), "camera.fov_y", ["finite"]),
    ("position inf", doc(**{"camera.position": [0, 0, math.inf]}), "camera.position[2]", ["finite"]),
    ("radius -inf", doc(**{"objects.0.radius": -math.inf}), "objects[0].radius", ["finite"]),
    # vec3 shape
    ("light position 2", doc(**{"lights.0.position": [1, 2]}), "lights[0].position", ["list of 3 numbers", "2 items"]),
    ("light position 4", doc(**{"lights.0.position": [1, 2, 3, 4]}), "lights[0].position", ["list of 3 numbers", "4 items"]),
    ("light position scalar", doc(**{"lights.0.position": 5}), "lights[0].position", ["list of 3 numbers"]),
    ("light position empty", doc(**{"lights.0.position": []}), "lights[0].position", ["list of 3 numbers"]),
    ("light position object", doc(**{"lights.0.position": {"x": 1}}), "lights[0].position", ["list of 3 numbers"]),
    ("camera up short", doc(**{"camera.up": [0, 1]}), "camera.up", ["list of 3 numbers"]),
    ("vec3 string item", doc(**{"objects.0.center": [0, "0", 0]}), "objects[0].center[1]", ["number"]),
    ("sphere center long", doc(**{"objects.0.center": [0, 0, 0, 0]}), "objects[0].center", ["list of 3 numbers"]),
    # colours
    ("background negative", doc(background=[0, -0.1, 0]), "background[1]", ["≥ 0"]),
    ("background short", doc(background=[0, 0]), "background", ["list of 3 numbers"]),
    ("ambient_light negative", doc(ambient_light=[-1, 1, 1]), "ambient_light[0]", ["≥ 0"]),
    ("light color negative", doc(**{"lights.0.color": [1, 1, -1]}), "lights[0].color[2]", ["≥ 0"]),
    ("light color short", doc(**{"lights.0.color": [1, 1]}), "lights[0].color", ["list of 3 numbers"]),
    # lights
    ("intensity negative", doc(**{"lights.0.intensity": -0.5}), "lights[0].intensity", ["≥ 0"]),
    ("intensity string", doc(**{"lights.0.intensity": "1"}), "lights[0].intensity", ["number"]),
    ("light type unknown", doc(lights=[{"type": "spot", "position": [0, 0, 0]}]), "lights[0]", ["type", "point", "directional", "spot"]),
    ("light type missing", doc(lights=[{"position": [0, 0, 0]}]), "lights[0]", ["type", "point", "directional"]),
    ("point without position", doc(lights=[{"type": "point"}]), "lights[0].position", ["required"]),
    ("point with direction", doc(**{"lights.0.direction": [0, -1, 0]}), "lights[0].direction", ["not a field"]),
    ("directional zero", doc(lights=[{"type": "directional", "direction": [0, 0, 0]}]), "lights[0].direction", ["non-zero"]),
    ("directional without direction", doc(lights=[{"type": "directional"}]), "lights[0].direction", ["required"]),
    ("lights not list", doc(lights={"type": "point"}), "lights", ["list"]),
    # materials
    ("material ambient negative", doc(**{"materials.floor.ambient": [0, -1, 0]}), "materials.floor.ambient[1]", ["≥ 0"]),
    ("material diffuse negative", doc(**{"materials.floor.diffuse": [-0.1, 0, 0]}), "materials.floor.diffuse[0]", ["≥ 0"]),
    ("material specular negative", doc(**{"materials.floor.specular": [0, 0, -2]}), "materials.floor.specular[2]", ["≥ 0"]),
    ("material specular short", doc(**{"materials.floor.specular": [0, 0]}), "materials.floor.specular", ["list of 3 numbers"]),
    ("material ambient missing", doc(**{"materials.floor.ambient": ...}), "materials.floor.ambient", ["required"]),
    ("material shininess missing", doc(**{"materials.floor.shininess": ...}), "materials.floor.shininess", ["required"]),
    ("shininess negative", doc(**{"materials.floor.shininess": -1}), "materials.floor.shininess", ["≥ 0"]),
    ("reflectivity negative", doc(**{"materials.floor.reflectivity": -0.01}), "materials.floor.reflectivity", ["≥ 0"]),
    ("reflectivity above 1", doc(**{"materials.floor.reflectivity": 1.01}), "materials.floor.reflectivity", ["≤ 1"]),
    ("material name space", doc(materials={"bad name": MATERIAL}), "materials.bad name", ["A-Z", "64"]),
    ("material name too long", doc(materials={"m" * 65: MATERIAL}), "materials." + "m" * 65, ["64"]),
    ("material name empty", doc(materials={"": MATERIAL}), "materials.", ["64"]),
    ("materials not object", doc(materials=[MATERIAL]), "materials", ["object"]),
    ("material not object", doc(materials={"m": 3}), "materials.m", ["object"]),
    # objects
    ("objects missing", doc(objects=...), "objects", ["required"]),
    ("objects not list", doc(objects={"type": "sphere"}), "objects", ["list"]),
    ("unknown material", doc(**{"objects.1.material": "marble"}), "objects[1].material", ["unknown material", "marble", "floor", "brass"]),
    ("material not string", doc(**{"objects.0.material": 7}), "objects[0].material", ["string"]),
    ("material missing", doc(**{"objects.0.material": ...}), "objects[0].material", ["required"]),
    ("object type unknown", doc(objects=[{"type": "cone", "material": "brass"}]), "objects[0]", ["type", "sphere", "mesh", "cone"]),
    ("object type missing", doc(objects=[{"center": [0, 0, 0], "radius": 1, "material": "brass"}]), "objects[0]", ["type", "sphere"]),
    ("object not object", doc(objects=[3]), "objects[0]", ["object"]),
    ("radius 0", doc(**{"objects.0.radius": 0}), "objects[0].radius", ["> 0"]),
    ("radius negative", doc(**{"objects.0.radius": -1}), "objects[0].radius", ["> 0"]),
    ("radius missing", doc(**{"objects.0.radius": ...}), "objects[0].radius", ["required"]),
    ("plane normal zero", doc(**{"objects.1.normal": [0, 0, 0]}), "objects[1].normal", ["non-zero"]),
    ("plane normal short", doc(**{"objects.1.normal": [0, 1]}), "objects[1].normal", ["list of 3 numbers"]),
    ("triangle collinear", doc(**{"objects.2.vertices": [[0, 0, 0], [1, 1, 1], [2, 2, 2]]}), "objects[2].vertices", ["degenerate"]),
    ("triangle repeated", doc(**{"objects.2.vertices": [[0, 0, 0], [0, 0, 0], [0, 1, 0]]}), "objects[2].vertices", ["degenerate"]),
    ("triangle one point", doc(**{"objects.2.vertices": [[1, 2, 3]] * 3}), "objects[2].vertices", ["degenerate"]),
    ("triangle 2 vertices", doc(**{"objects.2.vertices": [[0, 0, 0], [1, 0, 0]]}), "objects[2].vertices", ["list of 3 vertices"]),
    ("triangle 4 vertices", doc(**{"objects.2.vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]}), "objects[2].vertices", ["list of 3 vertices"]),
    ("triangle vertex short", doc(**{"objects.2.vertices": [[0, 0, 0], [1, 0], [0, 1, 0]]}), "objects[2].vertices[1]", ["list of 3 numbers"]),
    ("mesh index out of range", doc(**{"objects.3.faces": [[0, 1, 4]]}), "objects[3].faces[0][2]", ["out of range", "4"]),
    ("mesh index negative", doc(**{"objects.3.faces": [[0, 1, 2], [-1, 1, 2]]}), "objects[3].faces[1][0]", ["out of range", "-1"]),
    ("mesh index 2.5", doc(**{"objects.3.faces": [[0, 1, 2.5]]}), "objects[3].faces[0][2]", ["whole number", "2.5"]),
    ("mesh index 4.0", doc(**{"objects.3.faces": [[0, 1, 2.0], [0, 1, 4.0]]}), "objects[3].faces[1][2]", ["out of range", "4"]),
    ("mesh face 2 indices", doc(**{"objects.3.faces": [[0, 1]]}), "objects[3].faces[0]", ["list of 3 vertex indices"]),
    ("mesh no faces", doc(**{"objects.3.faces": []}), "objects[3].faces", ["at least 1"]),
    ("mesh 2 vertices", doc(**{"objects.3.vertices": [[0, 0, 0], [1, 0, 0]], "objects.3.faces": [[0, 1, 1]]}), "objects[3].vertices", ["at least 3"]),
    ("mesh vertex short", doc(**{"objects.3.vertices": [[0, 0, 0], [1, 0, 0], [0, 1]]}), "objects[3].vertices[2]", ["list of 3 numbers"]),
    ("sphere with normal", doc(**{"objects.0.normal": [0, 1, 0]}), "objects[0].normal", ["not a field"]),
    # render
    ("spp 2", doc(**{"render.samples_per_pixel": 2}), "render.samples_per_pixel", ["perfect square", "2"]),
    ("spp 8", doc(**{"render.samples_per_pixel": 8}), "render.samples_per_pixel", ["perfect square"]),
    ("spp 0", doc(**{"render.samples_per_pixel": 0}), "render.samples_per_pixel", ["≥ 1"]),
    ("spp 257", doc(**{"render.samples_per_pixel": 257}), "render.samples_per_pixel", ["≤ 256"]),
    ("spp 289", doc(**{"render.samples_per_pixel": 289}), "render.samples_per_pixel", ["≤ 256"]),
    ("spp 2.0", doc(**{"render.samples_per_pixel": 2.0}), "render.samples_per_pixel", ["perfect square", "2"]),
    ("spp 4.5", doc(**{"render.samples_per_pixel": 4.5}), "render.samples_per_pixel", ["whole number"]),
    ("max_depth 17", doc(**{"render.max_depth": 17}), "render.max_depth", ["≤ 16"]),
    ("max_depth -1", doc(**{"render.max_depth": -1}), "render.max_depth", ["≥ 0"]),
    ("max_depth 1.5", doc(**{"render.max_depth": 1.5}), "render.max_depth", ["whole number"]),
    ("max_depth 17.0", doc(**{"render.max_depth": 17.0}), "render.max_depth", ["≤ 16"]),
    ("shadows 1", doc(**{"render.shadows": 1}), "render.shadows", ["true or false"]),
    ("shadows 'true'", doc(**{"render.shadows": "true"}), "render.shadows", ["true or false"]),
    ("shadows null", doc(**{"render.shadows": None}), "render.shadows", ["true or false"]),
    ("precision fp16", doc(**{"render.precision": "fp16"}), "render.precision", ["fp32", "fp64"]),
    ("precision FP32", doc(**{"render.precision": "FP32"}), "render.precision", ["fp32", "fp64"]),
    ("precision 32", doc(**{"render.precision": 32}), "render.precision", ["fp32", "fp64"]),
    ("render not object", doc(render="fast"), "render", ["object"]),
    # output
    ("format gif", doc(**{"output.format": "gif"}), "output.format", ["png", "exr", "tiff", "jpg"]),
    ("format jpeg", doc(**{"output.format": "jpeg"}), "output.format", ["jpg"]),
    ("format PNG", doc(**{"output.format": "PNG"}), "output.format", ["png"]),
    # unknown fields at every level
    ("unknown top", doc(fog=1), "fog", ["not a field", "unknown"]),
    ("unknown camera", doc(**{"camera.zoom": 2}), "camera.zoom", ["unknown"]),
    ("unknown light", doc(**{"lights.0.radius": 1}), "lights[0].radius", ["unknown"]),
    ("unknown directional", doc(lights=[{"type": "directional", "direction": [0, -1, 0], "angle": 3}]), "lights[0].angle", ["unknown"]),
    ("unknown material field", doc(**{"materials.floor.emission": [1, 1, 1]}), "materials.floor.emission", ["unknown"]),
    ("unknown sphere field", doc(**{"objects.0.colour": [1, 0, 0]}), "objects[0].colour", ["unknown"]),
    ("unknown plane field", doc(**{"objects.1.size": 3}), "objects[1].size", ["unknown"]),
    ("unknown triangle field", doc(**{"objects.2.normals": []}), "objects[2].normals", ["unknown"]),
    ("unknown mesh field", doc(**{"objects.3.uvs": []}), "objects[3].uvs", ["unknown"]),
    ("unknown render", doc(**{"render.gamma": 2.2}), "render.gamma", ["unknown"]),
    ("unknown output", doc(**{"output.quality": 90}), "output.quality", ["unknown"]),
]  # fmt: skip


@pytest.mark.parametrize(
    ("data", "path", "fragments"), [b[1:] for b in BAD], ids=[b[0] for b in BAD]
)
def test_bad_document_is_refused(data, path, fragments):
    refused(data, path, *fragments)


def _numbers(node):
    if isinstance(node, dict):
        for v in node.values():
            yield from _numbers(v)
    elif isinstance(node, list):
        for v in node:
            yield from _numbers(v)
    else:
        yield node


def _finite(node) -> bool:
    return all(not isinstance(x, float) or math.isfinite(x) for x in _numbers(node))


# NaN and Infinity are not JSON: see test_non_finite_literals_in_json_text
BAD_JSON = [b for b in BAD if _finite(b[1])]


@pytest.mark.parametrize(
    ("data", "path", "fragments"), [b[1:] for b in BAD_JSON], ids=[b[0] for b in BAD_JSON]
)
def test_bad_document_is_refused_as_json_text(data, path, fragments):
    """The same errors come back when the document arrives as bytes, as from the service."""
    refused(json.dumps(data).encode(), path, *fragments)


# ---------------------------------------------------------------------------
# Not a document at all, and numbers that are not finite in the JSON text


@pytest.mark.parametrize(
    ("body", "fragment"),
    [
        (b"", "not valid JSON"),
        (b"{", "not valid JSON"),
        (b"{'version': 1}", "not valid JSON"),
        ("version: 1", "not valid JSON"),
        (b"\xff\xfe", "not valid JSON"),
        (b"[1, 2, 3]", "must be a JSON object"),
        (b'"scene"', "must be a JSON object"),
        (b"42", "must be a JSON object"),
        (b"null", "must be a JSON object"),
        ([1, 2], "must be a JSON object"),
        (None, "must be a JSON object"),
    ],
)
def test_body_not_an_object_or_not_json(body, fragment):
    (err,) = errors_of(body)
    assert err.path == ""
    assert fragment.lower() in err.message.lower()


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_literals_in_json_text(literal):
    text = json.dumps(doc()).replace('"radius": 1', f'"radius": {literal}')
    assert literal in text
    (err,) = errors_of(text)
    assert literal in err.message and "finite" in err.message


@pytest.mark.parametrize(
    ("old", "new", "path"),
    [
        ('"radius": 1', '"radius": 1e999', "objects[0].radius"),
        ('"fov_y": 45', '"fov_y": -1e999', "camera.fov_y"),
        ('"shininess": 1', '"shininess": 1e400', "materials.floor.shininess"),
        ('"position": [-5, 5, 5]', '"position": [-5, 1e999, 5]', "lights[0].position[1]"),
    ],
)
def test_overflowing_numbers_in_json_text(old, new, path):
    data = doc(**{"camera.fov_y": 45})
    text = json.dumps(data).replace(old, new)
    assert new in text
    refused(text, path, "finite")


def test_huge_integer_width_is_refused_by_the_limit():
    refused(doc(**{"camera.width": 10**30}), "camera.width", "max_pixel_samples")


# ---------------------------------------------------------------------------
# Several errors at once, clean nested paths


def test_all_bad_fields_are_reported_at_once():
    data = doc(
        version=2,
        **{
            "camera.fov_y": 180,
            "lights.0.intensity": -1,
            "materials.floor.reflectivity": 2,
            "objects.0.radius": 0,
            "objects.1.normal": [0, 0, 0],
            "render.max_depth": 17,
            "output.format": "bmp",
        },
    )
    paths = {e.path for e in errors_of(data)}
    assert paths == {
        "version",
        "camera.fov_y",
        "lights[0].intensity",
        "materials.floor.reflectivity",
        "objects[0].radius",
        "objects[1].normal",
        "render.max_depth",
        "output.format",
    }


def test_every_unknown_material_is_reported():
    data = doc(**{"objects.0.material": "marble", "objects.2.material": "granite"})
    errors = errors_of(data)
    assert [e.path for e in errors] == ["objects[0].material", "objects[2].material"]
    assert "'marble'" in errors[0].message and "'granite'" in errors[1].message


@pytest.mark.parametrize(
    ("obj", "path"),
    [
        ({"type": "sphere", "center": [0, 0, 0], "radius": -2, "material": "brass"}, "objects[3].radius"),
        ({"type": "plane", "point": [0, 0, 0], "normal": [0, 0, 0], "material": "brass"}, "objects[3].normal"),
        ({"type": "triangle", "vertices": [[0, 0, 0]] * 3, "material": "brass"}, "objects[3].vertices"),
        ({"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": [[0, 1, 9]], "material": "brass"}, "objects[3].faces[0][2]"),
    ],
)  # fmt: skip
def test_nested_object_paths_have_no_tag_or_validator_segments(obj, path):
    data = doc()
    data["objects"] = data["objects"][:3] + [obj]
    errors = errors_of(data)
    assert [e.path for e in errors] == [path]
    assert str(errors[0]).startswith(f"{path}: ")
    for junk in ("sphere", "plane", "triangle", "mesh", "function", "[key]"):
        assert junk not in errors[0].path


def test_scene_error_is_a_value_error_with_a_readable_message():
    with pytest.raises(ValueError) as info:
        parse_scene(doc(**{"objects.0.radius": 0, "camera.width": 0}))
    text = str(info.value)
    assert "objects[0].radius: must be > 0" in text
    assert "camera.width: must be ≥ 1" in text


# ---------------------------------------------------------------------------
# Accepted values at the edges of the ranges


@pytest.mark.parametrize(
    "changes",
    [
        {"camera.fov_y": 1e-3},
        {"camera.fov_y": 179.999},
        {"camera.fov_y": 60},  # an int is a number
        {"camera.width": 1, "camera.height": 1},
        {"camera.up": [0, 0.5, 1]},  # not orthogonal, but not parallel
        {"lights.0.intensity": 0},
        {"materials.floor.shininess": 0},
        {"materials.floor.reflectivity": 0},
        {"materials.floor.reflectivity": 1},
        {"render.samples_per_pixel": 256},
        {"render.samples_per_pixel": 4},
        {"render.samples_per_pixel": 9},
        {"render.max_depth": 16},
        {"render.shadows": True},
        {"render.precision": "fp64"},
        {"output.format": "exr"},
        {"output.format": "tiff"},
        {"output.format": "jpg"},
        {"lights": []},
        {"objects": []},
    ],
)
def test_edge_values_are_accepted(changes):
    parse_scene(doc(**changes))


@pytest.mark.parametrize("name", ["a.B-9_z", "m" * 64, "x", "0", "white_rubber.v2"])
def test_material_names_accepted(name):
    data = doc(**{"objects.0.material": "floor"})
    data["materials"][name] = MATERIAL
    data["objects"][0]["material"] = name
    assert parse_scene(data).material(name).shininess == 8


def test_spp_perfect_squares():
    for k in range(1, 17):
        assert parse_scene(doc(**{"render.samples_per_pixel": k * k})).render.grid == k
    for n in range(1, 257):
        if math.isqrt(n) ** 2 != n:
            refused(
                doc(**{"render.samples_per_pixel": n}), "render.samples_per_pixel", "perfect square"
            )


def test_nearly_degenerate_but_valid_triangle_is_accepted():
    thin = [[0, 0, 0], [1, 0, 0], [0.5, 1e-6, 0]]
    parse_scene(doc(**{"objects.2.vertices": thin}))


# ---------------------------------------------------------------------------
# Defaults


def test_defaults_are_applied():
    scene = parse_scene(
        {
            "version": 1,
            "camera": {"position": [0, 0, 5], "look_at": [0, 0, 0], "width": 32, "height": 16},
            "lights": [
                {"type": "point", "position": [1, 2, 3]},
                {"type": "directional", "direction": [0, -1, 0]},
            ],
            "materials": {"m": MATERIAL},
            "objects": [{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "m"}],
        }
    )
    assert scene.camera.up == (0.0, 1.0, 0.0)
    assert scene.camera.fov_y == 45.0
    assert scene.background == (0.0, 0.0, 0.0)
    assert scene.ambient_light == (1.0, 1.0, 1.0)
    point, directional = scene.lights
    assert isinstance(directional, DirectionalLight)
    for light in (point, directional):
        assert light.color == (1.0, 1.0, 1.0)
        assert light.intensity == 1.0
    assert scene.materials["m"].reflectivity == 0.0
    assert scene.render == RenderSettings()
    assert scene.render.samples_per_pixel == 1
    assert scene.render.grid == 1
    assert scene.render.max_depth == 0
    assert scene.render.shadows is False
    assert scene.render.precision == "fp32"
    assert scene.output.format == "png"
    assert scene.pixel_samples == 32 * 16
    assert scene.primitive_count == 1


def test_minimal_document_defaults_lights_and_materials():
    scene = parse_scene(doc(lights=..., materials=..., objects=[]))
    assert scene.lights == [] and scene.materials == {} and scene.objects == []


def test_models_are_frozen():
    scene = parse_scene(BASE)
    with pytest.raises(ValueError):
        scene.camera.width = 10  # type: ignore[misc]


def test_numbers_become_floats_and_tuples():
    scene = parse_scene(BASE)
    assert scene.camera.position == (0.0, 0.0, 5.0)
    assert all(isinstance(x, float) for x in scene.objects[0].center)
    assert isinstance(scene.camera.width, int)


# ---------------------------------------------------------------------------
# Materials and presets

PRESET_NAMES = [
    "brass", "bronze", "polished_bronze", "chrome", "copper", "polished_copper", "gold",
    "polished_gold", "pewter", "silver", "polished_silver", "emerald", "jade", "obsidian",
    "pearl", "ruby", "turquoise", "black_plastic", "cyan_plastic", "green_plastic",
    "red_plastic", "white_plastic", "yellow_plastic", "black_rubber", "cyan_rubber",
    "green_rubber", "red_rubber", "white_rubber", "yellow_rubber",
]  # fmt: skip


def test_all_29_presets_exist():
    table = presets()
    assert len(table) == 29
    assert set(table) == set(PRESET_NAMES)
    for m in table.values():
        assert isinstance(m, Material)
        assert m.reflectivity == 0.0


def test_brass_is_the_seed_material_exactly():
    brass = presets()["brass"]
    assert brass.ambient == (0.329412, 0.223529, 0.027451)
    assert brass.diffuse == (0.780392, 0.568627, 0.113725)
    assert brass.specular == (0.992157, 0.941176, 0.807843)
    assert brass.shininess == 27.8974
    assert brass.reflectivity == 0.0


def test_presets_match_the_spec_table():
    if not SPEC_MATERIALS.exists():
        pytest.skip("shared/spec is not beside this checkout")
    raw = json.loads(SPEC_MATERIALS.read_text())["materials"]
    table = presets()
    assert set(raw) == set(table)
    for name, m in raw.items():
        assert table[name].ambient == tuple(m["ambient"]), name
        assert table[name].diffuse == tuple(m["diffuse"]), name
        assert table[name].specular == tuple(m["specular"]), name
        assert table[name].shininess == m["shininess"], name


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_every_preset_can_be_named_by_an_object(name):
    scene = parse_scene(doc(**{"objects.0.material": name}))
    assert scene.material(name) == presets()[name]


def test_scene_material_wins_over_preset():
    own = {"ambient": [0, 0, 0], "diffuse": [0, 0, 1], "specular": [0, 0, 0], "shininess": 2, "reflectivity": 0.5}  # fmt: skip
    scene = parse_scene(doc(**{"materials.brass": own}))
    brass = scene.material("brass")
    assert brass.diffuse == (0.0, 0.0, 1.0)
    assert brass.reflectivity == 0.5
    assert brass != presets()["brass"]
    assert presets()["brass"].diffuse == (0.780392, 0.568627, 0.113725)  # the table is untouched
    assert scene.material("ruby") == presets()["ruby"]
    assert scene.material("floor").shininess == 1.0


def test_unknown_material_lookup_raises_key_error():
    with pytest.raises(KeyError):
        parse_scene(BASE).material("marble")


def test_material_named_like_an_object_type_has_a_clean_path():
    data = doc(materials={"sphere": {**MATERIAL, "shininess": -1}})
    refused(data, "materials.sphere.shininess", "≥ 0")


# ---------------------------------------------------------------------------
# Meshes


def test_mesh_degenerate_faces_are_dropped():
    vertices = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]]
    faces = [[0, 1, 2], [0, 1, 3], [2, 2, 2], [0, 0, 1], [2, 1, 0]]
    scene = parse_scene(doc(**{"objects.3.vertices": vertices, "objects.3.faces": faces}))
    mesh = scene.objects[3]
    assert isinstance(mesh, Mesh)
    tris = mesh.triangles()
    assert tris == [
        ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
        ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ]
    # the limit counts the faces as written, degenerate ones too
    assert scene.primitive_count == 3 + len(faces)


def test_mesh_of_only_degenerate_faces_is_valid_and_empty():
    scene = parse_scene(doc(**{"objects.3.faces": [[0, 0, 0], [1, 1, 2]]}))
    assert scene.objects[3].triangles() == []


def test_mesh_faces_keep_their_winding():
    scene = parse_scene(doc(**{"objects.3.faces": [[2, 1, 0]]}))
    (tri,) = scene.objects[3].triangles()
    assert tri == ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 0.0))


# ---------------------------------------------------------------------------
# Limits


def _many(kind: str, n: int) -> dict:
    if kind == "lights":
        return doc(lights=[{"type": "point", "position": [i, 5, 5]} for i in range(n)])
    if kind == "materials":
        return doc(materials={"floor": MATERIAL} | {f"m{i}": MATERIAL for i in range(n - 1)})
    raise ValueError(kind)


@pytest.mark.parametrize(
    ("data", "limits", "path", "fragments"),
    [
        (doc(**{"camera.width": 100, "camera.height": 100}), SceneLimits(max_pixel_samples=9_999), "camera.width", ["10000", "9999", "max_pixel_samples"]),
        (doc(**{"camera.width": 10, "camera.height": 10, "render.samples_per_pixel": 4}), SceneLimits(max_pixel_samples=399), "camera.width", ["400", "399", "max_pixel_samples"]),
        (doc(), SceneLimits(max_primitives=4), "objects", ["5", "limit of 4", "max_primitives"]),
        (doc(**{"objects.3.faces": [[0, 1, 2]] * 10}), SceneLimits(max_primitives=12), "objects", ["13", "mesh faces", "max_primitives"]),
        (_many("lights", 3), SceneLimits(max_lights=2), "lights", ["3 lights", "limit of 2", "max_lights"]),
        (_many("materials", 5), SceneLimits(max_materials=4), "materials", ["5 materials", "limit of 4", "max_materials"]),
    ],
)  # fmt: skip
def test_limits_are_refused_naming_the_limit(data, limits, path, fragments):
    refused(data, path, *fragments, limits=limits)


def test_limits_exactly_at_the_limit_are_accepted():
    data = doc(**{"camera.width": 10, "camera.height": 10, "render.samples_per_pixel": 4})
    parse_scene(data, SceneLimits(max_pixel_samples=400, max_primitives=5, max_lights=1, max_materials=1))  # fmt: skip


def test_all_limits_are_reported_at_once():
    data = _many("lights", 3)
    errors = errors_of(data, SceneLimits(max_pixel_samples=1, max_primitives=1, max_lights=1, max_materials=0))  # fmt: skip
    assert [e.path for e in errors] == ["camera.width", "objects", "lights", "materials"]


def test_default_limits():
    limits = SceneLimits()
    assert limits.max_pixel_samples == 1 << 27
    assert limits.max_primitives == 20_000_000
    assert limits.max_vertices == 20_000_000
    assert limits.max_image_side == 16384
    assert limits.max_lights == 64
    assert limits.max_materials == 1024
    # 4K UHD at 16 samples per pixel fits the default
    parse_scene(doc(**{"camera.width": 3840, "camera.height": 2160, "render.samples_per_pixel": 16}))  # fmt: skip
    refused(doc(**{"camera.width": 3840, "camera.height": 2160, "render.samples_per_pixel": 25}), "camera.width", "max_pixel_samples")  # fmt: skip


def test_check_limits_on_a_parsed_scene():
    scene = parse_scene(BASE)
    check_limits(scene, SceneLimits())
    with pytest.raises(SceneError) as info:
        check_limits(scene, SceneLimits(max_lights=0))
    assert info.value.errors[0].path == "lights"


# ---------------------------------------------------------------------------
# Examples and the JSON schema


def test_there_are_example_scenes():
    names = {p.name for p in EXAMPLES}
    assert {"brass-sphere.json", "spheres-floor.json"} <= names


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_scene_parses(path):
    scene = parse_scene(path.read_bytes())
    assert scene.objects
    for obj in scene.objects:
        scene.material(obj.material)


def test_new_examples_show_what_they_are_named_for():
    load = {p.name: parse_scene(p.read_bytes()) for p in EXAMPLES}
    tri = load["triangles.json"]
    assert {type(o) for o in tri.objects} >= {Triangle, Mesh}
    assert tri.render.shadows and isinstance(tri.lights[0], PointLight)
    mirrors = load["mirrors.json"]
    assert mirrors.render.max_depth == 4
    assert isinstance(mirrors.lights[0], DirectionalLight)
    assert sum(isinstance(o, Sphere) and mirrors.material(o.material).reflectivity > 0.5 for o in mirrors.objects) == 2  # fmt: skip
    assert any(isinstance(o, Plane) for o in mirrors.objects)
    assert len({o.material for o in load["presets.json"].objects} & set(presets())) >= 10
    assert load["fp64.json"].render.precision == "fp64"
    for name, scene in load.items():
        assert 1 <= scene.camera.width <= 800 and scene.camera.height <= 480, name


def test_spec_example_parses():
    scene = parse_scene(
        {
            "version": 1,
            "camera": {
                "position": [0, 0, 5],
                "look_at": [0, 0, 0],
                "up": [0, 1, 0],
                "fov_y": 45,
                "width": 640,
                "height": 480,
            },  # fmt: skip
            "background": [0, 0, 0],
            "ambient_light": [1, 1, 1],
            "lights": [
                {"type": "point", "position": [-5, 5, 5], "color": [1, 1, 1], "intensity": 1}
            ],  # fmt: skip
            "materials": {
                "floor": {
                    "ambient": [0.05, 0.05, 0.05],
                    "diffuse": [0.5, 0.5, 0.5],
                    "specular": [0, 0, 0],
                    "shininess": 1,
                    "reflectivity": 0.3,
                }
            },  # fmt: skip
            "objects": [
                {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "brass"},
                {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "floor"},
            ],
            "render": {
                "samples_per_pixel": 1,
                "max_depth": 0,
                "shadows": False,
                "precision": "fp32",
            },  # fmt: skip
        }
    )
    assert scene.material("floor").reflectivity == 0.3


DOC = ROOT / "docs" / "scene-format.md"


def test_user_guide_example_parses():
    text = DOC.read_text()
    blocks = [b.split("```", 1)[0] for b in text.split("```json\n")[1:]]
    assert blocks, "docs/scene-format.md has no ```json example"
    for block in blocks:
        scene = parse_scene(block)
        assert {type(o) for o in scene.objects} == {Sphere, Plane, Triangle, Mesh}


def test_user_guide_preset_table_matches_materials_json():
    rows = [line for line in DOC.read_text().splitlines() if line.startswith("| `")]
    table = {}
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        name = cells[0].strip("`")
        if name in presets() and len(cells) == 5:
            table[name] = cells[1:]
    assert set(table) == set(presets())
    for name, m in presets().items():
        ambient, diffuse, specular, shininess = table[name]
        assert tuple(float(x) for x in ambient.split(",")) == m.ambient, name
        assert tuple(float(x) for x in diffuse.split(",")) == m.diffuse, name
        assert tuple(float(x) for x in specular.split(",")) == m.specular, name
        assert float(shininess) == m.shininess, name


def test_json_schema_is_json_with_every_variant():
    schema = scene_json_schema()
    text = json.dumps(schema, allow_nan=False)
    assert json.loads(text) == schema
    assert schema["$schema"].startswith("https://json-schema.org/draft/2020-12")
    assert schema["type"] == "object"
    defs = schema["$defs"]
    for name in ("Camera", "PointLight", "DirectionalLight", "Material", "Sphere", "Plane",
                 "Triangle", "Mesh", "RenderSettings", "Output"):  # fmt: skip
        assert name in defs, name
        assert defs[name]["additionalProperties"] is False, name
    objects = schema["properties"]["objects"]["items"]
    assert objects["discriminator"]["propertyName"] == "type"
    assert set(objects["discriminator"]["mapping"]) == {"sphere", "plane", "triangle", "mesh"}
    lights = schema["properties"]["lights"]["items"]
    assert set(lights["discriminator"]["mapping"]) == {"point", "directional"}
    assert set(schema["required"]) == {"version", "camera", "objects"}
    assert schema["properties"]["version"]["const"] == 1
    position = defs["PointLight"]["properties"]["position"]
    assert position["minItems"] == position["maxItems"] == 3


def test_json_schema_is_a_valid_schema_accepting_the_examples():
    jsonschema = pytest.importorskip("jsonschema")
    schema = scene_json_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    validator = jsonschema.Draft202012Validator(schema)
    for path in EXAMPLES:
        validator.validate(json.loads(path.read_text()))
    assert not validator.is_valid(doc(**{"objects.0.radius": 0}))
    assert not validator.is_valid(doc(fog=1))


def test_models_accept_tuples_and_numpy_arrays_from_python_code():
    np = pytest.importorskip("numpy")
    s = Sphere(
        type="sphere", center=np.array([1.0, 2.0, 3.0]), radius=np.float64(2), material="brass"
    )
    assert s.center == (1.0, 2.0, 3.0)
    t = Triangle(type="triangle", vertices=((0, 0, 0), (1, 0, 0), (0, 1, 0)), material="ruby")
    assert t.vertices[2] == (0.0, 1.0, 0.0)
    refused(doc(**{"objects.0.center": "abc"}), "objects[0].center", "list of 3 numbers", "string")


def test_constructing_models_directly_validates_too():
    with pytest.raises(ValueError):
        Sphere(type="sphere", center=(0, 0, 0), radius=0, material="brass")
    with pytest.raises(ValueError):
        Camera(position=(0, 0, 0), look_at=(0, 0, 0), width=1, height=1)


# ---------------------------------------------------------------------------
# Revision 2: vertex normals, transforms, file and asset meshes

np = pytest.importorskip("numpy")

ASSET = "sha256:" + "0123456789abcdef" * 4
SCALE2 = [[2, 0, 0, 1], [0, 2, 0, 2], [0, 0, 2, 3]]


@pytest.mark.parametrize(
    "changes, path, fragments",
    [
        ({"objects.3.vertices": [[0, 0, 0], [1, 0, True], [0, 1, 0], [0, 0, 1]]}, "objects[3].vertices[1][2]", ["number", "true"]),
        ({"objects.3.vertices": [[0, 0, 0], [1, 0, "1"], [0, 1, 0], [0, 0, 1]]}, "objects[3].vertices[1][2]", ["number"]),
        ({"objects.3.vertices": [[0, 0, 0], [1, 0, 1e999], [0, 1, 0], [0, 0, 1]]}, "objects[3].vertices[1][2]", ["finite"]),
        ({"objects.3.vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, [1]]]}, "objects[3].vertices[3][2]", ["number"]),
        ({"objects.3.vertices": "abc"}, "objects[3].vertices", ["list"]),
        ({"objects.3.faces": [[0, 1, True]]}, "objects[3].faces[0][2]", ["whole number"]),
        ({"objects.3.faces": [[0, 1, 2], [0, 1, 10**30]]}, "objects[3].faces[1][2]", ["out of range"]),
        ({"objects.3.normals": [[0, 0, 1]] * 3}, "objects[3].normals", ["3 vectors", "one per vertex (4)"]),
        ({"objects.3.normals": [[0, 0, 1]] * 3 + [[0, 0, 0]]}, "objects[3].normals[3]", ["non-zero"]),
        ({"objects.3.normals": [[0, 0, 1]] * 3 + [[0, 0, False]]}, "objects[3].normals[3][2]", ["number"]),
        ({"objects.3.asset": ASSET}, "objects[3].asset", ["one source"]),
        ({"objects.3.faces": ...}, "objects[3].faces", ["required"]),
        ({"objects.3": {"type": "mesh", "material": "jade"}}, "objects[3].vertices", ["required", "asset", "file"]),
        ({"objects.3": {"type": "mesh", "asset": "sha256:ABC", "material": "jade"}}, "objects[3].asset", ["sha256", "64"]),
        ({"objects.3": {"type": "mesh", "asset": "md5:" + "0" * 32, "material": "jade"}}, "objects[3].asset", ["sha256"]),
        ({"objects.3": {"type": "mesh", "asset": ASSET, "file": "a.ply", "material": "jade"}}, "objects[3].file", ["one source"]),
        ({"objects.3": {"type": "mesh", "asset": ASSET, "normals": [[0, 0, 1]] * 3, "material": "jade"}}, "objects[3].normals", ["from the file"]),
        ({"objects.3": {"type": "mesh", "file": "../up.ply", "material": "jade"}}, "objects[3].file", ["relative", ".."]),
        ({"objects.3": {"type": "mesh", "file": "a/../../up.ply", "material": "jade"}}, "objects[3].file", ["relative"]),
        ({"objects.3": {"type": "mesh", "file": "/etc/mesh.ply", "material": "jade"}}, "objects[3].file", ["no leading /"]),
        ({"objects.3": {"type": "mesh", "file": "C:\\mesh.ply", "material": "jade"}}, "objects[3].file", ["relative"]),
        ({"objects.3": {"type": "mesh", "file": ".hidden.ply", "material": "jade"}}, "objects[3].file", ["dot"]),
        ({"objects.3": {"type": "mesh", "file": "a" * 300 + ".ply", "material": "jade"}}, "objects[3].file", ["255"]),
        ({"objects.3": {"type": "mesh", "file": "mesh.stl", "material": "jade"}}, "objects[3].file", [".ply", ".glb"]),
        ({"objects.0.transform": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]]}, "objects[0].transform", ["invertible"]),
        ({"objects.0.transform": [[1, 0, 0, 0], [0, 1, 0, 0], [1, 1, 1e-13, 0]]}, "objects[0].transform", ["invertible", "1e-12"]),
        ({"objects.2.transform": [[1, 2, 3, 0], [2, 4, 6, 0], [0, 0, 1, 0]]}, "objects[2].transform", ["invertible"]),
        ({"objects.0.transform": [[1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]}, "objects[0].transform[0]", ["row of 4"]),
        ({"objects.0.transform": [[1, 0, 0, 0], [0, 1, 0, 0]]}, "objects[0].transform", ["3 rows"]),
        ({"objects.0.transform": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, True]]}, "objects[0].transform[2][3]", ["number"]),
        ({"objects.3.transform": [[1e308, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], "objects.3.vertices": [[0, 0, 0], [10, 0, 0], [0, 1, 0], [0, 0, 1]]}, "objects[3].transform", ["float64 range"]),
        ({"objects.1.transform": SCALE2}, "objects[1].transform", ["not a field"]),
    ],
)  # fmt: skip
def test_revision2_refusals_name_the_field(changes, path, fragments):
    refused(doc(**changes), path, *fragments)


def test_transform_test_is_relative_to_scale():
    """A tiny or huge uniform scale, a mirror and a strong non-uniform scale are all invertible."""
    for k in (1e-9, 1e-300, 1e9):
        parse_scene(doc(**{"objects.0.transform": [[k, 0, 0, 0], [0, k, 0, 0], [0, 0, k, 0]]}))
    parse_scene(doc(**{"objects.0.transform": [[-1, 0, 0, 0], [0, 1e-6, 0, 0], [0, 0, 1e6, 0]]}))


def test_transformed_triangle_and_mesh_vertices():
    scene = parse_scene(doc(**{"objects.2.transform": SCALE2, "objects.3.transform": SCALE2}))
    assert scene.objects[2].world_vertices().tolist() == [[1, 2, 3], [3, 2, 3], [1, 4, 3]]
    tris = scene.objects[3].triangle_array()
    assert tris.shape == (2, 3, 3)
    assert tris[1].tolist() == [[1, 2, 3], [3, 2, 3], [1, 2, 5]]
    assert scene.objects[3].triangles()[1] == ((1.0, 2.0, 3.0), (3.0, 2.0, 3.0), (1.0, 2.0, 5.0))


def test_normals_are_transformed_by_the_inverse_transpose():
    shear = [[1, 1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]
    normals = [[0, 1, 0], [0, 1, 0], [0, 0, 2], [1, 0, 0]]
    scene = parse_scene(doc(**{"objects.3.normals": normals, "objects.3.transform": shear}))
    corner = scene.objects[3].normal_array()  # (faces, 3 corners, 3)
    # The shear x += y has M⁻¹ = [[1, -1, 0], [0, 1, 0], [0, 0, 1]]: the plane y = 0 maps to
    # itself (normal (0, 1, 0) kept), the plane x = 0 to x = y (normal (1, -1, 0) / √2).
    np.testing.assert_allclose(corner[0, 0], [0, 1, 0])
    np.testing.assert_allclose(corner[1, 2], np.array([1, -1, 0]) / math.sqrt(2))
    np.testing.assert_allclose(corner[0, 2], [0, 0, 1])
    # the transformed normal stays perpendicular to the transformed surface
    tri = scene.objects[3].triangle_array()[0]
    assert abs(np.dot(corner[0, 2], np.cross(tri[1] - tri[0], tri[2] - tri[0]))) > 0


def test_inline_mesh_arrays_and_shape_keys():
    scene = parse_scene(doc())
    mesh = scene.objects[3]
    assert mesh.vertices.dtype == np.float64 and mesh.vertices.shape == (4, 3)
    assert mesh.faces.dtype == np.int64 and mesh.faces.shape == (2, 3)
    assert not mesh.vertices.flags.writeable
    same = parse_scene(doc(**{"objects.3.transform": SCALE2})).objects[3]
    other = parse_scene(doc(**{"objects.3.faces": [[0, 1, 2]]})).objects[3]
    smooth = parse_scene(doc(**{"objects.3.normals": [[0, 0, 1]] * 4})).objects[3]
    assert mesh.shape_key == same.shape_key  # an instance: same arrays, other transform
    assert len({mesh.shape_key, other.shape_key, smooth.shape_key}) == 3
    asset = parse_scene(doc(**{"objects.3": {"type": "mesh", "asset": ASSET, "material": "jade"}}))
    assert asset.objects[3].shape_key == ASSET and not asset.objects[3].resolved
    with pytest.raises(ValueError, match="resolve_meshes"):
        asset.objects[3].triangle_array()


def test_scenes_with_meshes_compare_and_hash():
    a, b = parse_scene(BASE), parse_scene(BASE)
    assert a == b and hash(a.objects[3]) == hash(b.objects[3])
    assert a != parse_scene(doc(**{"objects.3.faces": [[0, 1, 2]]}))
    assert a != parse_scene(doc(**{"objects.3.transform": SCALE2}))


def test_numpy_arrays_from_python_code_are_accepted_and_checked():
    mesh = Mesh(
        type="mesh",
        vertices=np.eye(3),
        faces=np.array([[0, 1, 2]], np.int32),
        normals=np.ones((3, 3), np.float32),
        material="brass",
    )
    assert mesh.faces.dtype == np.int64 and mesh.normals.dtype == np.float64
    with pytest.raises(ValueError, match="finite"):
        Mesh(type="mesh", vertices=np.full((3, 3), np.nan), faces=[[0, 1, 2]], material="brass")


def test_model_dump_round_trips_revision2_fields():
    data = doc(**{"objects.3.normals": [[0, 0, 1]] * 4, "objects.0.transform": SCALE2})
    scene = parse_scene(data)
    dumped = json.loads(json.dumps(scene.model_dump(mode="json")))
    assert dumped["objects"][3]["normals"] == [[0.0, 0.0, 1.0]] * 4
    again = parse_scene(dumped)
    assert again.objects[3].shape_key == scene.objects[3].shape_key
    assert again.objects[0].transform == scene.objects[0].transform
    # a scene without Revision 2 fields dumps exactly as before: no new keys, no nulls
    plain = parse_scene(BASE).model_dump(mode="json")
    assert [set(o) for o in plain["objects"]] == [set(o) for o in BASE["objects"]]


def test_limits_count_shapes_once_and_name_the_field():
    mesh = BASE["objects"][3]
    instances = [dict(mesh, transform=[[1, 0, 0, k], [0, 1, 0, 0], [0, 0, 1, 0]]) for k in range(5)]
    data = doc(objects=instances)
    scene = parse_scene(data, SceneLimits(max_primitives=2, max_vertices=4))
    assert scene.primitive_count == 2 and scene.vertex_count == 4
    refused(data, "objects", "4 mesh vertices", "max_vertices", limits=SceneLimits(max_vertices=3))
    other = doc(objects=[mesh, dict(mesh, faces=[[0, 1, 2]])])
    refused(
        other, "objects", "3 primitives", "each shape once", limits=SceneLimits(max_primitives=2)
    )
    refused(other, "objects", "8 mesh vertices", "max_vertices", limits=SceneLimits(max_vertices=7))


def test_image_side_limit():
    refused(doc(**{"camera.width": 16385, "camera.height": 1}), "camera.width", "16385", "16384", "max_image_side")  # fmt: skip
    refused(doc(**{"camera.width": 1, "camera.height": 40000}), "camera.height", "max_image_side")
    # 2^27 x 1 is within the pixel limit but far over the side limit
    refused(doc(**{"camera.width": 1 << 27, "camera.height": 1}), "camera.width", "max_image_side")
    parse_scene(doc(**{"camera.width": 16384, "camera.height": 16}))


def test_vertex_only_mesh_is_refused_by_the_vertex_limit():
    """The reliability issue's 1.5 M vertices and 1 face: counted, refused with the limit's name."""
    vertices = np.zeros((30_000, 3))
    vertices[:3] = np.eye(3)
    data = doc(**{"objects.3.vertices": vertices.tolist(), "objects.3.faces": [[0, 1, 2]]})
    refused(data, "objects", "30000 mesh vertices", "max_vertices", limits=SceneLimits(max_vertices=20_000))  # fmt: skip


def test_schema_has_revision2_fields():
    schema = scene_json_schema()
    defs = schema["$defs"]
    assert {"normals", "transform", "asset", "file"} <= set(defs["Mesh"]["properties"])
    assert (
        "transform" in defs["Sphere"]["properties"]
        and "transform" in defs["Triangle"]["properties"]
    )
    assert defs["Mesh"]["properties"]["asset"]["anyOf"][0]["pattern"].startswith("^sha256")


def test_large_inline_mesh_validates_without_a_per_face_python_loop():
    """40 000 faces parse well under the old per-face cost (about 5 µs a face, 0.2 s)."""
    import time

    n = 20_000
    vertices = np.random.default_rng(7).random((n, 3)).tolist()
    faces = np.random.default_rng(8).integers(0, n, (2 * n, 3)).tolist()
    data = json.dumps(doc(**{"objects.3.vertices": vertices, "objects.3.faces": faces}))
    start = time.perf_counter()
    scene = parse_scene(data)
    elapsed = time.perf_counter() - start
    assert len(scene.objects[3].faces) == 2 * n
    kept = scene.objects[3].triangle_array()
    assert 0 < len(kept) <= 2 * n
    assert elapsed < 2.0, elapsed  # generous: the machine is shared


# ---------------------------------------------------------------------------
# The schema and the parser agree (each case a disagreement the API fuzz test found)


def _agree(data) -> bool:
    """Assert that the JSON schema and parse_scene agree on ``data``; their verdict."""
    valid, errors = verdicts(data)
    assert valid == (not errors), f"schema says {valid}, parser: {errors or 'valid'}"
    return valid


WHOLE = {
    "version": 1.0,
    "camera.width": 64.0,
    "camera.height": 4.8e1,
    "render.samples_per_pixel": 4.0,
    "render.max_depth": 2.0,
    "objects.3.faces": [[0.0, 1, 2], [0, 1.0, 3.0]],
}


def test_whole_floats_are_read_as_integers():
    as_ints = parse_scene(doc(**{k: v if k == "objects.3.faces" else int(v) for k, v in WHOLE.items()}))  # fmt: skip
    scene = parse_scene(json.dumps(doc(**WHOLE)))
    assert scene.model_dump() == as_ints.model_dump()
    assert type(scene.camera.width) is int and scene.camera.height == 48
    assert scene.render.grid == 2 and type(scene.render.max_depth) is int
    assert scene.objects[3].faces.dtype == np.int64
    assert scene.objects[3].faces.tolist() == [[0, 1, 2], [0, 1, 3]]
    assert scene.objects[3].shape_key == as_ints.objects[3].shape_key
    assert _agree(doc(**WHOLE))


@pytest.mark.parametrize(
    "changes",
    [{k: v} for k, v in WHOLE.items()]
    + [{"camera.width": 64.5}, {"camera.width": True}, {"render.max_depth": 2.5}, {"version": 1.5}]
    + [{"objects.3.faces": [[0, 1, 2.5]]}, {"objects.3.faces": [[0, 1, True]]}],
)
def test_schema_and_parser_agree_on_integers(changes):
    _agree(doc(**changes))


def test_schema_and_parser_agree_on_samples_per_pixel():
    for n in range(0, 260):
        assert _agree(doc(**{"render.samples_per_pixel": n})) == (math.isqrt(n) ** 2 == n > 0), n


@pytest.mark.parametrize("name", ["ç", "bad name", "", "m" * 65, "a/b", "x\n", "floor", "a.B-9_z"])
def test_schema_and_parser_agree_on_material_names(name):
    assert _agree(doc(materials={"floor": MATERIAL, name: MATERIAL})) == (
        name in ("floor", "a.B-9_z")
    )


_TRI = {"vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": [[0, 1, 2]]}


@pytest.mark.parametrize(
    "mesh, ok",
    [
        (_TRI, True),
        ({**_TRI, "normals": [[0, 0, 1]] * 3}, True),
        ({**_TRI, "asset": None, "file": None, "transform": None}, True),
        ({"asset": ASSET}, True),
        ({"asset": ASSET, "file": None}, True),
        ({"file": "m/a.PLY"}, True),
        ({"file": "a.glb", "asset": None}, True),
        ({}, False),
        ({"vertices": _TRI["vertices"]}, False),
        ({"faces": _TRI["faces"]}, False),
        ({**_TRI, "asset": ASSET}, False),
        ({"vertices": _TRI["vertices"], "asset": ASSET}, False),
        ({"faces": _TRI["faces"], "file": "a.obj"}, False),
        ({"asset": ASSET, "file": "a.obj"}, False),
        ({"asset": ASSET, "normals": [[0, 0, 1]] * 3}, False),
        ({"file": "a.stl"}, False),
        ({"file": "a.ply.txt"}, False),
        ({"file": "ply"}, False),
        ({"vertices": [], "faces": [[0, 1, 2]]}, False),
        ({"vertices": _TRI["vertices"][:2], "faces": [[0, 1, 1]]}, False),
        ({**_TRI, "faces": []}, False),
        ({**_TRI, "normals": []}, False),
        ({"asset": None}, False),
    ],
)
def test_schema_and_parser_agree_on_mesh_sources(mesh, ok):
    assert _agree(doc(**{"objects.3": {"type": "mesh", "material": "jade", **mesh}})) == ok
