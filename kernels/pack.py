"""Packing a scene for the kernel: flat float64 arrays, then the kernel's precision and BVHs.

:func:`pack_scene` flattens the parsed models (camera-relative in float64 for
the robust variant); :func:`device_scene` rounds them to the kernel's
precision and, for the packet builds, orders spheres and triangles by their
BVHs.  The array names are the kernel's parameter names (:mod:`kernels.abi`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from kernels.bvh import build_bvh, outward
from kernels.scene import DirectionalLight, Mesh, Plane, Scene, Sphere, Triangle

__all__ = ["DeviceScene", "Packed", "device_scene", "pack_scene"]


@dataclass
class Packed:
    """A scene flattened into the kernel's arrays (float64 here)."""

    spheres: np.ndarray  # (n, 4) centre, radius
    sphere_mat: np.ndarray
    planes: np.ndarray  # (2n, 4) point, unit normal
    plane_mat: np.ndarray
    triangles: np.ndarray  # (3n, 4) v0, e1, e2
    triangle_mat: np.ndarray
    materials: np.ndarray  # (3m, 4)
    lights: np.ndarray  # (2l, 4)
    camera: np.ndarray  # (6, 4)
    sphere_ids: np.ndarray  # flattened document index of each sphere
    plane_ids: np.ndarray
    triangle_ids: np.ndarray


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


class _Materials:
    """The material rows, each material once, numbered in order of first use."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self.names: dict[str, int] = {}
        self.rows: list[list[float]] = []

    def index(self, name: str) -> int:
        if name not in self.names:
            m = self.scene.material(name)
            self.names[name] = len(self.names)
            self.rows.extend(
                [[*m.ambient, m.shininess], [*m.diffuse, m.reflectivity], [*m.specular, 0.0]]
            )
        return self.names[name]


@dataclass
class _Primitives:
    """Plain tuples per kind, collected in one pass; the arithmetic is vectorised later."""

    spheres: list = field(default_factory=list)
    sphere_mat: list = field(default_factory=list)
    sphere_ids: list = field(default_factory=list)
    planes: list = field(default_factory=list)
    plane_mat: list = field(default_factory=list)
    plane_ids: list = field(default_factory=list)
    tris: list = field(default_factory=list)
    tri_mat: list = field(default_factory=list)
    tri_ids: list = field(default_factory=list)


def _collect(scene: Scene, materials: _Materials) -> _Primitives:
    out = _Primitives()
    flat = 0  # the primitive's number in document order, meshes expanded
    for obj in scene.objects:
        if isinstance(obj, Sphere):
            out.spheres.append((*obj.center, obj.radius))
            out.sphere_mat.append(materials.index(obj.material))
            out.sphere_ids.append(flat)
            flat += 1
        elif isinstance(obj, Plane):
            out.planes.append((*obj.point, *obj.normal))
            out.plane_mat.append(materials.index(obj.material))
            out.plane_ids.append(flat)
            flat += 1
        else:
            assert isinstance(obj, (Mesh, Triangle))
            faces = obj.triangles() if isinstance(obj, Mesh) else [obj.vertices]
            index = materials.index(obj.material)
            out.tris.extend(faces)
            out.tri_mat.extend([index] * len(faces))
            out.tri_ids.extend(range(flat, flat + len(faces)))
            flat += len(faces)
    return out


def _geometry(prims: _Primitives, shift: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(spheres, planes, triangles) in the kernel's layout, moved by -shift."""
    sph = np.zeros((len(prims.spheres), 4))
    if prims.spheres:
        sph[:] = prims.spheres
        sph[:, :3] -= shift
    pl = np.zeros((2 * len(prims.planes), 4))
    if prims.planes:
        raw = np.asarray(prims.planes, dtype=np.float64)
        pl[0::2, :3] = raw[:, :3] - shift
        pl[1::2, :3] = raw[:, 3:] / np.linalg.norm(raw[:, 3:], axis=1, keepdims=True)
    tri = np.zeros((3 * len(prims.tris), 4))
    if prims.tris:
        v = np.asarray(prims.tris, dtype=np.float64)  # (n, 3 vertices, 3)
        e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
        n = np.cross(e1, e2)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        tri[0::3, :3], tri[1::3, :3], tri[2::3, :3] = v[:, 0] - shift, e1, e2
        tri[0::3, 3], tri[1::3, 3], tri[2::3, 3] = n[:, 0], n[:, 1], n[:, 2]
    return sph, pl, tri


def _light_rows(scene: Scene, shift: np.ndarray) -> list:
    lights = []
    for light in scene.lights:
        intensity = [c * light.intensity for c in light.color]
        if isinstance(light, DirectionalLight):
            lights += [[*(-_unit(light.direction)), 0.0], [*intensity, 0.0]]
        else:
            lights += [[*(np.asarray(light.position) - shift), 1.0], [*intensity, 0.0]]
    return lights


def _camera_rows(scene: Scene, eye: np.ndarray, shift: np.ndarray) -> list:
    """The camera frame of scene.md in float64, then background and ambient light."""
    cam = scene.camera
    forward = _unit(np.subtract(cam.look_at, cam.position))
    right = _unit(np.cross(forward, cam.up))
    true_up = np.cross(right, forward)
    h = math.tan(math.radians(cam.fov_y) / 2)
    aspect = cam.width / cam.height
    return [
        [*(eye - shift), 0.0],
        [*forward, 0.0],
        [*(right * h * aspect), 0.0],
        [*(true_up * h), 0.0],
        [*scene.background, 0.0],
        [*scene.ambient_light, 0.0],
    ]


def pack_scene(scene: Scene, *, camera_relative: bool = True) -> Packed:
    """Flatten ``scene`` into float64 arrays for the kernel.

    With ``camera_relative`` every position is moved so that the camera sits
    at the origin, in float64 before any rounding to float32: what is near
    the camera is then near the origin, where float32 is densest.
    """
    eye = np.asarray(scene.camera.position, dtype=np.float64)
    shift = eye if camera_relative else np.zeros(3)
    materials = _Materials(scene)
    prims = _collect(scene, materials)
    sph, pl, tri = _geometry(prims, shift)

    def arr(x, width=4):
        return np.asarray(x, dtype=np.float64).reshape(-1, width)

    def idx(x):
        return np.asarray(x, dtype=np.int32)

    return Packed(
        sph, idx(prims.sphere_mat), pl, idx(prims.plane_mat), tri, idx(prims.tri_mat),
        arr(materials.rows), arr(_light_rows(scene, shift)), arr(_camera_rows(scene, eye, shift)),
        idx(prims.sphere_ids), idx(prims.plane_ids), idx(prims.tri_ids),
    )  # fmt: skip


@dataclass
class DeviceScene:
    """A packed scene in the kernel's precision, BVHs built, ready for buffers."""

    arrays: dict  # name -> ndarray in kernel order
    sphere_ids: np.ndarray  # document number of each sphere slot
    plane_ids: np.ndarray
    triangle_ids: np.ndarray
    bvh_seconds: float


def _bvh_for(lo: np.ndarray, hi: np.ndarray, real) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(order, boxes in ``real`` rounded outwards, links) of a BVH over the bounds."""
    tree = build_bvh(lo, hi)
    boxes = np.zeros((2 * len(tree.lo), 4), dtype=real)
    if len(tree.lo):
        blo, bhi = outward(tree.lo, tree.hi, real)
        boxes[0::2, :3], boxes[1::2, :3] = blo, bhi
    return tree.order, boxes, tree.link


def device_scene(packed: Packed, real, *, bvh: bool) -> DeviceScene:
    """Convert ``packed`` to ``real`` and, with ``bvh``, build the BVHs.

    Bounds are taken of the primitives as the kernel will see them (after
    rounding to ``real``), so that a rounded sphere never pokes out of its box.
    Without ``bvh`` (the brute-force build) the trees are empty.
    """
    t = time.perf_counter()
    spheres = packed.spheres.astype(real)
    tris = packed.triangles.astype(real).reshape(-1, 3, 4)
    s_ids, t_ids = packed.sphere_ids, packed.triangle_ids
    s_mat, t_mat = packed.sphere_mat, packed.triangle_mat
    no_boxes, no_links = np.zeros((0, 4), dtype=real), np.zeros((0, 2), dtype=np.int32)
    arrays = {"sphere_box": no_boxes, "sphere_link": no_links,
              "triangle_box": no_boxes, "triangle_link": no_links}  # fmt: skip
    if bvh:
        c = spheres[:, :3].astype(np.float64)
        r = spheres[:, 3:4].astype(np.float64)
        order, boxes, link = _bvh_for(c - r, c + r, real)
        spheres, s_ids, s_mat = spheres[order], s_ids[order], s_mat[order]
        arrays["sphere_box"], arrays["sphere_link"] = boxes, link
        v = tris[:, :, :3].astype(np.float64)
        corners = np.stack([v[:, 0], v[:, 0] + v[:, 1], v[:, 0] + v[:, 2]], axis=1)
        order, boxes, link = _bvh_for(corners.min(axis=1), corners.max(axis=1), real)
        tris, t_ids, t_mat = tris[order], t_ids[order], t_mat[order]
        arrays["triangle_box"], arrays["triangle_link"] = boxes, link
    arrays.update(
        spheres=spheres, sphere_mat=s_mat, planes=packed.planes.astype(real),
        plane_mat=packed.plane_mat, triangles=tris.reshape(-1, 4), triangle_mat=t_mat,
        materials=packed.materials.astype(real), lights=packed.lights.astype(real),
        camera=packed.camera.astype(real), n_spheres=len(s_mat), n_planes=len(packed.plane_mat),
        n_triangles=len(t_mat), n_lights=len(packed.lights) // 2,
    )  # fmt: skip
    return DeviceScene(arrays, s_ids, packed.plane_ids, t_ids, time.perf_counter() - t)
