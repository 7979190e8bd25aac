"""The host side of the renderer: ``render(scene) -> float image + stats``.

A :class:`Renderer` holds one OpenCL context and queue.  ``render`` packs a
parsed :class:`~kernels.scene.Scene` into flat arrays (:mod:`kernels.pack`:
float64, then converted once to the kernel's precision), picks the program variant the
scene needs (:class:`~kernels.program.Features`), and runs the kernel over
bands of rows ("tiles"): after each tile it reports progress and honours a
cancel.  Only the finished image crosses back to the host.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import pyopencl as cl

from kernels import abi
from kernels.device import select_device
from kernels.geocache import DEFAULT_DEVICE_BYTES, DeviceShapes, GeometryCache
from kernels.instancing import instanced_keys
from kernels.pack import DeviceScene, Packed, device_scene, pack_scene
from kernels.program import Features, build_program
from kernels.scene import Mesh, Plane, Scene, Sphere, Triangle

__all__ = [
    "Packed",
    "RenderCancelled",
    "RenderError",
    "RenderResult",
    "Renderer",
    "pack_scene",
    "render",
    "scene_features",
]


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
# size at the first launch, so letting it choose by image size would pay
# that for every new resolution (docs/design.md has the measurements).  The
# global size is padded to a multiple (the kernel ignores pixels past the image).
LOCAL_SIZE = (8, 1)


def _pad(n: int) -> int:
    return -(-n // LOCAL_SIZE[0]) * LOCAL_SIZE[0]


def scene_features(scene: Scene, *, robust: bool = True) -> Features:
    """The kernel variant ``scene`` needs: what it lacks is compiled out."""
    kinds = {type(o) for o in scene.objects}
    spheres = [o for o in scene.objects if isinstance(o, Sphere)]
    return Features(
        spheres=any(o.transform is None for o in spheres),
        planes=Plane in kinds,
        triangles=bool(kinds & {Triangle, Mesh}),
        ellipsoids=any(o.transform is not None for o in spheres),
        normals=any(isinstance(o, Mesh) and o.arrays.normals is not None for o in scene.objects),
        instances=bool(instanced_keys(scene)),
        shadows=scene.render.shadows and bool(scene.lights),
        max_depth=scene.render.max_depth,
        spp_k=scene.render.grid,
        many_lights=len(scene.lights) > 1,
        fp64=scene.render.precision == "fp64",
        robust=robust,
    )


class Renderer:
    """One OpenCL context and queue on one device; not thread-safe.

    ``geometry`` is this host's cache of prepared shapes (none: each shape is
    prepared anew); ``device_bytes`` bounds the shapes kept uploaded between
    renders (``self.shapes``, :class:`kernels.geocache.DeviceShapes`).
    """

    def __init__(self, device: str | cl.Device | None = None, *,
                 geometry: GeometryCache | None = None,
                 device_bytes: int = DEFAULT_DEVICE_BYTES):  # fmt: skip
        try:
            self.device = device if isinstance(device, cl.Device) else select_device(device)
            self.context = cl.Context([self.device])
            self.queue = cl.CommandQueue(self.context)
        except cl.Error as exc:
            raise RenderError(f"cannot open the OpenCL device: {exc}") from exc
        self.device_name = self.device.name
        self.shapes = DeviceShapes(self._buffer, device_bytes, geometry)

    def _buffer(self, a: np.ndarray, dtype=None) -> cl.Buffer:
        # OpenCL refuses zero-sized buffers: pass one dummy element instead
        data = np.ascontiguousarray(a, dtype=dtype)
        if data.size == 0:
            data = np.zeros(8, dtype=data.dtype)
        flags = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
        return cl.Buffer(self.context, flags, hostbuf=data)

    def _prepare(self, scene: Scene, robust: bool, features: Features | None, extra_options):
        packed = pack_scene(scene, camera_relative=robust)
        feats = features or scene_features(scene, robust=robust)
        try:
            program, origin = build_program(self.context, feats, extra_options=extra_options)
        except cl.Error as exc:
            raise RenderError(f"kernel build failed: {exc}") from exc
        except RuntimeError as exc:
            raise RenderError(str(exc)) from exc
        real = np.float64 if feats.fp64 else np.float32
        return feats, program, origin, device_scene(packed, real, bvh=feats.packet,
                                                    shapes=self.shapes)  # fmt: skip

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
        inst = np.empty_like(ids)
        out = cl.Buffer(self.context, cl.mem_flags.WRITE_ONLY, ids.nbytes)
        inst_out = cl.Buffer(self.context, cl.mem_flags.WRITE_ONLY, inst.nbytes)
        kernel = cl.Kernel(program, "primary_hits")
        bw, bh = feats.block
        values = {**dev.arrays, "width": cam.width, "height": cam.height, "ids": out,
                  "inst_ids": inst_out}  # fmt: skip
        # NOTE: the kernel does not own its arguments: keep them alive until it ran
        args = abi.kernel_args(abi.PRIMARY_HITS, values, self._buffer)
        kernel.set_args(*args)
        grid = (_pad(-(-cam.width // bw)), -(-cam.height // bh))
        cl.enqueue_nd_range_kernel(self.queue, kernel, grid, LOCAL_SIZE)
        cl.enqueue_copy(self.queue, ids, out)
        cl.enqueue_copy(self.queue, inst, inst_out)
        del args
        # Map (kind, index within kind) to the document's flattened numbering
        kind, index = abi.decode_hits(ids)
        table = {
            abi.KINDS["KIND_SPHERE"]: dev.sphere_ids,
            abi.KINDS["KIND_PLANE"]: dev.plane_ids,
            abi.KINDS["KIND_TRIANGLE"]: dev.triangle_ids,
            abi.KINDS["KIND_ELLIPSOID"]: dev.ellipsoid_ids,
        }
        result = np.full(ids.shape, -1, dtype=np.int32)
        for k, flat in table.items():
            sel = (ids >= 0) & (kind == k) & (inst < 0)
            result[sel] = flat[index[sel]]
        # An instance's face: the instance's first id plus the face's number in its shape
        sel = (ids >= 0) & (inst >= 0)
        result[sel] = dev.instance_ids[inst[sel]] + dev.shape_faces[index[sel]]
        return result

    def render_pixels(self, scene: Scene, pixels: np.ndarray, *, robust: bool = True) -> np.ndarray:
        """float32 (n, 3): ``scene``'s pixels ``pixels`` (indices y * width + x).

        The same integrator as :meth:`render` at the scene's precision, in a
        variant built with ``pixel_list`` (kernels/error_estimate.py uses it).
        """
        pixels = np.ascontiguousarray(pixels, dtype=np.int32)
        cam, settings = scene.camera, scene.render
        colours = np.zeros((len(pixels), 3), dtype=np.float32)
        if len(pixels) == 0:
            return colours
        if pixels.min() < 0 or pixels.max() >= cam.width * cam.height:
            raise ValueError("pixels must lie in 0 .. width * height - 1")
        feats = dataclasses.replace(scene_features(scene, robust=robust), pixel_list=True)
        feats, program, _, dev = self._prepare(scene, robust, feats, ())
        try:
            out = cl.Buffer(self.context, cl.mem_flags.WRITE_ONLY, colours.nbytes)
            values = {**dev.arrays, "width": cam.width, "height": cam.height, "image": out,
                      "max_depth": settings.max_depth, "spp_k": settings.grid,
                      "shadows": settings.shadows, "pixels": pixels,
                      "n_pixels": len(pixels)}  # fmt: skip
            kernel = cl.Kernel(program, "render_pixels")
            # NOTE: the kernel does not own its arguments: keep them alive until it ran
            args = abi.kernel_args(abi.RENDER_PIXELS, values, self._buffer)
            kernel.set_args(*args)
            grid = (_pad(-(-len(pixels) // feats.lanes)),)
            cl.enqueue_nd_range_kernel(self.queue, kernel, grid, LOCAL_SIZE[:1])
            cl.enqueue_copy(self.queue, colours, out)
            del args
        except cl.Error as exc:
            raise RenderError(f"OpenCL error: {exc}") from exc
        return colours

    def _run_tiles(self, kernel, width, band, blocks, tile_rows, spp, progress, cancelled):
        """Launch ``kernel`` over the rows ``band = (y0, y1)`` in bands of whole
        block rows through the global offset (``y0`` a multiple of the block height).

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
        start, height = band
        row0 = start
        while row0 < height:
            n = min(rows, height - row0)
            grid, offset = (blocks_x, -(-n // bh)), (0, row0 // bh)
            t0 = time.perf_counter()
            try:
                cl.enqueue_nd_range_kernel(self.queue, kernel, grid, LOCAL_SIZE, offset)
            finally:
                # Wait even when an exception (Ctrl-C) arrives between the launch and
                # here: the kernel writes into the image, which the unwinding frees.
                # pyopencl releases the GIL while it waits.
                self.queue.finish()
            took = time.perf_counter() - t0
            row0 += n
            done = (row0 - start) / (height - start)
            if progress is not None:
                progress(done)
            if cancelled is not None and done < 1 and cancelled():
                raise RenderCancelled(f"cancelled after {row0 - start} of {height - start} rows")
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
        rows: tuple[int, int] | None = None,
        on_rows=None,
        robust: bool = True,
        features: Features | None = None,
        extra_options: tuple[str, ...] = (),
    ) -> RenderResult:
        """Render ``scene``; see docs/interfaces.md for the contract. ``rows=(y0, y1)``
        renders only those rows (an image of ``y1 - y0`` rows, bit-identical to the
        same rows of the whole image; ``y0`` a multiple of 16, the tallest block).
        ``on_rows(pixels, done)`` is called after each band, before ``progress``, with
        the ``done`` rows finished so far (float32, a view valid only during the
        call): what a live preview shows (:mod:`jobs.preview`).

        ``robust``, ``features`` and ``extra_options`` select other variants
        for the benchmarks and the accuracy suite; the defaults are the
        product's.
        """
        t_start = time.perf_counter()
        feats, program, built, dev = self._prepare(scene, robust, features, extra_options)
        t_built = time.perf_counter()

        cam, settings = scene.camera, scene.render
        y0, y1 = _band(rows, cam.height)
        image = np.empty((y1 - y0, cam.width, 3), dtype=np.float32)
        try:
            # The kernel writes straight into the numpy array: on a CPU device a
            # USE_HOST_PTR buffer is that memory, so no copy crosses back
            out = cl.Buffer(self.context, cl.mem_flags.WRITE_ONLY | cl.mem_flags.USE_HOST_PTR,
                            hostbuf=image)  # fmt: skip
            values = {**dev.arrays, "width": cam.width, "height": cam.height, "image": out,
                      "max_depth": settings.max_depth, "spp_k": settings.grid,
                      "shadows": settings.shadows, "row0": y0}  # fmt: skip
            kernel = cl.Kernel(program, "render")
            # NOTE: the kernel does not own its arguments: keep them alive until it ran
            args = abi.kernel_args(abi.RENDER, values, self._buffer)
            kernel.set_args(*args)
            if on_rows is not None:
                progress = self._reporting(out, image, on_rows, progress)
            self._run_tiles(kernel, cam.width, (y0, y1), feats.block, tile_rows,
                            settings.samples_per_pixel, progress, cancelled)  # fmt: skip
            self._read_back(out, image)
            del args
        except cl.MemoryError as exc:
            raise RenderError(f"out of device memory: {exc}") from exc
        except cl.Error as exc:
            raise RenderError(f"OpenCL error: {exc}") from exc
        t_end = time.perf_counter()
        stats = self._stats(scene, feats, dev, built, extra_options, t_start, t_built, t_end)
        if rows is not None:  # a band: its own camera rays
            stats["rays"] = cam.width * (y1 - y0) * settings.samples_per_pixel
            stats["mrays_per_s"] = stats["rays"] / max(t_end - t_start, 1e-9) / 1e6
        return RenderResult(image, stats)

    def _read_back(self, out, image: np.ndarray) -> None:
        """Map ``out`` once so ``image`` (its host memory) is coherent: a no-op on
        PoCL's CPU device, a copy where the device kept its own memory."""
        mapped, _ = cl.enqueue_map_buffer(self.queue, out, cl.map_flags.READ, 0,
                                          image.shape, image.dtype)  # fmt: skip
        if mapped.ctypes.data != image.ctypes.data:
            image[...] = mapped
        mapped.base.release()

    def _reporting(self, out, image: np.ndarray, on_rows, progress):
        """The progress callback that first hands the finished rows to ``on_rows``,
        read through a map of ``out`` (coherent on any device; no copy on a CPU)."""
        height = image.shape[0]

        def report(fraction: float) -> None:
            done = min(height, round(fraction * height))
            mapped, _ = cl.enqueue_map_buffer(self.queue, out, cl.map_flags.READ, 0,
                                              image.shape, image.dtype)  # fmt: skip
            try:
                on_rows(mapped[:done], done)
            finally:
                mapped.base.release()
            if progress is not None:
                progress(fraction)

        return report

    def _stats(self, scene: Scene, feats: Features, dev: DeviceScene, built: bool,
               extra_options, t_start: float, t_built: float, t_end: float) -> dict:  # fmt: skip
        """The stats dict of docs/interfaces.md."""
        rays = scene.camera.width * scene.camera.height * scene.render.samples_per_pixel
        seconds = t_end - t_start
        a = dev.arrays
        instanced = int(a["instance_info"][:, 3].sum()) if a["n_instances"] else 0
        variant = feats.describe(
            a["n_spheres"], a["n_planes"], a["n_triangles"] + instanced, len(scene.lights),
            scene.render.shadows and bool(scene.lights), scene.render.max_depth,
            scene.render.samples_per_pixel, n_ellipsoids=a["n_ellipsoids"],
            n_instances=a["n_instances"],
        )  # fmt: skip
        return {
            "render_seconds": seconds,
            "build_seconds": t_built - t_start - dev.bvh_seconds,
            "bvh_seconds": dev.bvh_seconds,
            "kernel_seconds": t_end - t_built,
            "program_built": built == "built",
            "program": built,  # kernels.program.ORIGINS
            "rays": rays,
            "mrays_per_s": rays / seconds / 1e6 if seconds > 0 else 0.0,
            "device": self.device_name,
            "kernel": variant + "".join(f" {opt.removeprefix('-cl-')}" for opt in extra_options),
            "geometry": dev.geometry,
        }


def _band(rows: tuple[int, int] | None, height: int) -> tuple[int, int]:
    """The rows ``(y0, y1)`` to render; ValueError unless 0 <= y0 < y1 <= height and
    y0 falls on a block row of every lane width (a multiple of 16)."""
    if rows is None:
        return 0, height
    y0, y1 = (int(v) for v in rows)
    if not (0 <= y0 < y1 <= height) or y0 % 16:
        raise ValueError(f"rows={rows!r}: need 0 <= y0 < y1 <= {height}, y0 a multiple of 16")
    return y0, y1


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
