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

from kernels.bvh import build_bvh, outward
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


# Automatic tiles (``tile_rows=None``) are sized from the measured time of the
# previous tile to take about TILE_SECONDS each: a cancel or a lost lease then
# lands within about that, whatever the scene's cost per pixel, and a launch
# (tens of microseconds) stays far below 1 % of a tile.  The first tile has
# _FIRST_TILE_SAMPLES pixel-samples; a tile grows at most _TILE_GROWTH-fold
# over the previous one, so a fast first tile cannot make a huge second one.
TILE_SECONDS = 0.25
_FIRST_TILE_SAMPLES = 1 << 16
_TILE_GROWTH = 2


# One fixed work-group size: PoCL compiles a work-group function per local
# size at the first launch (0.2-0.3 s here), so letting it choose by image
# size would pay that for every new resolution.  Sizes from 1 to 32 work-items
# measured the same speed.  The global size is padded to a multiple (the
# kernels ignore work-items past the image).
LOCAL_SIZE = (8, 1)


def _pad(n: int) -> int:
    return -(-n // LOCAL_SIZE[0]) * LOCAL_SIZE[0]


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

    # Collect plain tuples in one pass; the arithmetic is vectorised below
    spheres, sphere_mat, planes, plane_mat, tris, tri_mat = [], [], [], [], [], []
    sphere_ids, plane_ids, tri_ids = [], [], []
    flat = 0  # the primitive's number in document order, meshes expanded
    for obj in scene.objects:
        if isinstance(obj, Sphere):
            spheres.append((*obj.center, obj.radius))
            sphere_mat.append(material_index(obj.material))
            sphere_ids.append(flat)
            flat += 1
        elif isinstance(obj, Plane):
            planes.append((*obj.point, *obj.normal))
            plane_mat.append(material_index(obj.material))
            plane_ids.append(flat)
            flat += 1
        else:
            assert isinstance(obj, (Mesh, Triangle))
            faces = obj.triangles() if isinstance(obj, Mesh) else [obj.vertices]
            index = material_index(obj.material)
            tris.extend(faces)
            tri_mat.extend([index] * len(faces))
            tri_ids.extend(range(flat, flat + len(faces)))
            flat += len(faces)

    sph = np.zeros((len(spheres), 4))
    if spheres:
        sph[:] = spheres
        sph[:, :3] -= shift
    pl = np.zeros((2 * len(planes), 4))
    if planes:
        raw = np.asarray(planes, dtype=np.float64)
        pl[0::2, :3] = raw[:, :3] - shift
        pl[1::2, :3] = raw[:, 3:] / np.linalg.norm(raw[:, 3:], axis=1, keepdims=True)
    tri = np.zeros((3 * len(tris), 4))
    if tris:
        v = np.asarray(tris, dtype=np.float64)  # (n, 3 vertices, 3)
        e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
        n = np.cross(e1, e2)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        tri[0::3, :3], tri[1::3, :3], tri[2::3, :3] = v[:, 0] - shift, e1, e2
        tri[0::3, 3], tri[1::3, 3], tri[2::3, 3] = n[:, 0], n[:, 1], n[:, 2]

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
        sph, idx(sphere_mat), pl, idx(plane_mat), tri, idx(tri_mat),
        arr(rows), arr(lights), arr(camera), idx(sphere_ids), idx(plane_ids), idx(tri_ids),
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


def device_scene(packed: Packed, real, *, packet: bool) -> DeviceScene:
    """Convert ``packed`` to ``real`` and, for the packet kernel, build the BVHs.

    Bounds are taken of the primitives as the kernel will see them (after
    rounding to ``real``), so that a rounded sphere never pokes out of its box.
    """
    t = time.perf_counter()
    spheres = packed.spheres.astype(real)
    tris = packed.triangles.astype(real).reshape(-1, 3, 4)
    s_ids, t_ids = packed.sphere_ids, packed.triangle_ids
    s_mat, t_mat = packed.sphere_mat, packed.triangle_mat
    arrays = {}
    if packet:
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
        camera=packed.camera.astype(real),
    )  # fmt: skip
    return DeviceScene(arrays, s_ids, packed.plane_ids, t_ids, time.perf_counter() - t)


def scene_features(scene: Scene, *, robust: bool = True) -> Features:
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

    def _buffer(self, a: np.ndarray, dtype=None) -> cl.Buffer:
        # OpenCL refuses zero-sized buffers: pass one dummy element instead
        data = np.ascontiguousarray(a, dtype=dtype)
        if data.size == 0:
            data = np.zeros(8, dtype=data.dtype)
        flags = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        return cl.Buffer(self.context, flags, hostbuf=data)

    def _geometry_args(self, dev: DeviceScene, packet: bool) -> list:
        """The kernel's geometry arguments, in GEOMETRY_PARAMS order."""
        a = dev.arrays
        n = np.int32
        args = [self._buffer(a["spheres"]), self._buffer(a["sphere_mat"], np.int32),
                n(len(a["sphere_mat"]))]  # fmt: skip
        if packet:
            args += [self._buffer(a["sphere_box"]), self._buffer(a["sphere_link"], np.int32)]
        args += [self._buffer(a["planes"]), self._buffer(a["plane_mat"], np.int32),
                 n(len(a["plane_mat"])), self._buffer(a["triangles"]),
                 self._buffer(a["triangle_mat"], np.int32), n(len(a["triangle_mat"]))]  # fmt: skip
        if packet:
            args += [self._buffer(a["triangle_box"]), self._buffer(a["triangle_link"], np.int32)]
        return args

    def _prepare(self, scene: Scene, robust: bool, features: Features | None, extra_options):
        packed = pack_scene(scene, camera_relative=robust)
        feats = features or scene_features(scene, robust=robust)
        try:
            program, built = build_program(self.context, feats, extra_options=extra_options)
        except cl.Error as exc:
            raise RenderError(f"kernel build failed: {exc}") from exc
        except RuntimeError as exc:
            raise RenderError(str(exc)) from exc
        real = np.float64 if feats.fp64 else np.float32
        return feats, program, built, device_scene(packed, real, packet=feats.packet)

    @staticmethod
    def _blocks(feats: Features) -> tuple[int, int]:
        """Pixels per work-item in x and y."""
        if not feats.packet:
            return 1, 1
        return (4, 2) if feats.fp64 else (4, 4)

    def primary_hits(self, scene: Scene, *, robust: bool = True,
                     features: Features | None = None) -> np.ndarray:  # fmt: skip
        """int32 (height, width): the primitive hit through each pixel centre, or -1.

        Primitives are numbered as :func:`kernels.reference.primary_hits`
        numbers them: objects in document order, a mesh expanding to its
        non-degenerate faces.
        """
        feats, program, _, dev = self._prepare(scene, robust, features, ())
        cam = scene.camera
        ids = np.empty((cam.height, cam.width), dtype=np.int32)
        out = cl.Buffer(self.context, cl.mem_flags.WRITE_ONLY, ids.nbytes)
        kernel = cl.Kernel(program, "primary_hits")
        bw, bh = self._blocks(feats)
        # NOTE: the kernel does not own its arguments: keep them alive until it ran
        args = self._geometry_args(dev, feats.packet)
        args += [self._buffer(dev.arrays["camera"]), np.int32(cam.width), np.int32(cam.height),
                 out]  # fmt: skip
        kernel.set_args(*args)
        grid = (_pad(-(-cam.width // bw)), -(-cam.height // bh))
        cl.enqueue_nd_range_kernel(self.queue, kernel, grid, LOCAL_SIZE)
        cl.enqueue_copy(self.queue, ids, out)
        del args
        # Map (kind, index within kind) to the document's flattened numbering
        kind, index = ids >> 28, ids & ((1 << 28) - 1)
        table = {1: dev.sphere_ids, 2: dev.plane_ids, 3: dev.triangle_ids}
        result = np.full(ids.shape, -1, dtype=np.int32)
        for k, flat in table.items():
            sel = (ids >= 0) & (kind == k)
            result[sel] = flat[index[sel]]
        return result

    def _run_tiles(self, kernel, width, height, blocks, tile_rows, spp, progress, cancelled):
        """Launch ``kernel`` in bands of whole block rows through the global offset.

        Each pixel's value depends only on its own coordinates, so the image is
        the same bit for bit whatever the bands are.  ``tile_rows`` fixes the
        band height; None sizes each band from the previous one's measured time
        (see TILE_SECONDS).  After each band: ``progress(fraction)``, then
        ``cancelled()`` (RenderCancelled if true).
        """
        bw, bh = blocks
        blocks_x = _pad(-(-width // bw))
        rows = tile_rows or max(1, _FIRST_TILE_SAMPLES // (width * spp))
        rows = max(bh, -(-rows // bh) * bh)
        row0 = 0
        while row0 < height:
            n = min(rows, height - row0)
            grid, offset = (blocks_x, -(-n // bh)), (0, row0 // bh)
            t0 = time.perf_counter()
            cl.enqueue_nd_range_kernel(self.queue, kernel, grid, LOCAL_SIZE, offset)
            self.queue.finish()  # pyopencl releases the GIL while it waits
            took = time.perf_counter() - t0
            row0 += n
            done = row0 / height
            if progress is not None:
                progress(done)
            if cancelled is not None and done < 1 and cancelled():
                raise RenderCancelled(f"cancelled after {row0} of {height} rows")
            if not tile_rows:
                want = n * TILE_SECONDS / max(took, 1e-6)
                rows = max(bh, int(min(want, n * _TILE_GROWTH)) // bh * bh)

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
        feats, program, built, dev = self._prepare(scene, robust, features, extra_options)
        t_built = time.perf_counter()

        cam = scene.camera
        width, height = cam.width, cam.height
        bw, bh = self._blocks(feats)
        image = np.empty((height, width, 3), dtype=np.float32)
        try:
            a = dev.arrays
            args = [
                *self._geometry_args(dev, feats.packet), self._buffer(a["materials"]),
                self._buffer(a["lights"]), np.int32(len(scene.lights)),
                self._buffer(a["camera"]), np.int32(width), np.int32(height),
                np.int32(scene.render.max_depth), np.int32(scene.render.grid),
                np.int32(scene.render.shadows),
            ]  # fmt: skip
            # The kernel writes straight into the numpy array: on a CPU device a
            # USE_HOST_PTR buffer is that memory, so no copy crosses back
            out = cl.Buffer(self.context, cl.mem_flags.WRITE_ONLY | cl.mem_flags.USE_HOST_PTR,
                            hostbuf=image)  # fmt: skip
            kernel = cl.Kernel(program, "render")
            kernel.set_args(*args, out)

            self._run_tiles(kernel, width, height, (bw, bh), tile_rows,
                            scene.render.samples_per_pixel, progress, cancelled)  # fmt: skip
            # Map once so the host view is coherent (a no-op copy on PoCL's CPU device)
            mapped, _ = cl.enqueue_map_buffer(self.queue, out, cl.map_flags.READ, 0,
                                              image.shape, image.dtype)  # fmt: skip
            if mapped.ctypes.data != image.ctypes.data:
                image[...] = mapped
            mapped.base.release()
        except cl.MemoryError as exc:
            raise RenderError(f"out of device memory: {exc}") from exc
        except cl.Error as exc:
            raise RenderError(f"OpenCL error: {exc}") from exc
        t_end = time.perf_counter()

        rays = width * height * scene.render.samples_per_pixel
        seconds = t_end - t_start
        n_spheres, n_planes = len(a["sphere_mat"]), len(a["plane_mat"])
        stats = {
            "render_seconds": seconds,
            "build_seconds": t_built - t_start - dev.bvh_seconds,
            "bvh_seconds": dev.bvh_seconds,
            "kernel_seconds": t_end - t_built,
            "program_built": built,
            "rays": rays,
            "mrays_per_s": rays / seconds / 1e6 if seconds > 0 else 0.0,
            "device": self.device_name,
            "kernel": feats.describe(
                n_spheres,
                n_planes,
                len(a["triangle_mat"]),
                len(scene.lights),
                scene.render.shadows and bool(scene.lights),
                scene.render.max_depth,
                scene.render.samples_per_pixel,
            )  # fmt: skip
            + "".join(f" {opt.removeprefix('-cl-')}" for opt in extra_options),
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
