"""Time the check of every frame of an animated scene (``parse_scene`` → ``check_animation``).

    python3 -m benchmarks.animation_check              # 10 000 frames, the cases below
    python3 -m benchmarks.animation_check --frames 1000

Cases: the five tracks of ``examples/animation.json`` style (camera, a sphere's centre
and radius, a mesh's transform, a light), first over a mesh of 8 vertices and then over
an icosphere mesh of 655 362 vertices (its transform animated: the arrays are not
re-read, only the transform's bound is checked); last the worst case the default limits
allow, 64 tracks (``max_tracks``) that each change every frame. Best of 3.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import trimesh

from kernels.animation import check_animation, scene_for_frame
from kernels.scene import parse_scene

IDENTITY = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]
SCALED = [[2, 0, 0, 1], [0, 2, 0, 0], [0, 0, 2, 0]]


def _scene(frames: int, mesh: dict, spheres: int = 1) -> dict:
    last = frames - 1
    objects = [
        {"type": "sphere", "center": [i, 0, 0], "radius": 0.5, "material": "brass"}
        for i in range(spheres)
    ]
    return {
        "version": 1,
        "camera": {"position": [0, 1, 9], "look_at": [0, 0, 0], "width": 320, "height": 180},
        "lights": [{"type": "point", "position": [-3, 5, 4]}],
        "objects": [*objects, mesh],
        "frames": {"start": 0, "end": last},
        "animate": [
            {
                "path": "camera.position",
                "keys": [[0, [0, 1, 9]], [last // 2, [4, 2, 9]], [last, [0, 1, 9]]],
            },  # fmt: skip
            {"path": "objects[0].radius", "keys": [[0, 0.5], [last, 1.5]]},
            {"path": "objects[0].center", "keys": [[0, [0, 0, 0]], [last, [1, 2, 3]]]},
            {"path": f"objects[{spheres}].transform", "keys": [[0, IDENTITY], [last, SCALED]]},
            {"path": "lights[0].intensity", "keys": [[0, 0.1], [last, 1.0]]},
        ],
    }


def _worst(frames: int) -> dict:
    """64 tracks, each a different sphere's centre, all changing every frame."""
    doc = _scene(frames, _tetra(), spheres=64)
    last = frames - 1
    doc["animate"] = [
        {"path": f"objects[{i}].center", "keys": [[0, [i, 0, 0]], [last, [i, 1, 0]]]}
        for i in range(64)
    ]
    return doc


def _tetra() -> dict:
    v = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 1, 1]]
    return {"type": "mesh", "vertices": v, "faces": [[0, 2, 1], [0, 1, 3]], "material": "brass"}


def _icosphere() -> dict:
    ico = trimesh.creation.icosphere(subdivisions=8)
    return {
        "type": "mesh",
        "vertices": np.asarray(ico.vertices).tolist(),
        "faces": np.asarray(ico.faces).tolist(),
        "material": "brass",
    }


def _best(fn, repeat: int = 3) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    args = ap.parse_args()
    n = args.frames
    cases = [
        ("5 tracks, mesh of 8 vertices", _scene(n, _tetra())),
        ("5 tracks, mesh of 655 362 vertices", _scene(n, _icosphere())),
        ("64 tracks (max_tracks), each changing every frame", _worst(n)),
    ]
    for name, doc in cases:
        t_parse = _best(lambda d=doc: parse_scene(d))
        scene = parse_scene(doc)
        t_check = _best(lambda s=scene: check_animation(s))
        t_frame = _best(lambda s=scene: scene_for_frame(s, n // 2))
        print(
            f"{name}: parse_scene {t_parse:.3f} s, of which check_animation of {n} frames "
            f"{t_check * 1e3:.1f} ms ({t_check / n * 1e6:.2f} µs a frame); "
            f"one scene_for_frame {t_frame * 1e3:.2f} ms"
        )


if __name__ == "__main__":
    main()
