"""Host time from a parsed mesh scene to the device arrays, per triangle, and the kernel's.

    python -m benchmarks.pack_time [--subdivisions 8] [--smooth] [--instances N]
                                   [--repeat 3] [--render 160x120]

An icosphere of 8 subdivisions has 1 310 720 triangles.  Prints the time of
``pack_scene`` (flattening, transforms, normals), of ``device_scene``
(rounding and the BVH builds), each the best of ``--repeat`` runs (the
machine is shared), the bytes per triangle of the device arrays and, with
``--render``, the kernel's time for one fp32 image.  ``--instances N``
places N copies of the mesh under different transforms (instancing).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import trimesh

from kernels.pack import device_scene, pack_scene
from kernels.scene import parse_scene


def scene_doc(subdivisions: int, smooth: bool, instances: int = 1, size=(64, 64)) -> dict:
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    vertices, faces = np.asarray(ico.vertices), np.asarray(ico.faces)
    normals = np.asarray(ico.vertex_normals) if smooth else None
    rng = np.random.default_rng(1)
    objects = []
    for i in range(instances):
        scale = [1, 2, 1] if instances == 1 else rng.uniform(0.2, 0.5, 3)
        offset = [0.5, 0, 0] if instances == 1 else [i % 10 - 4.5, i // 10 - 4.5, 0]
        mesh = {"type": "mesh", "vertices": vertices, "faces": faces, "material": "brass",
                "transform": np.hstack([np.diag(scale), np.array(offset)[:, None]]).tolist()}  # fmt: skip
        if normals is not None:
            mesh["normals"] = normals
        objects.append(mesh)
    distance = 5 if instances == 1 else 14
    return {
        "version": 1,
        "camera": {"position": [0, 0, distance], "look_at": [0, 0, 0], "fov_y": 40,
                   "width": size[0], "height": size[1]},
        "lights": [{"type": "point", "position": [3, 3, 8]}],
        "objects": objects,
        "render": {"shadows": True},
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subdivisions", type=int, default=8)
    parser.add_argument("--smooth", action="store_true", help="give the mesh vertex normals")
    parser.add_argument("--instances", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--render", default="", help="WxH: also render one fp32 image")
    args = parser.parse_args()
    size = tuple(int(x) for x in args.render.split("x")) if args.render else (64, 64)
    scene = parse_scene(scene_doc(args.subdivisions, args.smooth, args.instances, size))
    pack_s = dev_s = float("inf")
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        packed = pack_scene(scene)
        t1 = time.perf_counter()
        dev = device_scene(packed, np.float32, bvh=True)
        t2 = time.perf_counter()
        pack_s, dev_s = min(pack_s, t1 - t0), min(dev_s, t2 - t1)
    a = dev.arrays
    n = a["n_triangles"] + sum(int(r[3]) for r in a.get("instance_info", np.zeros((0, 4))))
    nbytes = sum(v.nbytes for v in a.values() if isinstance(v, np.ndarray))
    print(f"triangles {n} in {len(scene.objects)} meshes ({a.get('n_instances', 0)} instances)")
    print(f"pack_scene   {pack_s:8.3f} s  {pack_s / n * 1e9:8.1f} ns/triangle")
    print(f"device_scene {dev_s:8.3f} s  {dev_s / n * 1e9:8.1f} ns/triangle (BVH included)")
    print(f"device bytes {nbytes / 2**20:8.1f} MiB, {nbytes / n:8.1f} per triangle")
    if args.render:
        from kernels.render import Renderer

        renderer = Renderer()
        renderer.render(scene)  # build the program first
        stats = renderer.render(scene).stats
        print(f"kernel       {stats['kernel_seconds']:8.3f} s for {size[0]}x{size[1]} "
              f"({stats['mrays_per_s']:.2f} Mrays/s overall)")  # fmt: skip


if __name__ == "__main__":
    main()
