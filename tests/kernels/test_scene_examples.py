"""Presets (shared/spec/materials.json), the example scenes and the JSON schema."""

from __future__ import annotations

import json

import pytest

from kernels.scene import (
    Camera,
    DirectionalLight,
    Material,
    Mesh,
    Plane,
    PointLight,
    Sphere,
    Triangle,
    parse_scene,
    presets,
    scene_json_schema,
)
from tests.kernels.scene_docs import BASE, EXAMPLES, MATERIAL, ROOT, doc, refused

SPEC_MATERIALS = ROOT.parent / "shared" / "spec" / "materials.json"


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
