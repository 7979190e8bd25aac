"""The host side of the renderer: ``render(scene) -> float image + stats``.

A :class:`Renderer` holds one OpenCL context and queue.  ``render`` packs a
parsed :class:`~kernels.scene.Scene` into flat arrays (in float64, then
converted once to the kernel's precision), picks the program variant the
scene needs (:class:`~kernels.program.Features`), and runs the kernel over
bands of rows ("tiles"): after each tile it reports progress and honours a
cancel.  Only the finished image crosses back to the host.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import pyopencl as cl

from kernels.device import select_device
from kernels.program import Features, build_program
from kernels.scene import DirectionalLight, Mesh, Plane, Scene, Sphere, Triangle

__all__ = ["RenderCancelled", "RenderError", "RenderResult", "Renderer", "render", "scene_features"]


class RenderError(RuntimeError):
    """The render could not run: a build failure, a lost device, no memory."""


class RenderCancelled(RuntimeError):
    """``cancelled()`` said yes between two tiles."""


@dataclass
class RenderResult:
    image: np.ndarray  # float32 (height, width, 3), linear, unclamped
    stats: dict = field(default_factory=dict)


# Pixels per tile: small enough for a cancel to land within ~0.1 s on the
# heavy scenes, large enough that the per-launch cost stays under 1 %.
_TILE_PIXELS = 1 << 18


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


def pack_scene(scene: Scene, *, camera_relative: bool = True) -> Packed:
    """Flatten ``scene`` into float64 arrays for the kernel.

    With ``camera_relative`` every position is moved so that the camera sits
    at the origin, in float64 before any rounding to float32: what is near
    the camera is then near the origin, where float32 is densest.
    """
    cam = scene.camera
    eye = np.asarray(cam.position, dtype=np.float64)
    shift = eye if camera_relative else np.zeros(3)

    names: dict[str, int] = {}
    rows: list[list[float]] = []

    def material_index(name: str) -> int:
        if name not in names:
            m = scene.material(name)
            names[name] = len(names)
            rows.extend(
                [[*m.ambient, m.shininess], [*m.diffuse, m.reflectivity], [*m.specular, 0.0]]
            )
        return names[name]

    spheres, sphere_mat, planes, plane_mat, tris, tri_mat = [], [], [], [], [], []
    sphere_ids, plane_ids, tri_ids = [], [], []
    flat = 0  # the primitive's number in document order, meshes expanded
    for obj in scene.objects:
        if isinstance(obj, Sphere):
            sphere_ids.append(flat)
            flat += 1
            spheres.append([*(np.asarray(obj.center) - shift), obj.radius])
            sphere_mat.append(material_index(obj.material))
        elif isinstance(obj, Plane):
            plane_ids.append(flat)
            flat += 1
            planes += [[*(np.asarray(obj.point) - shift), 0.0], [*_unit(obj.normal), 0.0]]
            plane_mat.append(material_index(obj.material))
        else:
            faces = obj.triangles() if isinstance(obj, Mesh) else [obj.vertices]
            assert isinstance(obj, (Mesh, Triangle))
            index = material_index(obj.material)
            for v0, v1, v2 in faces:
                a = np.asarray(v0, dtype=np.float64)
                tris += [[*(a - shift), 0.0], [*(np.subtract(v1, a)), 0.0],
                         [*(np.subtract(v2, a)), 0.0]]  # fmt: skip
                tri_mat.append(index)
                tri_ids.append(flat)
                flat += 1

    lights = []
    for light in scene.lights:
        intensity = [c * light.intensity for c in light.color]
        if isinstance(light, DirectionalLight):
            lights += [[*(-_unit(light.direction)), 0.0], [*intensity, 0.0]]
        else:
            lights += [[*(np.asarray(light.position) - shift), 1.0], [*intensity, 0.0]]

    # Build the camera frame of scene.md in float64
    forward = _unit(np.subtract(cam.look_at, cam.position))
    right = _unit(np.cross(forward, cam.up))
    true_up = np.cross(right, forward)
    h = math.tan(math.radians(cam.fov_y) / 2)
    aspect = cam.width / cam.height
    camera = [
        [*(eye - shift), 0.0],
        [*forward, 0.0],
        [*(right * h * aspect), 0.0],
        [*(true_up * h), 0.0],
        [*scene.background, 0.0],
        [*scene.ambient_light, 0.0],
    ]

    def arr(x, width=4):
        return np.asarray(x, dtype=np.float64).reshape(-1, width)

    def idx(x):
        return np.asarray(x, dtype=np.int32)

    return Packed(
        arr(spheres), idx(sphere_mat), arr(planes), idx(plane_mat), arr(tris), idx(tri_mat),
        arr(rows), arr(lights), arr(camera), idx(sphere_ids), idx(plane_ids), idx(tri_ids),
    )  # fmt: skip


def scene_features(scene: Scene, packed: Packed | None = None, *, robust: bool = True) -> Features:
    """The kernel variant ``scene`` needs: what it lacks is compiled out."""
    kinds = {type(o) for o in scene.objects}
    return Features(
        spheres=Sphere in kinds,
        planes=Plane in kinds,
        triangles=bool(kinds & {Triangle, Mesh}),
        shadows=scene.render.shadows and bool(scene.lights),
        max_depth=scene.render.max_depth,
        spp_k=scene.render.grid,
        many_lights=len(scene.lights) > 1,
        fp64=scene.render.precision == "fp64",
        robust=robust,
    )


class Renderer:
    """One OpenCL context and queue on one device; not thread-safe."""

    def __init__(self, device: str | cl.Device | None = None):
        try:
            self.device = device if isinstance(device, cl.Device) else select_device(device)
            self.context = cl.Context([self.device])
            self.queue = cl.CommandQueue(self.context)
        except cl.Error as exc:
            raise RenderError(f"cannot open the OpenCL device: {exc}") from exc
        self.device_name = self.device.name

    def primary_hits(self, scene: Scene, *, robust: bool = True) -> np.ndarray:
        """int32 (height, width): the primitive hit through each pixel centre, or -1.

        Primitives are numbered as :func:`kernels.reference.primary_hits`
        numbers them: objects in document order, a mesh expanding to its
        non-degenerate faces.
        """
        packed = pack_scene(scene, camera_relative=robust)
        feats = scene_features(scene, packed, robust=robust)
        program, _ = build_program(self.context, feats)
        real = np.float64 if feats.fp64 else np.float32
        cam = scene.camera
        ids = np.empty((cam.height, cam.width), dtype=np.int32)
        out = cl.Buffer(self.context, cl.mem_flags.WRITE_ONLY, ids.nbytes)
        kernel = cl.Kernel(program, "primary_hits")
        # NOTE: the kernel does not own its arguments: keep them alive until it ran
        args = [
            self._buffer(packed.spheres, real), np.int32(len(packed.spheres)),
            self._buffer(packed.planes, real), np.int32(len(packed.plane_mat)),
            self._buffer(packed.triangles, real), np.int32(len(packed.triangle_mat)),
            self._buffer(packed.camera, real), np.int32(cam.width), np.int32(cam.height), out,
        ]  # fmt: skip
        kernel.set_args(*args)
        cl.enqueue_nd_range_kernel(self.queue, kernel, (cam.width, cam.height), None)
        cl.enqueue_copy(self.queue, ids, out)
        del args
        # Map (kind, index within kind) to the document's flattened numbering
        kind, index = ids >> 28, ids & ((1 << 28) - 1)
        table = {1: packed.sphere_ids, 2: packed.plane_ids, 3: packed.triangle_ids}
        result = np.full(ids.shape, -1, dtype=np.int32)
        for k, flat in table.items():
            sel = (ids >= 0) & (kind == k)
            result[sel] = flat[index[sel]]
        return result

    def _buffer(self, a: np.ndarray, dtype) -> cl.Buffer:
        # OpenCL refuses zero-sized buffers: pass one dummy element instead
        data = np.ascontiguousarray(a, dtype=dtype)
        if data.size == 0:
            data = np.zeros(4, dtype=dtype)
        flags = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        return cl.Buffer(self.context, flags, hostbuf=data)

    def render(
        self,
        scene: Scene,
        *,
        progress=None,
        cancelled=None,
        tile_rows: int | None = None,
        robust: bool = True,
        features: Features | None = None,
        extra_options: tuple[str, ...] = (),
    ) -> RenderResult:
        """Render ``scene``; see docs/interfaces.md for the contract.

        ``robust``, ``features`` and ``extra_options`` select other variants
        for the benchmarks and the accuracy suite; the defaults are the
        product's.
        """
        t_start = time.perf_counter()
        packed = pack_scene(scene, camera_relative=robust)
        feats = features or scene_features(scene, packed, robust=robust)
        try:
            program, built = build_program(self.context, feats, extra_options=extra_options)
        except cl.Error as exc:
            raise RenderError(f"kernel build failed: {exc}") from exc
        except RuntimeError as exc:
            raise RenderError(str(exc)) from exc
        t_built = time.perf_counter()

        cam = scene.camera
        width, height = cam.width, cam.height
        real = np.float64 if feats.fp64 else np.float32
        mf = cl.mem_flags
        buf = self._buffer

        image = np.empty((height, width, 3), dtype=np.float32)
        try:
            args = [
                buf(packed.spheres, real), buf(packed.sphere_mat, np.int32),
                np.int32(len(packed.spheres)),
                buf(packed.planes, real), buf(packed.plane_mat, np.int32),
                np.int32(len(packed.plane_mat)),
                buf(packed.triangles, real), buf(packed.triangle_mat, np.int32),
                np.int32(len(packed.triangle_mat)),
                buf(packed.materials, real), buf(packed.lights, real),
                np.int32(len(scene.lights)), buf(packed.camera, real),
                np.int32(width), np.int32(height), np.int32(scene.render.max_depth),
                np.int32(scene.render.grid), np.int32(scene.render.shadows),
            ]  # fmt: skip
            out = cl.Buffer(self.context, mf.WRITE_ONLY, image.nbytes)
            kernel = cl.Kernel(program, "render")
            kernel.set_args(*args, out)

            rows = tile_rows or max(1, min(height, _TILE_PIXELS // width))
            for row0 in range(0, height, rows):
                n = min(rows, height - row0)
                cl.enqueue_nd_range_kernel(self.queue, kernel, (width, n), None, (0, row0))
                self.queue.finish()
                done = (row0 + n) / height
                if progress is not None:
                    progress(done)
                if cancelled is not None and done < 1 and cancelled():
                    raise RenderCancelled(f"cancelled after {row0 + n} of {height} rows")
            cl.enqueue_copy(self.queue, image, out)
        except cl.MemoryError as exc:
            raise RenderError(f"out of device memory: {exc}") from exc
        except cl.Error as exc:
            raise RenderError(f"OpenCL error: {exc}") from exc
        t_end = time.perf_counter()

        rays = width * height * scene.render.samples_per_pixel
        seconds = t_end - t_start
        stats = {
            "render_seconds": seconds,
            "build_seconds": t_built - t_start,
            "kernel_seconds": t_end - t_built,
            "program_built": built,
            "rays": rays,
            "mrays_per_s": rays / seconds / 1e6 if seconds > 0 else 0.0,
            "device": self.device_name,
            "kernel": feats.describe(
                len(packed.spheres),
                len(packed.plane_mat),
                len(packed.triangle_mat),
                len(scene.lights),
                scene.render.shadows and bool(scene.lights),
                scene.render.max_depth,
                scene.render.samples_per_pixel,
            ),  # fmt: skip
        }
        return RenderResult(image, stats)


_default: Renderer | None = None
_default_lock = threading.Lock()


def default_renderer(device: str | None = None) -> Renderer:
    """This process's shared :class:`Renderer` (made on first use)."""
    global _default
    with _default_lock:
        if _default is None:
            _default = Renderer(device)
        return _default


def render(scene: Scene, **kwargs) -> RenderResult:
    """Render ``scene`` with this process's default :class:`Renderer`."""
    return default_renderer().render(scene, **kwargs)
