"""Benchmark scenes, made in one place (1920x1080, 1 spp unless told)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from kernels.scene import Scene, parse_scene

ROOT = Path(__file__).resolve().parent.parent


def brass_sphere(width: int = 1920, height: int = 1080) -> Scene:
    """The seed: one brass sphere, one white point light, ambient 1."""
    doc = json.loads((ROOT / "examples" / "brass-sphere.json").read_text())
    doc["camera"].update(width=width, height=height)
    return parse_scene(doc)


def many_spheres(n: int = 100, width: int = 1920, height: int = 1080, *, shadows: bool = True,
                 seed: int = 1) -> Scene:  # fmt: skip
    """n brass spheres on a floor under one white point light.

    The spheres lie on a square grid in x-z, jittered by a seeded RNG, with
    radii that keep the covered share of the floor about the same for any n,
    so that the image has the same kind of content at every count.
    """
    rng = np.random.default_rng(seed)
    side = math.ceil(math.sqrt(n))
    extent = 10.0
    cell = extent / side
    objects = []
    for i in range(n):
        gx, gz = i % side, i // side
        r = cell * 0.35
        x = -extent / 2 + (gx + 0.5) * cell + rng.uniform(-0.1, 0.1) * cell
        z = -extent / 2 + (gz + 0.5) * cell + rng.uniform(-0.1, 0.1) * cell
        objects.append(
            {"type": "sphere", "center": [x, r - 1, z], "radius": r, "material": "brass"}
        )
    objects.append(
        {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "pewter"}
    )
    doc = {
        "version": 1,
        "camera": {"position": [0, 6, 9], "look_at": [0, -1, 0], "fov_y": 50, "width": width,
                   "height": height},
        "ambient_light": [1, 1, 1],
        "lights": [{"type": "point", "position": [-5, 8, 5]}],
        "objects": objects,
        "render": {"shadows": shadows},
    }  # fmt: skip
    from kernels.scene import SceneLimits

    return parse_scene(doc, SceneLimits(max_primitives=max(100_000, n + 1)))
