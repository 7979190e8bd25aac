"""What the host and the kernels must agree on, stated once.

* The shared constants (hit-kind encoding, epsilons, the BVH leaf size, the
  pixel block of each lane width) reach the kernels as ``-D`` build options
  (:func:`constant_options`), made only from the numbers below.
* Each kernel's parameter list is a table of :class:`Param`.  The ``.cl``
  source takes it as macros (``GEOMETRY_FIELDS``, ``GEOMETRY_INIT``,
  ``RENDER_PARAMS``, ``PRIMARY_HITS_PARAMS``) from the generated header
  ``params.h`` (:func:`params_header`), and the host orders its arguments
  by the same table (:func:`kernel_args`), so the two cannot drift apart.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from kernels.bvh import LEAF_SIZE

__all__ = [
    "BLOCKS",
    "GEOMETRY",
    "HIT_KIND_SHIFT",
    "KINDS",
    "PRIMARY_HITS",
    "RENDER",
    "RENDER_PIXELS",
    "SHADOW_EPSILON",
    "Param",
    "constant_options",
    "decode_hits",
    "kernel_args",
    "params_header",
]

# Kinds of primitive in a hit record; primary_hits writes kind << HIT_KIND_SHIFT | index
# (a hit on an instance is a KIND_TRIANGLE with its instance beside it; KIND_SHAPE
# names the shared shapes' triangles to the traversal and is never in a hit)
KINDS = {"KIND_NONE": 0, "KIND_SPHERE": 1, "KIND_PLANE": 2, "KIND_TRIANGLE": 3,
         "KIND_ELLIPSOID": 4, "KIND_SHAPE": 5}  # fmt: skip
HIT_KIND_SHIFT = 28

# Shadow rays end at (1 - SHADOW_EPSILON) * distance (pbrt's ShadowEpsilon)
SHADOW_EPSILON = 1e-4
# The naive variant's fixed ray-start epsilon, in scene units (the textbook form)
NAIVE_T_MIN = 1e-4
# Ulps per unit of normal that a secondary ray's origin is moved off its
# surface (docs/design.md, "Robust arithmetic", says why 16)
OFFSET_ULPS = 16

# Pixels (width, height) of the block one work-item traces, by lanes per
# work-item: one AVX-512 register of float (16) or double (8), or one pixel
BLOCKS = {16: (4, 4), 8: (4, 2), 1: (1, 1)}


def constant_options(lanes: int) -> list[str]:
    """The ``-D`` options of the shared constants for a build with ``lanes`` lanes."""
    block_w, block_h = BLOCKS[lanes]
    values = {
        **KINDS,
        "HIT_KIND_SHIFT": HIT_KIND_SHIFT,
        "SHADOW_EPSILON": SHADOW_EPSILON,
        "NAIVE_T_MIN": NAIVE_T_MIN,
        "OFFSET_ULPS": OFFSET_ULPS,
        "BVH_LEAF": LEAF_SIZE,
        "LANES": lanes,
        "BLOCK_W": block_w,
        "BLOCK_H": block_h,
    }
    # repr of an int or a float constant of this module: only a number reaches the compiler
    return [f"-D{name}={value!r}" for name, value in values.items()]


def decode_hits(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(kind, index within the kind) of primary_hits' codes (meaningless where -1)."""
    return ids >> HIT_KIND_SHIFT, ids & ((1 << HIT_KIND_SHIFT) - 1)


# OpenCL C type of each kind of parameter, and the numpy type of its data
_CTYPES = {
    "real4": ("global const real4 *", None),  # None: the kernel's precision
    "int": ("global const int *", np.int32),
    "int2": ("global const int2 *", np.int32),
    "int4": ("global const int4 *", np.int32),
    "count": ("int", np.int32),
    "image": ("global float *", None),  # an output buffer the caller makes
    "ids": ("global int *", None),
}


@dataclass(frozen=True)
class Param:
    name: str
    kind: str  # a key of _CTYPES

    @property
    def decl(self) -> str:
        return f"{_CTYPES[self.kind][0]} {self.name}"


def _params(spec: str) -> tuple[Param, ...]:
    return tuple(Param(*item.split(":")) for item in spec.split())


# Geometry: per kind its primitives, their materials and count; spheres,
# ellipsoids and triangles also their BVH (boxes, links), unused by the
# brute-force build; then the triangles' corner normals (n_normals rows of 3,
# 0 when the scene has none); then the shared shapes (object space, their
# BVHs side by side) and their instances (kernels/instancing.py)
GEOMETRY = _params(
    "spheres:real4 sphere_mat:int n_spheres:count sphere_box:real4 sphere_link:int2 "
    "planes:real4 plane_mat:int n_planes:count "
    "triangles:real4 triangle_mat:int n_triangles:count triangle_box:real4 triangle_link:int2 "
    "ellipsoids:real4 ellipsoid_mat:int n_ellipsoids:count ellipsoid_box:real4 "
    "ellipsoid_link:int2 triangle_normals:real4 n_normals:count "
    "shape_triangles:real4 shape_normals:real4 n_shape_normals:count shape_box:real4 "
    "shape_link:int2 instances:real4 instance_info:int4 n_instances:count instance_box:real4 "
    "instance_link:int2"
)
RENDER = GEOMETRY + _params(
    "materials:real4 lights:real4 n_lights:count camera:real4 width:count height:count "
    "max_depth:count spp_k:count shadows:count image:image row0:count"
)
PRIMARY_HITS = GEOMETRY + _params("camera:real4 width:count height:count ids:ids inst_ids:ids")
# The pixel-list render (built with PIXEL_LIST): RENDER's inputs, the pixel
# indices y * width + x, and a compact image of n_pixels RGB rows
RENDER_PIXELS = tuple(p for p in RENDER if p.name not in ("image", "row0")) + _params(
    "pixels:int n_pixels:count image:image"
)


def params_header() -> str:
    """The text of ``params.h``: the parameter lists as macros for the ``.cl`` source."""

    def joined(params):
        return ", ".join(p.decl for p in params)

    fields = "; ".join(p.decl for p in GEOMETRY)
    init = ", ".join(p.name for p in GEOMETRY)
    return (
        "/* params.h: generated by kernels/abi.py from its parameter tables. */\n"
        f"#define GEOMETRY_FIELDS {fields};\n"
        f"#define GEOMETRY_INIT {{{init}}}\n"
        f"#define RENDER_PARAMS {joined(RENDER)}\n"
        f"#define PRIMARY_HITS_PARAMS {joined(PRIMARY_HITS)}\n"
        f"#define RENDER_PIXELS_PARAMS {joined(RENDER_PIXELS)}\n"
    )


def kernel_args(params: tuple[Param, ...], values: Mapping[str, object], buffer: Callable) -> list:
    """The kernel arguments for ``params`` in order.

    ``values`` maps each name to an array (made into a buffer by
    ``buffer(array, dtype)``), an int (a ``count``), or a ready buffer (an
    output).  A missing name raises ``KeyError``: host and table disagree.
    """
    args = []
    for p in params:
        value = values[p.name]
        dtype = _CTYPES[p.kind][1]
        if p.kind == "count":
            args.append(np.int32(value))
        elif isinstance(value, np.ndarray):
            args.append(buffer(value, dtype))
        else:
            args.append(value)
    return args
