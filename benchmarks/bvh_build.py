"""BVH builders side by side: build time, SAH cost, bytes per primitive, kernel time.

    python -m benchmarks.bvh_build [--quick] [--sizes 5120,81920,327680,1310720]
                                   [--runs 3] [--width 1920 --height 1080] [--no-render]

Builders: ``new`` (``kernels.bvh.build_bvh``) and the two it replaced,
``median`` (per-node median split, main's choice up to 1024 primitives) and
``morton`` (vectorised Morton pairing, main's choice above), loaded from
``kernels/bvh.py`` at commit ``OLD_COMMIT`` into a temporary module.
``median`` is built only up to ``MEDIAN_MAX`` primitives: its Python loop
per node takes minutes beyond.

Scenes: icospheres (a subdivided icosahedron, 20·4^k faces, as a triangle
soup) seen whole from 3 units away, and 10 000 random spheres (seeded) in a
cube.  Build: median of ``--runs`` calls on the primitive bounds
``kernels.pack.device_scene`` gives the builder, the builders taken in turn
in each round; build CPU: the CPU seconds of those calls (numpy runs them
on this one thread).  Kernel: ``stats['kernel_seconds']``, 1 spp, no shadows (the
primary rays and their shading), median of ``--runs`` renders after one
warm-up render per builder, the builders again in turn (the machine is
shared: alternating spreads the load over all of them); kernel CPU: the CPU
seconds of PoCL's threads in that render, which the load does not inflate
as it does the wall time.  Embree:
``embreex`` (Embree 4) intersecting the same camera rays with the same
triangles, median of ``--runs`` ``run`` calls after one that builds its BVH
(its loop over the rays is single-threaded; the Brass kernel uses every core
PoCL gives it).  Bytes/prim: the device arrays
of that kind (primitives, materials, boxes, links) over the primitive count.
SAH cost: ``kernels.bvh.sah_cost`` (expected node visits plus primitive
tests for a ray through the root box).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import kernels.pack
from kernels.bvh import build_bvh, sah_cost
from kernels.pack import device_scene, pack_scene
from kernels.render import Renderer
from kernels.scene import Scene, SceneLimits, parse_scene

ROOT = Path(__file__).resolve().parent.parent
# kernels/bvh.py with build_median and build_morton (main before the one builder)
OLD_COMMIT = "c9ba41126b8e56e888566dda268148bb77cfe5a3"
MEDIAN_MAX = 100_000
QUICK = {"sizes": "5120,81920", "runs": 1, "width": 640, "height": 360, "spheres": 10_000}


def old_builders():
    """The median and Morton builders of ``OLD_COMMIT``, as a throwaway module."""
    text = subprocess.run(["git", "show", f"{OLD_COMMIT}:kernels/bvh.py"], cwd=ROOT,
                          check=True, capture_output=True, text=True).stdout  # fmt: skip
    path = Path(tempfile.mkdtemp()) / "old_bvh.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("old_bvh", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def icosphere_soup(level: int) -> np.ndarray:
    """(20·4^level, 3, 3) triangles of a unit icosphere, each face split in four per level."""
    g = (1 + 5**0.5) / 2
    v = np.array([[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0], [0, -1, g], [0, 1, g],
                  [0, -1, -g], [0, 1, -g], [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]],
                 dtype=np.float64)  # fmt: skip
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]  # fmt: skip
    tri = v[np.array(f)]
    tri /= np.linalg.norm(tri, axis=2, keepdims=True)
    for _ in range(level):
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        ab, bc, ca = (a + b), (b + c), (c + a)
        for m in (ab, bc, ca):
            m /= np.linalg.norm(m, axis=1, keepdims=True)
        tri = np.stack([np.stack(t, axis=1) for t in
                        ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))], axis=1)  # fmt: skip
        tri = tri.reshape(-1, 3, 3)
    return tri


def _doc(objects: list, width: int, height: int, position) -> dict:
    return {"version": 1,
            "camera": {"position": position, "look_at": [0, 0, 0], "fov_y": 45,
                       "width": width, "height": height},
            "ambient_light": [1, 1, 1],
            "lights": [{"type": "point", "position": [-5, 8, 5]}],
            "objects": objects, "render": {"shadows": False}}  # fmt: skip


def icosphere_scene(level: int, width: int, height: int) -> Scene:
    tri = icosphere_soup(level)
    mesh = {"type": "mesh", "vertices": tri.reshape(-1, 3).tolist(),
            "faces": np.arange(3 * len(tri)).reshape(-1, 3).tolist(), "material": "brass"}  # fmt: skip
    doc = _doc([mesh], width, height, [0.4, 0.8, 3.0])
    return parse_scene(doc, SceneLimits(max_primitives=len(tri) + 1))


def random_spheres(n: int, width: int, height: int, seed: int = 1) -> Scene:
    """n spheres, centres uniform in a cube of side 10, radii 0.02-0.25, seeded."""
    rng = np.random.default_rng(seed)
    c, r = rng.uniform(-5, 5, (n, 3)), rng.uniform(0.02, 0.25, n)
    objects = [{"type": "sphere", "center": ci.tolist(), "radius": float(ri), "material": "brass"}
               for ci, ri in zip(c, r, strict=True)]  # fmt: skip
    return parse_scene(_doc(objects, width, height, [4.0, 6.0, 16.0]),
                       SceneLimits(max_primitives=max(100_000, n + 1)))  # fmt: skip


def bounds(scene: Scene) -> tuple[str, np.ndarray, np.ndarray]:
    """(kind, lo, hi) of the scene's triangles, else its spheres, as float32 gives them."""
    packed = pack_scene(scene)
    if len(packed.triangle_mat):
        v = packed.triangles.astype(np.float32).reshape(-1, 3, 4)[:, :, :3].astype(np.float64)
        corners = np.stack([v[:, 0], v[:, 0] + v[:, 1], v[:, 0] + v[:, 2]], axis=1)
        return "triangle", corners.min(axis=1), corners.max(axis=1)
    s = packed.spheres.astype(np.float32).astype(np.float64)
    return "sphere", s[:, :3] - s[:, 3:], s[:, :3] + s[:, 3:]


class patched:
    """``kernels.pack`` building its BVHs with ``builder`` inside the block."""

    def __init__(self, builder):
        self.builder = builder

    def __enter__(self):
        kernels.pack.build_bvh = self.builder

    def __exit__(self, *exc):
        kernels.pack.build_bvh = build_bvh


def footprint(scene: Scene, kind: str) -> float:
    """Device bytes of one kind's arrays (primitives, materials, boxes, links) per primitive."""
    arrays = device_scene(pack_scene(scene), np.float32, bvh=True).arrays
    names = [f"{kind}s", f"{kind}_mat", f"{kind}_box", f"{kind}_link"]
    return sum(arrays[k].nbytes for k in names) / len(arrays[f"{kind}_mat"])


def embree_seconds(scene: Scene, tri: np.ndarray, runs: int) -> tuple[float, float] | None:
    """Embree's (wall, CPU) seconds, medians of ``runs``, for the primary hits of the rays.

    None without ``embreex`` (the ``bench`` extra).
    """
    try:
        from embreex import mesh_construction, rtcore_scene
    except ImportError:
        return None

    from kernels.reference import _camera_rays

    cam = scene.camera
    pix = np.arange(cam.width * cam.height)
    o, d = _camera_rays(scene, pix % cam.width + 0.5, pix // cam.width + 0.5)
    o, d = o.astype(np.float32), d.astype(np.float32)
    embree = rtcore_scene.EmbreeScene()
    mesh_construction.TriangleMesh(embree, tri.astype(np.float32))
    embree.run(o[:1], d[:1])  # builds Embree's BVH
    times = []
    for _ in range(runs):
        t, cpu = time.perf_counter(), time.thread_time()
        embree.run(o, d)  # in this thread
        times.append((time.perf_counter() - t, time.thread_time() - cpu))
    return tuple(np.median(times, axis=0).tolist())


def measure(name: str, scene: Scene, builders: dict, args, renderer, tri=None) -> list[dict]:
    """One table row per builder for ``scene``: build, nodes, SAH cost, bytes, kernel."""
    kind, lo, hi = bounds(scene)
    use = {k: b for k, b in builders.items() if k != "median" or len(lo) <= MEDIAN_MAX}
    rows = {k: {"scene": name, "n": len(lo), "builder": k, "build": []} for k in use}
    for _ in range(args.runs):
        for label, builder in use.items():
            t, cpu = time.perf_counter(), time.thread_time()
            tree = builder(lo, hi)
            rows[label]["build"].append((time.perf_counter() - t, time.thread_time() - cpu))
            rows[label].update(nodes=len(tree.link), sah=sah_cost(tree))
    for label, builder in use.items():
        with patched(builder):
            rows[label]["bytes"] = footprint(scene, kind)
            rows[label]["kernel"] = []
            if renderer is not None:
                renderer.render(scene)  # warm-up: program built, first launch done
    for _ in range(args.runs if renderer is not None else 0):
        for label, builder in use.items():
            with patched(builder):
                rows[label]["kernel"].append(kernel_seconds(renderer, scene))
    embree = None if tri is None or renderer is None else embree_seconds(scene, tri, args.runs)
    for r in rows.values():
        r["build"] = tuple(np.median(r["build"], axis=0).tolist())
        r["kernel"] = tuple(np.median(r["kernel"], axis=0).tolist()) if r["kernel"] else None
        r["embree"] = embree
        print(_row(r), flush=True)
    return list(rows.values())


def kernel_seconds(renderer: Renderer, scene: Scene) -> tuple[float, float]:
    """(``kernel_seconds``, CPU seconds of PoCL's threads) of one render.

    PoCL runs the kernel on its own threads, so the process's CPU time less
    this thread's (packing, the BVH build, waiting) is the kernel's.
    """
    cpu, own = time.process_time(), time.thread_time()
    wall = renderer.render(scene).stats["kernel_seconds"]
    return wall, (time.process_time() - cpu) - (time.thread_time() - own)


def _ms(pair, i: int) -> str:
    return "" if pair is None else f"{pair[i] * 1e3:.0f} ms"


def _row(r: dict) -> str:
    kernel = f"{_ms(r['kernel'], 0)} | {_ms(r['kernel'], 1)}"
    embree = f"{_ms(r['embree'], 0)} | {_ms(r['embree'], 1)}"
    return (f"| {r['scene']} | {r['n']} | {r['builder']} | {r['build'][0] * 1e3:.1f} ms | "
            f"{r['build'][1] * 1e3:.1f} ms | {r['build'][1] / r['n'] * 1e6:.2f} µs | {r['nodes'] / r['n']:.3f} | {r['sah']:.1f} | "
            f"{r['bytes']:.1f} | {kernel} | {embree} |")  # fmt: skip


def _nonempty(builder):
    """``builder``, with the empty tree for no primitives (the old builders assume some)."""
    return lambda lo, hi: builder(lo, hi) if len(lo) else build_bvh(lo, hi)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help=f"a short run: {', '.join(f'{k}={v}' for k, v in QUICK.items())}")  # fmt: skip
    ap.add_argument("--sizes", default="5120,81920,327680,1310720",
                    help="icosphere face counts, each 20·4^k")  # fmt: skip
    ap.add_argument("--spheres", type=int, default=10_000, help="random spheres (0: none)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--no-render", action="store_true", help="build times, SAH cost and bytes")
    args = ap.parse_args(argv)
    if args.quick:
        vars(args).update(QUICK)
    old = old_builders()
    builders = {"new": build_bvh, "morton": _nonempty(old.build_morton),
                "median": _nonempty(old.build_median)}  # fmt: skip
    renderer = None if args.no_render else Renderer()
    t0 = time.perf_counter()
    print(f"{args.width}x{args.height}, median of {args.runs}, device "
          f"{renderer.device_name if renderer else '-'}, load average before "
          f"{os.getloadavg()[0]:.1f}")  # fmt: skip
    print("| scene | primitives | builder | build | build CPU | CPU per primitive | nodes/prim | "
          "SAH cost | bytes/prim | kernel | kernel CPU | Embree | Embree CPU |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n in (int(s) for s in args.sizes.split(",")):
        level = round(np.log(n / 20) / np.log(4))
        if 20 * 4**level != n:
            sys.exit(f"--sizes: {n} is not 20·4^k")
        measure(f"icosphere {n}", icosphere_scene(level, args.width, args.height), builders,
                args, renderer, icosphere_soup(level))  # fmt: skip
    if args.spheres:
        measure(f"random spheres {args.spheres}",
                random_spheres(args.spheres, args.width, args.height), builders, args, renderer)  # fmt: skip
    print(f"whole run {time.perf_counter() - t0:.0f} s, load average after "
          f"{os.getloadavg()[0]:.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
