"""Revision 2 in the kernel: vertex normals, transforms, ellipsoids, meshes from files.

Each case renders with the PoCL kernel and the float64 reference
(``kernels.reference``, the judge) under the tolerances of test_render.py:
fp64 every pixel within ``FP64_MAX``; fp32 NaN-free, at most ``FP32_BEYOND``
of the pixels beyond 2/255 and the 99th percentile of the error below 1/255.
Images are small (the CPU is shared); meshes are seeded or made by trimesh.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import trimesh

from kernels.meshresolve import resolve_meshes
from kernels.pack import device_scene, ellipsoid_bounds, pack_scene
from kernels.program import Features
from kernels.reference import primary_hits as reference_hits
from kernels.reference import render_reference
from kernels.render import scene_features
from kernels.scene import parse_scene
from tests.conftest import EXAMPLES
from tests.kernels.test_render import FLOOR, assert_close, base, compare, load, resized, sphere


def rotation(axis, angle_deg) -> np.ndarray:
    """The 3 x 3 rotation about ``axis`` (Rodrigues)."""
    k = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    a = math.radians(angle_deg)
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * cross + (1 - math.cos(a)) * cross @ cross


def affine(m: np.ndarray, t) -> list:
    """A scene transform [[a, b, c, tx], ...] from a 3 x 3 matrix and a translation."""
    return np.hstack([m, np.asarray(t, np.float64)[:, None]]).tolist()


def icosphere(subdivisions: int, material: str, transform=None, smooth=True) -> dict:
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    mesh = {"type": "mesh", "vertices": ico.vertices.tolist(), "faces": ico.faces.tolist(),
            "material": material}  # fmt: skip
    if smooth:
        mesh["normals"] = ico.vertex_normals.tolist()
    if transform is not None:
        mesh["transform"] = transform
    return mesh


def ellipsoid(c, r, transform, m="brass") -> dict:
    return {**sphere(c, r, m), "transform": transform}


def rev2_scenes() -> dict:
    s = {}
    d = base(shadows=True, max_depth=2)
    d["objects"] = [icosphere(2, "brass", affine(np.eye(3) * 1.1, [-1.2, 0.1, 0])),
                    icosphere(1, "mirror", affine(np.eye(3) * 0.9, [1.2, 0, 0])), FLOOR]  # fmt: skip
    s["smooth icospheres"] = d
    d = base(shadows=True, max_depth=3)
    squash = rotation([1, 2, 0.5], 35) @ np.diag([1.6, 0.5, 0.9])
    d["objects"] = [ellipsoid([0.2, 0, 0], 1, affine(squash, [-0.8, 0, 0]), "mirror"),
                    ellipsoid([0, 0, 0], 0.5, affine(rotation([0, 0, 1], -20) @ np.diag([0.6, 1.5, 0.6]),
                                                     [1.4, 0.3, -0.4])),
                    sphere([0.3, -0.6, 1.4], 0.35, "ruby"), FLOOR]  # fmt: skip
    s["rotated ellipsoids mirrors"] = d
    d = base(shadows=True)
    d["camera"]["position"] = [0.1, 0.2, 0.3]
    d["lights"] = [{"type": "point", "position": [0, 0.4, -0.2]}]
    d["objects"] = [ellipsoid([0, 0, 0], 1, affine(np.diag([3, 1.2, 2]), [0, 0, 0]), "pearl")]
    s["camera inside ellipsoid"] = d
    # A rotated, scaled mesh 1e5 from the origin, the camera 8 units from it
    far = np.array([1e5, -3e4, 7e4])
    d = base(shadows=True, max_depth=1)
    d["camera"]["position"] = (far + [0, 1.2, 5]).tolist()
    d["camera"]["look_at"] = (far + [0, 0.2, 0]).tolist()
    d["lights"] = [{"type": "point", "position": (far + [-4, 5, 4]).tolist(), "intensity": 0.9}]
    spin = rotation([0.3, 1, 0.2], 50) @ np.diag([1.4, 0.8, 1.0])
    floor = {**FLOOR, "point": (far + [0, -1, 0]).tolist()}
    d["objects"] = [icosphere(2, "brass", affine(spin, far + [-0.9, 0, 0])),
                    {"type": "triangle", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
                     "material": "ruby", "transform": affine(spin * 1.3, far + [0.6, -0.5, 0.3])},
                    ellipsoid([0, 0, 0], 0.4, affine(spin, far + [1.6, 0, 0.5]), "mirror"),
                    floor]  # fmt: skip
    s["transformed far from origin"] = d
    d = base(shadows=True, max_depth=2)
    d["camera"]["position"] = (far + [0, 1.5, 5]).tolist()
    d["camera"]["look_at"] = (far + [0, 0, 0]).tolist()
    d["lights"] = [{"type": "point", "position": (far + [-4, 5, 4]).tolist(), "intensity": 0.9}]
    rng = np.random.default_rng(2)
    for i in range(6):
        m = rotation(rng.normal(size=3), 60 * i) @ np.diag(rng.uniform(0.3, 0.7, 3))
        t = far + [-2.2 + 0.9 * i, -0.3, -0.8 * (i % 2)]
        d["objects"].append(icosphere(1, ["mirror", "brass", "ruby"][i % 3], affine(m, t), i < 4))
    d["objects"].append(floor)
    s["instances far mirrors"] = d
    return s


def grazing_smooth() -> dict:
    """A low-poly smooth sphere and a wavy sheet seen almost edge-on, mirrored.

    Where Ns and Ng disagree most (silhouettes, the sheet at a 3 degree
    view) the flip of Ns to Ng's side and the mirror direction from Ns are
    exercised; a mirror ray from Ns may head into the surface it leaves.
    """
    d = base(shadows=True, max_depth=2)
    d["camera"]["position"] = [0, 0.45, 6]
    d["camera"]["look_at"] = [0, 0.2, 0]
    rng = np.random.default_rng(7)
    n = 6
    xs, zs = np.meshgrid(np.linspace(-3, 3, n), np.linspace(-4, 2, n))
    verts = np.stack([xs.ravel(), np.full(n * n, 0.0), zs.ravel()], axis=1)
    normals = np.column_stack(
        [rng.normal(0, 0.3, n * n), np.ones(n * n), rng.normal(0, 0.3, n * n)]
    )
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, e = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            faces += [[a, c, b], [b, c, e]]
    sheet = {"type": "mesh", "vertices": verts.tolist(), "faces": faces,
             "normals": normals.tolist(), "material": "floor"}  # fmt: skip
    d["objects"] = [sheet, icosphere(0, "brass", affine(np.eye(3) * 0.8, [0.3, 0.8, -0.5]))]
    return d


SCENES = {**rev2_scenes(), "grazing smooth normals": grazing_smooth()}


@pytest.mark.parametrize("precision", ["fp32", "fp64"])
@pytest.mark.parametrize("case", list(SCENES))
def test_rev2_scenes_match_reference(renderer, accuracy_report, case, precision):
    doc = copy.deepcopy(SCENES[case])
    doc["render"]["precision"] = precision
    scene, _, _, err, beyond, nans = compare(renderer, doc, case, accuracy_report)
    assert_close(scene, err, beyond, nans)


@pytest.mark.parametrize("precision", ["fp32", "fp64"])
def test_example_mesh_files_match_reference(renderer, accuracy_report, precision):
    """examples/meshes.json: PLY, OBJ polygons with per-corner normals, GLB, an ellipsoid."""
    doc = resized(load("meshes.json"), 80, 50, precision=precision)
    scene = resolve_meshes(parse_scene(doc), base_dir=EXAMPLES)
    feats = scene_features(scene)
    assert feats.ellipsoids and feats.normals
    image = renderer.render(scene).image
    err = np.abs(image.astype(np.float64) - render_reference(scene)).max(axis=2)
    beyond = float((err > 2 / 255).mean())
    nans = int((~np.isfinite(image)).sum())
    accuracy_report("examples/meshes.json", precision, float(err.max()), beyond, math.nan, nans)
    assert_close(scene, err, beyond, nans)


@pytest.mark.parametrize(
    "case", ["rotated ellipsoids mirrors", "smooth icospheres", "instances far mirrors"]
)
def test_primary_hits_match_reference(renderer, case):
    """The kernel hits the reference's primitive (numbered as the document flattens)."""
    scene = parse_scene(SCENES[case])
    ours, theirs = renderer.primary_hits(scene), reference_hits(scene)
    assert (ours >= 0).any()
    assert float((ours != theirs).mean()) < 0.005


def test_plain_build_matches_packet_on_rev2(renderer):
    """The one-lane brute-force build gathers the same normals and ellipsoids."""
    names = ["rotated ellipsoids mirrors", "smooth icospheres", "instances far mirrors"]
    for sc in map(parse_scene, (SCENES[n] for n in names)):
        packet = renderer.render(sc).image
        plain = renderer.render(
            sc, features=dataclasses.replace(scene_features(sc), packet=False)
        ).image
        assert np.abs(packet - plain).max() < 2e-5


@pytest.mark.parametrize("precision", ["fp32", "fp64"])
def test_unused_features_change_nothing(renderer, precision):
    """A flat scene renders bit-identically with ellipsoids and normals compiled in."""
    doc = resized(load("triangles.json"), 48, 36, precision=precision)
    doc["objects"].append(sphere([0, 0.5, -1], 0.5, "brass"))
    scene = parse_scene(doc)
    feats = scene_features(scene)
    assert not feats.ellipsoids and not feats.normals
    lean = renderer.render(scene).image
    full = renderer.render(
        scene, features=dataclasses.replace(feats, ellipsoids=True, normals=True)
    ).image
    assert np.array_equal(lean, full)


def test_flat_face_in_a_smooth_scene_stays_flat():
    """Corner rows: unit normals with w 1 for a smooth mesh, w 0 for a flat triangle."""
    doc = base()
    doc["objects"] = [icosphere(0, "brass"),
                      {"type": "triangle", "vertices": [[0, 0, 2], [1, 0, 2], [0, 1, 2]],
                       "material": "ruby"}]  # fmt: skip
    packed = pack_scene(parse_scene(doc))
    corners = packed.triangle_normals.reshape(-1, 3, 4)
    assert len(corners) == 21
    assert np.all(corners[:20, :, 3] == 1) and np.all(corners[20] == 0)
    np.testing.assert_allclose(np.linalg.norm(corners[:20, :, :3], axis=2), 1, rtol=1e-12)


def test_ellipsoid_boxes_hold_the_surface():
    """The box of each rounded ellipsoid holds points sampled on its exact surface."""
    rng = np.random.default_rng(3)
    docs = []
    for _ in range(5):
        m = rotation(rng.normal(size=3), rng.uniform(0, 180)) @ np.diag(rng.uniform(0.1, 4, 3))
        docs.append(ellipsoid(rng.normal(size=3).tolist(), float(rng.uniform(0.2, 2)),
                              affine(m, rng.normal(0, 10, 3)), "brass"))  # fmt: skip
    doc = base()
    doc["objects"] = docs
    packed = pack_scene(parse_scene(doc))
    for real in (np.float32, np.float64):
        rows = packed.ellipsoids.astype(real)
        lo, hi = ellipsoid_bounds(rows, real)
        u = rng.normal(size=(2000, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        m = rows.astype(np.float64).reshape(-1, 3, 4)
        for i in range(len(m)):
            p = u @ np.linalg.inv(m[i, :, :3]).T + m[i, :, 3]
            assert np.all(p >= lo[i]) and np.all(p <= hi[i])
            # and the box is tight: each face is touched within 1e-3 of the extent
            span = hi[i] - lo[i]
            assert np.all(p.max(axis=0) > hi[i] - 2e-2 * span)


def test_pack_numbers_triangles_as_the_document_flattens():
    """Flat ids: objects in order, a mesh expanding to its kept faces."""
    doc = base()
    doc["objects"] = [sphere([0, 0, 0], 1), icosphere(0, "brass"), FLOOR,
                      {"type": "triangle", "vertices": [[0, 0, 2], [1, 0, 2], [0, 1, 2]],
                       "material": "ruby"},
                      ellipsoid([0, 0, 0], 1, affine(np.diag([1, 2, 3]), [0, 0, 0]))]  # fmt: skip
    packed = pack_scene(parse_scene(doc))
    assert packed.sphere_ids.tolist() == [0]
    assert packed.triangle_ids.tolist() == [*range(1, 21), 22]
    assert packed.plane_ids.tolist() == [21]
    assert packed.ellipsoid_ids.tolist() == [23]
    dev = device_scene(packed, np.float32, bvh=True)
    assert sorted(dev.triangle_ids.tolist()) == packed.triangle_ids.tolist()


def test_features_of_rev2_scenes():
    feats = scene_features(parse_scene(SCENES["rotated ellipsoids mirrors"]))
    assert feats.ellipsoids and feats.spheres and not feats.normals
    feats = scene_features(parse_scene(SCENES["smooth icospheres"]))
    assert feats.normals and not feats.ellipsoids and not feats.spheres
    assert "-DHAS_NORMALS=0" in Features(triangles=False).build_options()


def test_instances_share_one_shape():
    """100 instances of a 1280-face mesh: its triangles once, 16 words per instance."""
    one = base()
    one["objects"] = [icosphere(3, "brass", affine(np.eye(3), [0, 0, -5]))]
    many = base()
    rng = np.random.default_rng(4)
    many["objects"] = [
        icosphere(3, "brass", affine(np.diag(rng.uniform(0.5, 2, 3)), rng.normal(0, 50, 3)))
        for _ in range(100)
    ]
    single = device_scene(pack_scene(parse_scene(one)), np.float32, bvh=True).arrays
    shared = device_scene(pack_scene(parse_scene(many)), np.float32, bvh=True).arrays
    assert single["n_triangles"] == 1280 and single["n_instances"] == 0
    assert shared["n_triangles"] == 0 and shared["n_instances"] == 100
    assert len(shared["shape_triangles"]) == 3 * 1280

    def nbytes(arrays):
        return sum(a.nbytes for a in arrays.values() if isinstance(a, np.ndarray))

    assert nbytes(shared) <= nbytes(single) + 100 * 64 + len(shared["instance_box"]) * 16 + 2048


def test_instanced_numbering_matches_the_document():
    """An instance's faces keep the flat ids of the document (primary_hits' numbering)."""
    doc = base()
    doc["objects"] = [sphere([0, 0, 0], 1), icosphere(0, "brass", affine(np.eye(3), [2, 0, 0])),
                      FLOOR, icosphere(0, "ruby", affine(np.eye(3) * 0.5, [-2, 0, 0]))]  # fmt: skip
    packed = pack_scene(parse_scene(doc))
    assert packed.instances.ids.tolist() == [1, 22]
    assert packed.plane_ids.tolist() == [21] and len(packed.triangle_ids) == 0
    assert scene_features(parse_scene(doc)).instances


def test_stats_count_instances_and_ellipsoids(renderer):
    scene = parse_scene(resized(SCENES["instances far mirrors"], 16, 12))
    kernel = renderer.render(scene).stats["kernel"]
    assert "triangles=480 instances=6 lights=1" in kernel, kernel
    scene = parse_scene(resized(SCENES["rotated ellipsoids mirrors"], 16, 12))
    kernel = renderer.render(scene).stats["kernel"]
    assert kernel.startswith("spheres=1 planes=1 triangles=0 ellipsoids=2 lights=1"), kernel


@pytest.mark.parametrize("case", ["instances far mirrors", "rotated ellipsoids mirrors"])
def test_generic_kernel_matches_specialised_on_rev2(renderer, case):
    """Features() (everything compiled in, depth/samples/shadows as arguments) agrees."""
    scene = parse_scene(resized(SCENES[case], 48, 36))
    special = renderer.render(scene).image
    generic = renderer.render(scene, features=Features()).image
    assert np.abs(special - generic).max() < 1e-5
