"""Packing a scene for the kernel: flat float64 arrays, then the kernel's precision and BVHs.

:func:`pack_scene` flattens the parsed models (camera-relative in float64 for
the robust variant); :func:`device_scene` rounds them to the kernel's
precision and, for the packet builds, orders spheres, ellipsoids and
triangles by their BVHs.  The array names are the kernel's parameter names
(:mod:`kernels.abi`).

Everything per primitive is whole-array numpy: the only Python loop runs
over the document's objects (a mesh of a million faces is one step of it).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from kernels.bvh import build_bvh, outward
from kernels.faces import Faces, triangle_rows
from kernels.instancing import Instances, device_instances, instanced_keys, pack_instances
from kernels.scene import DirectionalLight, Mesh, Plane, Scene, Sphere, Triangle

__all__ = ["DeviceScene", "Packed", "device_scene", "pack_scene"]


@dataclass
class Packed:
    """A scene flattened into the kernel's arrays (float64 here)."""

    spheres: np.ndarray  # (n, 4) centre, radius
    sphere_mat: np.ndarray
    planes: np.ndarray  # (2n, 4) point, unit normal
    plane_mat: np.ndarray
    triangles: np.ndarray  # (3n, 4) v0, e1, e2 (w: the unit normal)
    triangle_mat: np.ndarray
    materials: np.ndarray  # (3m, 4)
    lights: np.ndarray  # (2l, 4)
    camera: np.ndarray  # (6, 4)
    sphere_ids: np.ndarray  # flattened document index of each sphere
    plane_ids: np.ndarray
    triangle_ids: np.ndarray
    # (3n, 4) the rows of A⁻¹ (w: b) of each ellipsoid {A u + b : |u| = 1}
    ellipsoids: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    ellipsoid_mat: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    ellipsoid_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    # (3n, 4) unit corner normals per triangle (w 1), or w 0 for a flat face;
    # empty when no triangle of the scene has vertex normals
    triangle_normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    # meshes that share a shape (kernels/instancing.py)
    instances: Instances = field(default_factory=Instances.empty)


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
    """Per kind, the rows (spheres, planes) or arrays (triangles) of each object in one pass."""

    spheres: list = field(default_factory=list)
    sphere_mat: list = field(default_factory=list)
    sphere_ids: list = field(default_factory=list)
    ellipsoids: list = field(default_factory=list)  # (centre, radius, 3 x 4 transform)
    ellipsoid_mat: list = field(default_factory=list)
    ellipsoid_ids: list = field(default_factory=list)
    planes: list = field(default_factory=list)
    plane_mat: list = field(default_factory=list)
    plane_ids: list = field(default_factory=list)
    tris: list = field(default_factory=list)  # a Faces per mesh or triangle
    tri_mat: list = field(default_factory=list)  # (material, count) per object
    tri_ids: list = field(default_factory=list)  # (first flat id, count) per object
    instanced: list = field(default_factory=list)  # (mesh, material, first flat id)


def _collect(scene: Scene, materials: _Materials) -> _Primitives:
    out = _Primitives()
    shared = instanced_keys(scene)
    flat = 0  # the primitive's number in document order, meshes expanded
    for obj in scene.objects:
        index = materials.index(obj.material)
        if isinstance(obj, Mesh) and obj.shape_key in shared:
            out.instanced.append((obj, index, flat))
            flat += len(obj.arrays.kept)
            continue
        if isinstance(obj, Sphere) and obj.transform is None:
            out.spheres.append((*obj.center, obj.radius))
            out.sphere_mat.append(index)
            out.sphere_ids.append(flat)
        elif isinstance(obj, Sphere):
            out.ellipsoids.append((obj.center, obj.radius, obj.transform))
            out.ellipsoid_mat.append(index)
            out.ellipsoid_ids.append(flat)
        elif isinstance(obj, Plane):
            out.planes.append((*obj.point, *obj.normal))
            out.plane_mat.append(index)
            out.plane_ids.append(flat)
        else:
            assert isinstance(obj, (Mesh, Triangle))
            faces = Faces.of(obj)
            count = faces.index.shape[1]
            out.tris.append(faces)
            out.tri_mat.append((index, count))
            out.tri_ids.append((flat, count))
            flat += count
            continue
        flat += 1
    return out


def _ellipsoid_rows(prims: _Primitives, shift: np.ndarray) -> np.ndarray:
    """(3n, 4): the rows of A⁻¹ and of b, for {M x + t : |x - c| = r} = {A u + b : |u| = 1}.

    A = r M and b = M c + t - shift, in float64 before any rounding.
    """
    if not prims.ellipsoids:
        return np.zeros((0, 4))
    c = np.array([e[0] for e in prims.ellipsoids], np.float64)  # (n, 3)
    r = np.array([e[1] for e in prims.ellipsoids], np.float64)  # (n,)
    t = np.array([e[2] for e in prims.ellipsoids], np.float64)  # (n, 3, 4)
    m = t[:, :, :3]
    rows = np.empty((len(c), 3, 4))
    rows[:, :, :3] = np.linalg.inv(m) / r[:, None, None]
    rows[:, :, 3] = np.einsum("nij,nj->ni", m, c) + t[:, :, 3] - shift
    return rows.reshape(-1, 4)


def _sphere_rows(prims: _Primitives, shift: np.ndarray) -> np.ndarray:
    sph = np.zeros((len(prims.spheres), 4))
    if prims.spheres:
        sph[:] = prims.spheres
        sph[:, :3] -= shift
    return sph


def _plane_rows(prims: _Primitives, shift: np.ndarray) -> np.ndarray:
    pl = np.zeros((2 * len(prims.planes), 4))
    if prims.planes:
        raw = np.asarray(prims.planes, dtype=np.float64)
        pl[0::2, :3] = raw[:, :3] - shift
        pl[1::2, :3] = raw[:, 3:] / np.linalg.norm(raw[:, 3:], axis=1, keepdims=True)
    return pl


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


def _runs(pairs: list) -> np.ndarray:
    """(n, 2) int64 of a list of (value, count) pairs, one per object."""
    return np.asarray(pairs, np.int64).reshape(-1, 2)


def pack_scene(scene: Scene, *, camera_relative: bool = True) -> Packed:
    """Flatten ``scene`` into float64 arrays for the kernel.

    With ``camera_relative`` every position is moved so that the camera sits
    at the origin, in float64 before any rounding to float32: what is near
    the camera is then near the origin, where float32 is densest.  Transforms
    are applied here too (vertices, normals by (M⁻¹)ᵀ, ellipsoid maps).
    """
    eye = np.asarray(scene.camera.position, dtype=np.float64)
    shift = eye if camera_relative else np.zeros(3)
    materials = _Materials(scene)
    prims = _collect(scene, materials)
    tri, corners = triangle_rows(prims.tris, shift)
    mat_runs, id_runs = _runs(prims.tri_mat), _runs(prims.tri_ids)
    tri_mat = np.repeat(mat_runs[:, 0], mat_runs[:, 1]).astype(np.int32)
    # Flat ids: each object's first id plus the face's number within it
    counts = id_runs[:, 1]
    starts = np.repeat(id_runs[:, 0] - (np.cumsum(counts) - counts), counts)
    tri_ids = (starts + np.arange(int(counts.sum()))).astype(np.int32)

    def arr(x, width=4):
        return np.asarray(x, dtype=np.float64).reshape(-1, width)

    def idx(x):
        return np.asarray(x, dtype=np.int32)

    return Packed(
        _sphere_rows(prims, shift), idx(prims.sphere_mat), _plane_rows(prims, shift), idx(prims.plane_mat),
        tri, tri_mat, arr(materials.rows), arr(_light_rows(scene, shift)),
        arr(_camera_rows(scene, eye, shift)), idx(prims.sphere_ids), idx(prims.plane_ids), tri_ids,
        ellipsoids=_ellipsoid_rows(prims, shift), ellipsoid_mat=idx(prims.ellipsoid_mat),
        ellipsoid_ids=idx(prims.ellipsoid_ids), triangle_normals=corners,
        instances=pack_instances(prims.instanced, shift),
    )  # fmt: skip


@dataclass
class DeviceScene:
    """A packed scene in the kernel's precision, BVHs built, ready for buffers."""

    arrays: dict  # name -> ndarray in kernel order
    sphere_ids: np.ndarray  # document number of each sphere slot
    plane_ids: np.ndarray
    triangle_ids: np.ndarray
    bvh_seconds: float
    ellipsoid_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    instance_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    shape_faces: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    geometry: list = field(default_factory=list)  # per instanced shape: its source (stats)


def _bvh_for(lo: np.ndarray, hi: np.ndarray, real) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(order, boxes in ``real`` rounded outwards, links) of a BVH over the bounds."""
    tree = build_bvh(lo, hi)
    boxes = np.zeros((2 * len(tree.lo), 4), dtype=real)
    if len(tree.lo):
        blo, bhi = outward(tree.lo, tree.hi, real)
        boxes[0::2, :3], boxes[1::2, :3] = blo, bhi
    return tree.order, boxes, tree.link


def ellipsoid_bounds(rows: np.ndarray, real) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (n, 3) of the ellipsoids whose rows are ``rows`` (3n, 4), as rounded.

    The ellipsoid the kernel sees is {A u + b} with A the exact inverse of the
    rounded A⁻¹; its extent along axis i is |row i of A|.  The kernel solves
    in ``real``, so the box is widened by a few of its ulps of the extent and
    of |b| (its hit points may lie that far outside the exact surface).
    """
    m = rows.astype(np.float64).reshape(-1, 3, 4)
    a = np.linalg.inv(m[:, :, :3])
    half = np.linalg.norm(a, axis=2)
    b = m[:, :, 3]
    pad = 16 * np.finfo(real).eps * (half + np.abs(b))
    return b - half - pad, b + half + pad


def device_scene(packed: Packed, real, *, bvh: bool, shapes=None) -> DeviceScene:
    """Convert ``packed`` to ``real`` and, with ``bvh``, build the BVHs.

    Bounds are taken of the primitives as the kernel will see them (after
    rounding to ``real``), so that a rounded sphere never pokes out of its box.
    Without ``bvh`` (the brute-force build) the trees are empty.  ``shapes``
    supplies the instanced shapes (see :func:`kernels.instancing.device_instances`).
    """
    t = time.perf_counter()
    spheres = packed.spheres.astype(real)
    ells = packed.ellipsoids.astype(real).reshape(-1, 3, 4)
    tris = packed.triangles.astype(real).reshape(-1, 3, 4)
    corners = packed.triangle_normals.astype(real).reshape(-1, 3, 4)
    s_ids, e_ids, t_ids = packed.sphere_ids, packed.ellipsoid_ids, packed.triangle_ids
    s_mat, e_mat, t_mat = packed.sphere_mat, packed.ellipsoid_mat, packed.triangle_mat
    no_boxes, no_links = np.zeros((0, 4), dtype=real), np.zeros((0, 2), dtype=np.int32)
    arrays = {f"{kind}_{part}": empty for kind in ("sphere", "ellipsoid", "triangle")
              for part, empty in (("box", no_boxes), ("link", no_links))}  # fmt: skip
    if bvh:
        c = spheres[:, :3].astype(np.float64)
        r = spheres[:, 3:4].astype(np.float64)
        order, boxes, link = _bvh_for(c - r, c + r, real)
        spheres, s_ids, s_mat = spheres[order], s_ids[order], s_mat[order]
        arrays["sphere_box"], arrays["sphere_link"] = boxes, link
        order, boxes, link = _bvh_for(*ellipsoid_bounds(ells, real), real)
        ells, e_ids, e_mat = ells[order], e_ids[order], e_mat[order]
        arrays["ellipsoid_box"], arrays["ellipsoid_link"] = boxes, link
        v = tris[:, :, :3].astype(np.float64)
        v[:, 1] += v[:, 0]
        v[:, 2] += v[:, 0]
        order, boxes, link = _bvh_for(v.min(axis=1), v.max(axis=1), real)
        tris, t_ids, t_mat = np.take(tris, order, axis=0), t_ids[order], t_mat[order]
        if len(corners):
            corners = np.take(corners, order, axis=0)
        arrays["triangle_box"], arrays["triangle_link"] = boxes, link
    arrays.update(
        spheres=spheres, sphere_mat=s_mat, planes=packed.planes.astype(real),
        plane_mat=packed.plane_mat, triangles=tris.reshape(-1, 4), triangle_mat=t_mat,
        materials=packed.materials.astype(real), lights=packed.lights.astype(real),
        camera=packed.camera.astype(real), n_spheres=len(s_mat), n_planes=len(packed.plane_mat),
        n_triangles=len(t_mat), n_lights=len(packed.lights) // 2,
        ellipsoids=ells.reshape(-1, 4), ellipsoid_mat=e_mat, n_ellipsoids=len(e_mat),
        triangle_normals=corners.reshape(-1, 4), n_normals=len(corners),
    )  # fmt: skip
    inst = device_instances(packed.instances, real, bvh=bvh, shapes=shapes)
    arrays.update(inst.arrays)
    return DeviceScene(arrays, s_ids, packed.plane_ids, t_ids, time.perf_counter() - t, e_ids,
                       inst.instance_ids, inst.shape_faces, inst.geometry)  # fmt: skip
