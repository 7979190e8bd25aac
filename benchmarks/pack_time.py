"""Host time from a parsed mesh scene to the device arrays, per triangle.

    python -m benchmarks.pack_time [--subdivisions 8] [--smooth] [--repeat 3]

An icosphere of 8 subdivisions has 1 310 720 triangles.  Prints the time of
``pack_scene`` (flattening, transforms, normals), of ``device_scene``
(rounding and the BVH build), each the best of ``--repeat`` runs (the
machine is shared), and the bytes per triangle of the device arrays.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import trimesh

from kernels.pack import device_scene, pack_scene
from kernels.scene import parse_scene


def scene_doc(subdivisions: int, smooth: bool) -> dict:
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    mesh = {"type": "mesh", "vertices": np.asarray(ico.vertices), "faces": np.asarray(ico.faces),
            "material": "brass",
            "transform": [[1, 0, 0, 0.5], [0, 2, 0, 0], [0, 0, 1, 0]]}  # fmt: skip
    if smooth:
        mesh["normals"] = np.asarray(ico.vertex_normals)
    return {
        "version": 1,
        "camera": {"position": [0, 0, 5], "look_at": [0, 0, 0], "fov_y": 40,
                   "width": 64, "height": 64},
        "lights": [{"type": "point", "position": [3, 3, 3]}],
        "objects": [mesh],
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subdivisions", type=int, default=8)
    parser.add_argument("--smooth", action="store_true", help="give the mesh vertex normals")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    scene = parse_scene(scene_doc(args.subdivisions, args.smooth))
    pack_s = dev_s = float("inf")
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        packed = pack_scene(scene)
        t1 = time.perf_counter()
        dev = device_scene(packed, np.float32, bvh=True)
        t2 = time.perf_counter()
        pack_s, dev_s = min(pack_s, t1 - t0), min(dev_s, t2 - t1)
    n = dev.arrays["n_triangles"]
    names = [k for k in dev.arrays if k.startswith("triangle")]
    nbytes = sum(dev.arrays[k].nbytes for k in names)
    print(f"triangles {n}")
    print(f"pack_scene   {pack_s:8.3f} s  {pack_s / n * 1e9:8.1f} ns/triangle")
    print(f"device_scene {dev_s:8.3f} s  {dev_s / n * 1e9:8.1f} ns/triangle (BVH included)")
    print(f"device bytes {nbytes / n:8.1f} per triangle ({', '.join(names)})")


if __name__ == "__main__":
    main()
