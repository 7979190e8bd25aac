"""Time parsing + validating large meshes: inline JSON and mesh files.

    python3 -m benchmarks.mesh_parse            # this checkout
    python3 -m benchmarks.mesh_parse --json-only  # only the inline JSON cases (also runs on old code)

Cases: the JSON of an icosphere of 8 subdivisions (1 310 720 triangles,
655 362 vertices), through ``parse_scene`` and then the triangle array the
renderer packs; the reliability issue's 1.5 M vertices with 1 face; and
``read_mesh`` of the same icosphere as binary PLY, OBJ and GLB.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import trimesh

from kernels.scene import SceneError, SceneLimits, parse_scene


def _doc(vertices, faces) -> bytes:
    mesh = {"type": "mesh", "vertices": vertices, "faces": faces, "material": "brass"}
    doc = {
        "version": 1,
        "camera": {"position": [0, 0, 5], "look_at": [0, 0, 0], "width": 64, "height": 48},
        "objects": [mesh],
    }
    return json.dumps(doc).encode()


def _timed(label, fn):
    start = time.perf_counter()
    out = fn()
    print(f"| {label} | {time.perf_counter() - start:.3f} s |", flush=True)
    return out


def _triangles(mesh):
    # This checkout's array path; older code only has the tuple list.
    return mesh.triangle_array() if hasattr(mesh, "triangle_array") else mesh.triangles()


def json_cases(ico) -> None:
    big = SceneLimits(max_primitives=50_000_000)
    body = _doc(ico.vertices.tolist(), ico.faces.tolist())
    print(f"| icosphere JSON: {len(ico.faces)} triangles, {len(body) / 2**20:.1f} MiB | |")
    # The bytes first, while little else is alive (the collector's passes grow
    # with the live objects, so a decoded copy in memory would slow it down).
    scene = _timed("parse_scene of the bytes (decode + validate)", lambda: parse_scene(body, big))
    _timed("triangles for the renderer", lambda: _triangles(scene.objects[0]))
    scene = None
    doc = _timed("json.loads alone", lambda: json.loads(body))
    _timed("parse_scene of the decoded dict (validate)", lambda: parse_scene(doc, big))
    doc = None
    n = 1_500_000
    vertices = np.zeros((n, 3))
    vertices[:3] = np.eye(3)
    body = _doc(vertices.tolist(), [[0, 1, 2]])
    print(f"| 1.5 M vertices, 1 face: {len(body) / 2**20:.1f} MiB | |")

    def one_face():
        try:
            parse_scene(body)
            return "accepted"
        except SceneError as exc:
            return str(exc)

    print("|", _timed("parse_scene, default limits", one_face)[:90], "| |")
    tight = SceneLimits(max_vertices=1_000_000)
    _timed("parse_scene, max_vertices 1 M", lambda: _refused(body, tight))


def _refused(body, limits):
    try:
        parse_scene(body, limits)
    except SceneError as exc:
        print("|", str(exc)[:100], "| |")


def file_cases(ico) -> None:
    from kernels.meshio import read_mesh

    files = {
        "ply": trimesh.exchange.ply.export_ply(ico, encoding="binary", vertex_normal=True),
        "obj": trimesh.exchange.obj.export_obj(ico, include_normals=True).encode(),
        "glb": trimesh.exchange.gltf.export_glb(trimesh.Scene(ico), include_normals=True),
    }
    for fmt, data in files.items():
        label = f"read_mesh {fmt.upper()} ({len(data) / 2**20:.1f} MiB)"
        _timed(label, lambda d=data, f=fmt: read_mesh(d, f))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json-only", action="store_true")
    args = ap.parse_args()
    ico = trimesh.creation.icosphere(subdivisions=8)
    print("| case | seconds |\n|---|---|")
    json_cases(ico)
    if not args.json_only:
        file_cases(ico)


if __name__ == "__main__":
    main()
