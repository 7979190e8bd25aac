"""The meshes benchmark's code paths at a tiny size, so that it cannot rot (``renderer``
from tests/conftest.py): real read_mesh, pack, BVH, PoCL kernel, Embree, POV-Ray."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from benchmarks import icosphere_picture, meshes
from benchmarks import mesh_models as mm
from benchmarks.peers import povray
from benchmarks.peers.embree import Embree
from kernels.meshio import read_mesh


def test_models_and_their_files_read_back():
    land = mm.terrain(17, 9)
    assert land.triangles == 2 * 16 * 8
    np.testing.assert_allclose(np.linalg.norm(land.normals, axis=1), 1, atol=1e-12)
    assert mm.icosphere(4).triangles == 5120
    for fmt, data in mm.mesh_files(land).items():
        back = read_mesh(data, fmt, limits=None)
        assert len(back.faces) == land.triangles, fmt
        assert back.normals is not None, fmt
        # OBJ and GLB may split or reorder vertices; the surface is the same
        np.testing.assert_allclose(
            np.sort(back.vertices[back.faces].reshape(-1, 3), axis=0),
            np.sort(land.vertices[land.faces].reshape(-1, 3), axis=0),
            atol=1e-6,
        )


def test_tiny_run_fills_every_table(renderer, tmp_path):
    png = tmp_path / "stages.png"
    args = meshes.parse_args(["--levels", "2", "3", "--size", "64x36", "--terrain", "17", "9",
                              "--runs", "1", "--instances", "2", "--no-service",
                              "--plot", str(png)])  # fmt: skip
    text = meshes.run(args, renderer, log=lambda *a: None)
    assert "| icosphere 3 | 1,280 |" in text
    assert "| terrain 17x9 (smooth) | 256 |" in text
    assert "| 2 × icosphere 3 | 2,560 |" in text
    for fmt in ("PLY", "OBJ", "GLB"):
        assert f"| {fmt} |" in text
    assert text.count("**PASS**") + text.count("**MISS**") == 2 * 7 + 3  # + 3 file formats
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_kernel_and_embree_agree_on_hits(renderer):
    doc = mm.mesh_doc({}, width=96, height=54)
    ico = mm.icosphere(3)
    data = mm.mesh_files(ico, ("ply",))["ply"]
    doc["objects"][0]["asset"] = meshes.asset_id(data)
    scene = meshes.resolved_scene(doc, data, "ply")
    peer = Embree(scene.objects[0].triangle_array())
    try:
        row = meshes.kernel_and_embree(renderer, scene, 1, peer)
    finally:
        peer.close()
    assert row["kernel"] > 0 and row["embree"] > 0 and row["embree_build"] > 0
    assert row["agree"] > 0.999  # pixel centres on a triangle's edge may go either way
    assert row["same_triangle"] > 0.99


@pytest.mark.parametrize("model", [mm.icosphere(2), mm.terrain(9, 5)], ids=lambda m: m.name)
def test_povray_mesh2_renders(model):
    if shutil.which("povray") is None:
        # CI installs it (scripts/install-system-deps --peers): there it must not skip.
        if os.environ.get("CI"):
            pytest.fail("povray is missing: CI must run scripts/install-system-deps --peers")
        pytest.skip("POV-Ray is not installed (scripts/install-system-deps --peers)")
    doc = mm.mesh_doc({}, width=32, height=18)
    data = mm.mesh_files(model, ("ply",))["ply"]
    doc["objects"][0]["asset"] = meshes.asset_id(data)
    scene = meshes.resolved_scene(doc, data, "ply")
    sdl = povray.mesh2_sdl(scene)
    assert f"vertex_vectors {{ {len(model.vertices)}," in sdl
    assert f"face_indices {{ {model.triangles}," in sdl
    assert ("normal_vectors" in sdl) == (model.normals is not None)
    t = meshes.povray_time(scene)
    assert t["wall"] > 0 and t["trace"] >= 0 and t["parse"] >= 0


def test_targets_say_pass_and_miss():
    n = 1_000_000
    row = {"name": "m", "triangles": n, "kernel": 1.0, "embree": 1.0, "BVH": 0.6,
           "device_bytes": 72 * n, "read": 0.5, "validate": 0.5, "transform": 0.1, "pack": 1.2,
           "job": {"cold": {"wall": 2.0},
                   "warm": {"render_seconds": 1.5, "kernel_seconds": 1.0}}}  # fmt: skip
    lines = "\n".join(meshes.targets(row))
    assert (
        "| m | kernel ≤ 1.25× Embree's primary hits | 1.00× (1.00 s vs 1.00 s) | **PASS** |"
        in lines
    )
    assert "| m | BVH build ≤ 0.5 s | 600 ms | **MISS** |" in lines
    assert "| 1.50× | **MISS** |" in lines and "| 2.00 s | **PASS** |" in lines
    assert "| m | pack ≤ 1 µs/triangle | 1.20 µs | **MISS** |" in lines
    assert "| m | ≤ 80 bytes per triangle | 72.0 | **PASS** |" in lines


def test_icosphere_picture_tiny(renderer, tmp_path):
    r = icosphere_picture.compare(renderer, icosphere_picture.WIDE, "fp64", level=2, size=48)
    n, mx, rms = r["stats"]["inside"]
    assert n > 100 and 0 < rms <= mx
    assert r["stats"]["silhouette"][0] > 0
    assert r["back_faces"] == 0  # a closed mesh seen from outside
    assert not np.isnan(r["mesh"]).any()
    png = icosphere_picture.figure(r, r, tmp_path / "ico.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_whole_job_cold_and_warm():
    ico = mm.icosphere(2)
    data = mm.mesh_files(ico, ("ply",))["ply"]
    doc = mm.mesh_doc({"asset": meshes.asset_id(data)}, width=32, height=18)
    out = meshes.job_times(data, mm.MEDIA["ply"], doc)
    assert set(out) == {"cold", "warm"}
    for j in out.values():
        assert j["wall"] >= j["render_seconds"] >= j["kernel_seconds"] > 0
