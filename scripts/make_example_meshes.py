"""Write the small mesh files beside examples/meshes.json (each well under 200 KiB).

    python3 scripts/make_example_meshes.py      # from the repository root

* ``icosphere.ply``: a unit icosphere (3 subdivisions, 1280 faces), binary
  PLY with vertex normals, so it shades smooth.
* ``prism.obj``: a hexagonal prism written by hand: smooth sides (radial
  normals), flat hexagonal caps (polygons, fan-triangulated on reading), so
  each rim corner has two normals and is split into two vertices.
* ``knot.glb``: a torus under a parent node (rotation) and a child node
  (translation and scale), to exercise node transforms.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import trimesh

OUT = Path(__file__).resolve().parents[1] / "examples" / "meshes"


def prism_obj(sides: int = 6) -> str:
    angles = 2 * math.pi * np.arange(sides) / sides
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    lines = ["# hexagonal prism: smooth sides, flat caps (scripts/make_example_meshes.py)"]
    lines += [f"v {x:.6f} {y:.6f} {z}" for z in (-0.5, 0.5) for x, y in ring]
    lines += [f"vn {x:.6f} {y:.6f} 0" for x, y in ring]
    lines += ["vn 0 0 -1", "vn 0 0 1"]
    down, up = sides + 1, sides + 2
    for i in range(sides):
        j = (i + 1) % sides
        a, b, c, d = i + 1, j + 1, j + 1 + sides, i + 1 + sides
        lines.append(f"f {a}//{i + 1} {b}//{j + 1} {c}//{j + 1} {d}//{i + 1}")
    lines.append("f " + " ".join(f"{i}//{down}" for i in range(sides, 0, -1)))
    lines.append("f " + " ".join(f"{i + sides}//{up}" for i in range(1, sides + 1)))
    return "\n".join(lines) + "\n"


def knot_glb() -> bytes:
    torus = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3, major_sections=48, minor_sections=16)  # fmt: skip
    scene = trimesh.Scene()
    tilt = trimesh.transformations.rotation_matrix(math.pi / 3, [1, 0, 0])
    scene.graph.update(frame_to="tilt", frame_from=scene.graph.base_frame, matrix=tilt)
    place = trimesh.transformations.translation_matrix([0, 0.2, 0]) @ np.diag([0.8, 0.8, 0.8, 1])
    scene.add_geometry(torus, node_name="torus", geom_name="torus", parent_node_name="tilt", transform=place)  # fmt: skip
    return trimesh.exchange.gltf.export_glb(scene, include_normals=True)


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    ico = trimesh.creation.icosphere(subdivisions=3)
    files = {
        "icosphere.ply": trimesh.exchange.ply.export_ply(
            ico, encoding="binary", vertex_normal=True
        ),
        "prism.obj": prism_obj().encode(),
        "knot.glb": knot_glb(),
    }
    for name, data in files.items():
        (OUT / name).write_bytes(data)
        print(f"{OUT / name}: {len(data)} bytes")


if __name__ == "__main__":
    main()
