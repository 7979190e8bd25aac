"""Building the OpenCL programs: one module, one cache.

The kernel is one real ``.cl`` file, ``kernels/cl/trace.cl``, with its
headers beside it (as pyopencl keeps ``pyopencl/cl/``), plus ``params.h``,
generated from the parameter tables of :mod:`kernels.abi`.  A program is
specialised per scene at build time: a :class:`Features` value becomes
``-D`` build options made only from validated integers (and the constants of
:mod:`kernels.abi`), so the code for what a scene lacks is compiled out and
no scene text ever reaches the compiler.  Every variant builds the same
integrator: 16 (fp32) or 8 (fp64) lanes walking BVHs, or, for ``plain``,
one lane testing every primitive.

Built programs are cached per context and per feature set in this process;
across processes pyopencl's binary cache (``PYOPENCL_CACHE_DIR``, by default
under the user's cache directory) and PoCL's own (``POCL_CACHE_DIR``) make a
second ``brass render`` of the same kind of scene skip the compiler.
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass
from functools import cache
from importlib import resources
from weakref import WeakKeyDictionary

import pyopencl as cl

from kernels import abi

__all__ = ["Features", "build_program", "kernel_source"]


@dataclass(frozen=True)
class Features:
    """What a scene needs of the kernel; every field is a small validated integer.

    The defaults are the generic kernel: every object kind compiled in, and
    ``shadows``, ``max_depth`` and ``spp_k`` left as ``None``, which makes
    them kernel arguments instead of constants.
    """

    spheres: bool = True
    planes: bool = True
    triangles: bool = True
    ellipsoids: bool = True  # spheres under a transform
    normals: bool = True  # vertex normals on some triangles
    instances: bool = True  # meshes sharing a shape (kernels/instancing.py)
    shadows: bool | None = None
    max_depth: int | None = None
    spp_k: int | None = None
    many_lights: bool = True
    fp64: bool = False
    robust: bool = True
    packet: bool = True  # packets and BVHs; False: one lane per pixel, brute force ("plain")
    pixel_list: bool = False  # also build render_pixels (kernels/error_estimate.py)

    def __post_init__(self):
        if self.max_depth is not None and not 0 <= self.max_depth <= 16:
            raise ValueError(f"max_depth must be in 0..16, got {self.max_depth!r}")
        if self.spp_k is not None and not 1 <= self.spp_k <= 16:
            raise ValueError(f"spp_k must be in 1..16, got {self.spp_k!r}")

    @property
    def lanes(self) -> int:
        """Rays per work-item."""
        if not self.packet:
            return 1
        return 8 if self.fp64 else 16

    @property
    def block(self) -> tuple[int, int]:
        """The pixels (width, height) one work-item renders."""
        return abi.BLOCKS[self.lanes]

    @property
    def specialised(self) -> bool:
        return None not in (self.shadows, self.max_depth, self.spp_k)

    def build_options(self) -> list[str]:
        flags = {
            "BRASS_FP64": self.fp64,
            "BRASS_ROBUST": self.robust,
            "HAS_SPHERES": self.spheres,
            "HAS_PLANES": self.planes,
            "HAS_TRIANGLES": self.triangles,
            "HAS_ELLIPSOIDS": self.ellipsoids,
            "HAS_NORMALS": self.normals and self.triangles,
            "HAS_INSTANCES": self.instances and self.triangles,
            "SHADOWS": self.shadows,
            "MAX_DEPTH": self.max_depth,
            "SPP_K": self.spp_k,
            "MANY_LIGHTS": self.many_lights,
            "BRUTE_FORCE": not self.packet,
            # only when asked: the other variants' build options stay as they are
            "PIXEL_LIST": self.pixel_list or None,
        }
        # int() of a bool or a range-checked int: only digits reach the compiler
        options = [f"-D{name}={int(value)}" for name, value in flags.items() if value is not None]
        return options + abi.constant_options(self.lanes)

    def describe(self, n_spheres: int, n_planes: int, n_triangles: int, n_lights: int,
                 shadows: bool, max_depth: int, spp: int, *, n_ellipsoids: int = 0,
                 n_instances: int = 0) -> str:  # fmt: skip
        """The variant string reported in a job's stats.

        ``n_triangles`` counts an instanced shape's triangles once per instance;
        ellipsoids and instances are named only when the scene has them.
        """
        extra = "".join(
            f"{name}={n} " for name, n in (("ellipsoids", n_ellipsoids), ("instances", n_instances))
            if n
        )  # fmt: skip
        return (
            f"spheres={n_spheres} planes={n_planes} triangles={n_triangles} {extra}"
            f"lights={n_lights} shadows={int(shadows)} depth={max_depth} spp={spp} "
            f"{'fp64' if self.fp64 else 'fp32'}"
            f"{'' if self.robust else ' naive'}{'' if self.specialised else ' generic'}"
            f"{'' if self.packet else ' plain'}"
        )


_INCLUDE = re.compile(r'^#include "([A-Za-z0-9_]+\.h)"$', re.MULTILINE)


@cache
def kernel_source(name: str = "trace.cl") -> str:
    """The kernel's source with its local headers (and the generated ``params.h``) inlined.

    Inlining keeps the text self-contained, so that the build caches, which
    hash the source text, see a change to a header or a parameter table too.
    """
    base = resources.files("kernels").joinpath("cl")
    seen: set[str] = set()

    def inline(match: re.Match) -> str:
        header = match.group(1)
        if header in seen:  # each header once; they carry include guards too
            return ""
        seen.add(header)
        if header == "params.h":
            return abi.params_header()
        return _INCLUDE.sub(inline, base.joinpath(header).read_text())

    return _INCLUDE.sub(inline, base.joinpath(name).read_text())


_cache: WeakKeyDictionary[cl.Context, dict[tuple, cl.Program]] = WeakKeyDictionary()
_lock = threading.Lock()


def build_program(
    ctx: cl.Context, features: Features, *, extra_options: tuple[str, ...] = ()
) -> tuple[cl.Program, bool]:
    """The program for ``features`` on ``ctx`` and whether this call built it.

    ``extra_options`` are fixed compiler flags chosen by our own code (such as
    ``-cl-fast-relaxed-math``), never user text.
    """
    key = (features, extra_options)
    with _lock:
        programs = _cache.setdefault(ctx, {})
        program = programs.get(key)
        if program is not None:
            return program, False
    if features.fp64 and any("cl_khr_fp64" not in d.extensions for d in ctx.devices):
        raise RuntimeError(
            "precision 'fp64' needs an OpenCL device with cl_khr_fp64; "
            f"{ctx.devices[0].name} has none: use precision 'fp32'"
        )
    options = [*features.build_options(), "-cl-std=CL1.2", *extra_options]
    program = cl.Program(ctx, kernel_source()).build(options=options)
    with _lock:
        programs[key] = program
    return program, True
