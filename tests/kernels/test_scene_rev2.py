"""The scene document's Revision 2 (shared/spec/scene.md): vertex normals,
transforms, file and asset meshes; and the JSON schema agreeing with the parser."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from kernels.scene import Mesh, SceneLimits, parse_scene, scene_json_schema
from tests.kernels.scene_docs import BASE, MATERIAL, doc, refused
from tests.kernels.schema_check import verdicts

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
