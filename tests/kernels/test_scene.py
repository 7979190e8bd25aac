"""The scene document (shared/spec/scene.md): every validation rule, defaults, limits."""

from __future__ import annotations

import json
import math

import pytest

from kernels.scene import (
    DirectionalLight,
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
)
from tests.kernels.scene_docs import BASE, MATERIAL, doc, errors_of, refused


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
