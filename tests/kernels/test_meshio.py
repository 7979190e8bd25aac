"""Mesh files (kernels/meshio.py): each format, the scene resolver, hostile and broken files.

Files are made here with trimesh's exporters (or written by hand), so each
test states exactly what the file holds.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import resource
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from kernels.meshio import MeshFileError, MeshFileLimits, read_mesh, sniff_format
from kernels.meshresolve import resolve_meshes
from kernels.reference import render_reference
from kernels.scene import SceneError, SceneLimits, parse_scene

ICO = trimesh.creation.icosphere(subdivisions=2)  # 162 vertices, 320 faces
EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def ply(encoding="binary", normals=True, mesh=ICO) -> bytes:
    return trimesh.exchange.ply.export_ply(mesh, encoding=encoding, vertex_normal=normals)


def glb(scene=None) -> bytes:
    return trimesh.exchange.gltf.export_glb(scene or trimesh.Scene(ICO), include_normals=True)


def gltf_embedded(scene=None) -> bytes:
    """A .gltf with its buffers as data: URIs (trimesh writes them as separate files)."""
    files = trimesh.exchange.gltf.export_gltf(scene or trimesh.Scene(ICO), include_normals=True)
    doc = json.loads(files["model.gltf"])
    for buf in doc["buffers"]:
        data = files[buf["uri"]]
        buf["uri"] = "data:application/octet-stream;base64," + base64.b64encode(data).decode()
    return json.dumps(doc).encode()


def same_triangles(data, mesh=ICO, atol=1e-6):
    """The file's triangles are the mesh's, as sets of vertex triples (order aside)."""
    got = np.sort(data.vertices[data.faces].reshape(-1, 9).round(5), axis=0)
    want = np.sort(np.asarray(mesh.vertices)[mesh.faces].reshape(-1, 9).round(5), axis=0)
    np.testing.assert_allclose(got, want, atol=atol)


# -- each format ------------------------------------------------------------------


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_ply(encoding):
    data = read_mesh(ply(encoding), "ply")
    assert data.vertices.shape == (162, 3) and data.faces.shape == (320, 3)
    assert data.normals is not None
    same_triangles(data, atol=1e-6)  # PLY stores float32
    np.testing.assert_allclose(np.linalg.norm(data.normals, axis=1), 1, atol=1e-6)
    assert read_mesh(ply(encoding, normals=False), "ply").normals is None


def test_ply_polygons_are_fan_triangulated():
    text = b"""ply
format ascii 1.0
element vertex 5
property float x
property float y
property float z
element face 1
property list uchar int vertex_indices
end_header
0 0 0
1 0 0
1 1 0
0.5 1.5 0
0 1 0
5 0 1 2 3 4
"""
    data = read_mesh(text, "ply")
    assert data.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 3, 4]]


def test_obj_polygons_and_per_corner_normals():
    """A pentagon (fan: 3 triangles) with normal 1, a triangle sharing corners with normal 2.

    Where the two faces share a position with different normals, the corner
    gets its own vertex: every face's corners carry their own normal.
    """
    text = b"""# hand-written
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v -0.5 0.5 0
vn 0 0 1
vn 0 1 0
f 1//1 2//1 3//1 4//1 5//1
f 1//2 2//2 4//2
"""
    data = read_mesh(text, "obj")
    tris = data.vertices[data.faces]
    corner_normals = data.normals[data.faces]
    assert len(tris) == 4
    pentagon = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [-0.5, 0.5, 0]]
    fan = {
        tuple(map(tuple, np.array([pentagon[0], pentagon[i], pentagon[i + 1]]))) for i in (1, 2, 3)
    }
    got = {tuple(map(tuple, t)) for t in tris.tolist()}
    assert fan <= got
    for t, n in zip(tris.tolist(), corner_normals.tolist(), strict=True):
        expected = [0, 1, 0] if t == [[0, 0, 0], [1, 0, 0], [0, 1, 0]] else [0, 0, 1]
        assert n == [expected] * 3, (t, n)


def test_obj_relative_indices_count_back_from_the_latest_vertex():
    text = b"""v 0 0 0
v 1 0 0
v 0 1 0
vn 0 0 1
f -3//-1 -2//-1 -1//-1
v 5 5 5
v 6 5 5
v 5 6 5
f -3 -2 -1
"""
    data = read_mesh(text, "obj")
    got = sorted(data.vertices[data.faces].tolist())
    assert got == [[[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[5, 5, 5], [6, 5, 5], [5, 6, 5]]]


def test_obj_export_round_trip():
    text = trimesh.exchange.obj.export_obj(ICO, include_normals=True).encode()
    data = read_mesh(text, "obj")
    same_triangles(data)
    assert data.normals is not None


@pytest.mark.parametrize("maker", [glb, gltf_embedded], ids=["glb", "gltf"])
def test_gltf(maker):
    data = read_mesh(maker(), "glb" if maker is glb else "gltf")
    same_triangles(data)
    assert data.normals is not None


def test_gltf_node_transforms_are_applied():
    """A box at x = 10 and, as its child, a box scaled by 2 (world: x from 9 to 11)."""
    s = trimesh.Scene()
    box = trimesh.creation.box()
    s.add_geometry(box, node_name="a", geom_name="a", transform=trimesh.transformations.translation_matrix([10, 0, 0]))  # fmt: skip
    s.add_geometry(box, node_name="b", geom_name="b", parent_node_name="a", transform=trimesh.transformations.scale_matrix(2.0))  # fmt: skip
    rot = trimesh.transformations.rotation_matrix(math.pi / 2, [0, 0, 1])
    s.add_geometry(box, node_name="c", geom_name="c", transform=rot @ trimesh.transformations.scale_matrix(3.0))  # fmt: skip
    data = read_mesh(glb(s), "glb")
    assert data.faces.shape == (36, 3)
    parts = data.vertices.reshape(3, -1, 3)  # the nodes in some order
    lows = sorted(tuple(np.round(part.min(0), 9)) for part in parts)
    assert lows == [(-1.5, -1.5, -1.5), (9.0, -1.0, -1.0), (9.5, -0.5, -0.5)]


def test_sniffing():
    assert sniff_format(glb()) == "glb"
    assert sniff_format(ply()) == "ply"
    assert sniff_format(gltf_embedded()) == "gltf"
    assert sniff_format(b"v 0 0 0\n") == "obj"
    assert sniff_format(b"", "Mesh.PLY") == "ply"


# -- refusals ----------------------------------------------------------------------


def test_external_gltf_uris_are_refused():
    doc = json.loads(gltf_embedded())
    doc["buffers"][0]["uri"] = "../../etc/passwd"
    with pytest.raises(MeshFileError, match=r"glTF: buffers\[0\].uri names an external file"):
        read_mesh(json.dumps(doc).encode(), "gltf")
    doc["buffers"][0]["uri"] = "https://example.invalid/x.bin"
    with pytest.raises(MeshFileError, match="external"):
        read_mesh(json.dumps(doc).encode(), "gltf")


def test_counts_over_the_limits_are_refused_before_reading():
    small = MeshFileLimits(max_vertices=100, max_faces=1000)
    with pytest.raises(MeshFileError, match="PLY: header declares 162 vertex elements, over the limit of 100"):  # fmt: skip
        read_mesh(ply(), "ply", limits=small)
    huge = ply("binary").replace(b"element vertex 162", b"element vertex 999999999")
    with pytest.raises(MeshFileError, match="over the limit"):
        read_mesh(huge, "ply")
    lying = ply("binary").replace(b"element face 320", b"element face 9999999")
    with pytest.raises(MeshFileError, match=r"truncated.*9999999 face.*at byte \d+"):
        read_mesh(lying, "ply")
    with pytest.raises(MeshFileError, match="OBJ: 162 vertices exceed the limit of 100"):
        read_mesh(trimesh.exchange.obj.export_obj(ICO).encode(), "obj", limits=small)
    with pytest.raises(MeshFileError, match="bytes exceed the limit"):
        read_mesh(glb(), "glb", limits=MeshFileLimits(max_bytes=1000))
    doc = json.loads(gltf_embedded())
    doc["accessors"][0]["count"] = 10**12
    with pytest.raises(MeshFileError, match=r"accessors\[0\].count"):
        read_mesh(json.dumps(doc).encode(), "gltf")
    doc["accessors"][0]["count"] = 10_000_000  # within the count limit, far beyond the file
    with pytest.raises(MeshFileError, match=r"accessors\[0\] needs \d+ bytes, more than the file"):
        read_mesh(json.dumps(doc).encode(), "gltf")


@pytest.mark.parametrize(
    "data, fmt, fragment",
    [
        (b"", "ply", "empty"),
        (b"plx\n", "ply", "byte 0"),
        (b"ply\nformat ascii 1.0\n" + b"comment x\n" * 8000, "ply", "end_header"),
        (b"ply\nformat ascii 1.0\nelement vertex many\nend_header\n", "ply", "line 3"),
        (b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "obj", "no faces"),
        (b"v 0 0 0\n\xff\xfe f 1 2 3\n", "obj", "line 2 (byte 8)"),
        (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "obj", "index 8 is out of bounds"),
        (b"v 0 0 0\nv 1 0 nan\nv 0 1 0\nf 1 2 3\n", "obj", "non-finite"),
        (b"glTF\x01\x00\x00\x00" + b"\x00" * 12, "glb", "version 1"),
        (b"glTF\x02\x00\x00\x00\xff\x00\x00\x00" + b"\x00" * 8, "glb", "byte 8"),
        (b"[" * 100000 + b"]" * 100000, "gltf", "JSON"),
        (b'{"asset": {"version": "2.0"}}', "gltf", "no triangle"),
        (b"x", "stl", "unknown mesh format"),
    ],
)
def test_broken_files_name_format_and_place(data, fmt, fragment):
    with pytest.raises(MeshFileError) as info:
        read_mesh(data, fmt)
    assert fragment in str(info.value), str(info.value)
    label = {"gltf": "glTF", "stl": "STL"}.get(fmt, fmt.upper())
    assert str(info.value).startswith(label + ":")


# -- fuzzing --------------------------------------------------------------------------


def _samples() -> dict[str, bytes]:
    return {
        "ply": ply("binary"),
        "ply-ascii": ply("ascii"),
        "obj": trimesh.exchange.obj.export_obj(ICO, include_normals=True).encode(),
        "glb": glb(),
        "gltf": gltf_embedded(),
    }


def _fuzz_one(data: bytes, fmt: str) -> str:
    """Read a damaged file: a valid mesh or a MeshFileError, never anything else."""
    start = time.perf_counter()
    try:
        mesh = read_mesh(data, fmt)
    except MeshFileError as exc:
        assert str(exc).split(":")[0] in ("PLY", "OBJ", "GLB", "glTF")
        outcome = "error"
    else:
        assert mesh.faces.ndim == 2 and mesh.faces.shape[1] == 3
        assert ((mesh.faces >= 0) & (mesh.faces < len(mesh.vertices))).all()
        assert np.isfinite(mesh.vertices).all()
        outcome = "mesh"
    assert time.perf_counter() - start < 5, "a damaged file must not take long"
    return outcome


@pytest.mark.parametrize("name", ["ply", "ply-ascii", "obj", "glb", "gltf"])
def test_fuzz_truncated_and_mutated(name):
    data = _samples()[name]
    fmt = name.split("-")[0]
    rng = np.random.default_rng(20261215)
    outcomes = []
    before = peak_mib()
    # truncations at 40 offsets spread over the file, the header included
    for cut in np.unique(np.linspace(0, len(data) - 1, 40).astype(int)):
        outcomes.append(_fuzz_one(data[:cut], fmt))
    # 60 mutants: 1 to 8 random bytes replaced by random values
    for _ in range(60):
        buf = bytearray(data)
        for pos in rng.integers(0, len(buf), rng.integers(1, 9)):
            buf[pos] = int(rng.integers(0, 256))
        outcomes.append(_fuzz_one(bytes(buf), fmt))
    assert "error" in outcomes
    assert peak_mib() - before < 200, "a damaged file of 60 KiB must not allocate much"


def test_fuzz_header_numbers():
    """Counts and lengths in headers replaced by extreme values: no big allocation."""
    before = peak_mib()
    data = ply("binary")
    for count in (b"0", b"1", b"4294967295", b"18446744073709551616", b"-1"):
        _fuzz_one(data.replace(b"element vertex 162", b"element vertex " + count), "ply")
    g = bytearray(glb())
    for value in (0, 1, 2**31, 2**32 - 1):
        for offset in (8, 12):  # the total length, the JSON chunk length
            buf = bytearray(g)
            buf[offset : offset + 4] = value.to_bytes(4, "little")
            _fuzz_one(bytes(buf), "glb")
    assert peak_mib() - before < 200


# -- the scene resolver -------------------------------------------------------------------


def mesh_scene(objects):
    return {
        "version": 1,
        "camera": {"position": [0, 0, 4], "look_at": [0, 0, 0], "width": 16, "height": 12},
        "lights": [{"type": "point", "position": [2, 3, 4]}],
        "objects": objects,
    }


def test_resolve_file_and_asset_meshes(tmp_path):
    (tmp_path / "meshes").mkdir()
    content = ply()
    (tmp_path / "meshes" / "ico.ply").write_bytes(content)
    asset_id = "sha256:" + hashlib.sha256(content).hexdigest()
    objects = [
        {"type": "mesh", "file": "meshes/ico.ply", "material": "brass"},
        {"type": "mesh", "asset": asset_id, "material": "jade",
         "transform": [[0.5, 0, 0, 1], [0, 0.5, 0, 0], [0, 0, 0.5, 0]]},
    ]  # fmt: skip
    scene = parse_scene(mesh_scene(objects))
    assert scene.primitive_count == 0  # nothing read yet
    calls = []

    def assets(key):
        calls.append(key)
        return content

    resolved = resolve_meshes(scene, base_dir=tmp_path, assets=assets)
    a, b = resolved.objects
    assert a.resolved and b.resolved and calls == [asset_id]
    assert a.shape_key == b.shape_key == asset_id  # one shape: counted once
    assert resolved.primitive_count == 320 and resolved.vertex_count == 162
    np.testing.assert_allclose(b.triangle_array(), a.triangle_array() * 0.5 + [1, 0, 0])
    assert b.normal_array() is not None
    image = render_reference(resolved)
    assert np.isfinite(image).all() and image.max() > 0.1
    with pytest.raises(SceneError, match="max_primitives"):
        resolve_meshes(scene, base_dir=tmp_path, assets=assets, limits=SceneLimits(max_primitives=319))  # fmt: skip


def test_resolver_errors_name_the_field(tmp_path):
    outside = tmp_path / "outside.ply"
    outside.write_bytes(ply())
    (tmp_path / "scene").mkdir()
    (tmp_path / "scene" / "link.ply").symlink_to(outside)
    (tmp_path / "scene" / "bad.obj").write_bytes(b"v 0 0 0\n")
    objects = [
        {"type": "mesh", "file": "link.ply", "material": "brass"},
        {"type": "mesh", "file": "missing.glb", "material": "brass"},
        {"type": "mesh", "file": "bad.obj", "material": "brass"},
        {"type": "mesh", "asset": "sha256:" + "0" * 64, "material": "brass"},
    ]
    scene = parse_scene(mesh_scene(objects))

    def no_assets(key):
        raise KeyError(key)

    with pytest.raises(SceneError) as info:
        resolve_meshes(scene, base_dir=tmp_path / "scene", assets=no_assets)
    errors = {e.path: e.message for e in info.value.errors}
    assert "outside the scene's folder" in errors["objects[0].file"]
    assert "no file 'missing.glb'" in errors["objects[1].file"]
    assert errors["objects[2].file"].startswith("OBJ: no faces")
    assert "unknown asset" in errors["objects[3].asset"]
    with pytest.raises(SceneError, match="brass render"):
        resolve_meshes(parse_scene(mesh_scene(objects[:1])))


def test_example_meshes_are_small_and_resolve():
    sizes = {p.name: p.stat().st_size for p in (EXAMPLES / "meshes").iterdir()}
    assert set(sizes) == {"icosphere.ply", "prism.obj", "knot.glb"}
    assert max(sizes.values()) < 200 * 1024
    scene = resolve_meshes(parse_scene((EXAMPLES / "meshes.json").read_bytes()), base_dir=EXAMPLES)
    counts = [len(o.arrays.faces) for o in scene.objects if getattr(o, "file", None)]
    assert counts == [1280, 20, 1536]  # the prism: 6 quads and 2 hexagons, fan-triangulated
    assert all(o.arrays.normals is not None for o in scene.objects if getattr(o, "file", None))
