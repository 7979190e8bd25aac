"""The generated meshes of the meshes benchmark (``benchmarks/meshes.py``).

* ``icosphere(level)``: trimesh's icosphere, 20·4^level triangles (level 4:
  5 120, level 8: 1 310 720), unit radius, exact unit vertex normals.
* ``terrain(nx, ny)``: a displaced heightfield shaped like real work, a grid
  of nx × ny vertices (2 (nx−1)(ny−1) triangles: 1025 × 641 gives 1 310 720)
  displaced by seeded value noise of several octaves, with area-weighted vertex
  normals.
* ``mesh_files(mesh)``: the bytes of one mesh as binary PLY, OBJ and GLB, each
  written by trimesh (the exporters people use), so the reader meets files
  it did not write.
* ``mesh_doc(...)``: a scene document naming a mesh by asset id (as the
  service gets it) or carrying it inline, optionally as N instances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

SEED = 20261215


@dataclass(frozen=True)
class MeshModel:
    name: str
    vertices: np.ndarray  # float64 (n, 3)
    faces: np.ndarray  # int64 (m, 3)
    normals: np.ndarray | None  # float64 (n, 3), unit

    @property
    def triangles(self) -> int:
        return len(self.faces)

    def trimesh(self) -> trimesh.Trimesh:
        mesh = trimesh.Trimesh(self.vertices, self.faces, process=False)
        if self.normals is not None:
            mesh.vertex_normals = self.normals
        return mesh


def icosphere(level: int, *, smooth: bool = False) -> MeshModel:
    """Unit icosphere of ``level`` subdivisions; ``smooth`` gives it its exact normals."""
    ico = trimesh.creation.icosphere(subdivisions=level)
    vertices = np.asarray(ico.vertices, dtype=np.float64)
    normals = vertices / np.linalg.norm(vertices, axis=1, keepdims=True) if smooth else None
    return MeshModel(f"icosphere {level}", vertices, np.asarray(ico.faces, np.int64), normals)


def _value_noise(x: np.ndarray, y: np.ndarray, cells: int, rng) -> np.ndarray:
    """Smooth value noise in [−1, 1] on [0, 1]²: a random lattice, smoothstep-blended."""
    lattice = rng.uniform(-1, 1, (cells + 2, cells + 2))
    fx, fy = x * cells, y * cells
    ix, iy = np.floor(fx).astype(int), np.floor(fy).astype(int)
    tx, ty = fx - ix, fy - iy
    sx, sy = tx * tx * (3 - 2 * tx), ty * ty * (3 - 2 * ty)
    a = lattice[iy, ix] * (1 - sx) + lattice[iy, ix + 1] * sx
    b = lattice[iy + 1, ix] * (1 - sx) + lattice[iy + 1, ix + 1] * sx
    return a * (1 - sy) + b * sy


def terrain(nx: int = 1025, ny: int = 641, *, seed: int = SEED) -> MeshModel:
    """A heightfield over [−1.6, 1.6] × [−1, 1] (y up), 2 (nx−1)(ny−1) triangles."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 1, nx), np.linspace(0, 1, ny))
    height = np.zeros_like(u)
    for octave in range(6):  # fractal sum: each octave twice the cells, half the amplitude
        height += _value_noise(u, v, 4 << octave, rng) * 0.5**octave
    vertices = np.stack([(u - 0.5) * 3.2, height * 0.25, (v - 0.5) * 2.0], -1).reshape(-1, 3)
    cell = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
    faces = np.concatenate(
        [
            np.stack([cell, cell + nx, cell + 1], 1),
            np.stack([cell + 1, cell + nx, cell + nx + 1], 1),
        ]
    ).astype(np.int64)
    normals = np.asarray(trimesh.Trimesh(vertices, faces, process=False).vertex_normals)
    return MeshModel(f"terrain {nx}x{ny}", vertices, faces, normals)


MEDIA = {"ply": "model/ply", "obj": "model/obj", "glb": "model/gltf-binary"}


def mesh_files(model: MeshModel, formats=("ply", "obj", "glb")) -> dict[str, bytes]:
    """The mesh as binary PLY, OBJ and GLB (with its vertex normals if it has them)."""
    mesh = model.trimesh()
    smooth = model.normals is not None
    writers = {
        "ply": lambda: trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=smooth),
        "obj": lambda: trimesh.exchange.obj.export_obj(mesh, include_normals=smooth).encode(),
        "glb": lambda: trimesh.exchange.gltf.export_glb(trimesh.Scene(mesh), include_normals=smooth),
    }  # fmt: skip
    return {fmt: writers[fmt]() for fmt in formats}


def _affine(scale, offset) -> list:
    return np.hstack(
        [np.diag(np.asarray(scale, float)), np.asarray(offset, float)[:, None]]
    ).tolist()


def mesh_doc(mesh: dict, *, width: int, height: int, camera: dict | None = None,
             instances: int = 1, shadows: bool = False) -> dict:  # fmt: skip
    """A scene of ``mesh`` (a partial mesh object: ``asset``, ``file`` or inline arrays).

    One instance sits at the origin; N instances stand in a row of turned,
    squashed copies (each its own transform, one shape key: the kernel
    instances them).  One point light; shadows and mirrors off unless asked, so
    the kernel's time is primary hits plus Phong shading.
    """
    objects = []
    for i in range(instances):
        if instances == 1:
            transform = _affine([1, 1, 1], [0, 0, 0])
        else:
            x = (i - (instances - 1) / 2) * 1.25
            transform = _affine([0.55, 0.55 + 0.05 * (i % 3), 0.55], [x, 0, -0.4 * (i % 2)])
        objects.append({"type": "mesh", "material": "brass", **mesh, "transform": transform})
    cam = camera or {"position": [0, 0.4, 3.2], "look_at": [0, 0, 0], "fov_y": 45}
    if instances > 1:
        cam = {"position": [0, 1.5, 6.5], "look_at": [0, 0, 0], "fov_y": 55}
    return {
        "version": 1,
        "camera": {**cam, "width": width, "height": height},
        "lights": [{"type": "point", "position": [3, 4, 5]}],
        "objects": objects,
        "render": {"samples_per_pixel": 1, "max_depth": 0, "shadows": shadows},
    }


TERRAIN_CAMERA = {"position": [0, 1.4, 2.3], "look_at": [0, 0, -0.1], "fov_y": 50}
