"""The hard cases: scenes that break naive float32 ray tracing, in one place.

Used by the test suite (``tests/kernels/test_hard_cases.py``), the report
(``python -m benchmarks.accuracy_report`` -> ``docs/accuracy.md``) and the
speed benchmark (``python -m benchmarks.speed_vs_error``).

Every case is a scene document built for a given image size, a short account
of what it breaks and why, and the bounds the robust float32 kernel must meet
against the float64 reference (:mod:`kernels.reference`).

How a kernel image is judged against the reference (metrics, the excluded
pixels): :mod:`benchmarks.hard_cases_judge`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

from benchmarks.hard_case_scenes import (
    at_centre,
    coincident,
    far_sphere,
    far_view,
    grazing,
    inside_sphere,
    light_on_surface,
    mirrors,
    planet,
    shininess,
    telephoto,
    thin_triangles,
    translated,
)
from kernels.scene import Scene, parse_scene

__all__ = ["BEYOND_BOUND", "CASES", "LSB", "VARIANTS", "HardCase", "case_scene"]

LSB = 1 / 255
BEYOND_BOUND = 0.001
"""Robust float32: at most this share of counted pixels beyond 2/255, on every case."""

# The kernel variants compared: scene precision, host/kernel robust switch, extra build flags.
VARIANTS: dict[str, dict] = {
    "naive fp32": {"precision": "fp32", "robust": False, "extra_options": ()},
    "robust fp32": {"precision": "fp32", "robust": True, "extra_options": ()},
    "robust fp64": {"precision": "fp64", "robust": True, "extra_options": ()},
    "fast-math fp32": {
        "precision": "fp32",
        "robust": True,
        "extra_options": ("-cl-fast-relaxed-math",),
    },
    # The one-pixel brute-force build (LANES = 1, no BVH) of the same source, robust
    "plain fp32": {"precision": "fp32", "robust": True, "extra_options": (), "packet": False},
}


@dataclass(frozen=True)
class HardCase:
    name: str
    title: str
    why: str
    build: object  # (width, height) -> scene document
    hit_miss_bound: float = 0.001
    """Robust fp32: the most share of all pixels whose hit/miss may differ."""
    naive_fails: dict = field(default_factory=dict)
    """What the naive float32 kernel is asserted to get wrong: metric -> lower bound."""
    odd_size: bool = False
    """The scene wants an odd width and height (a pixel centre on the optical axis)."""
    judge_build: object = None
    """The scene the reference renders instead, where it differs (see ``coincident``)."""


CASES: dict[str, HardCase] = {
    c.name: c
    for c in [
        HardCase(
            "far sphere 1e3",
            "unit sphere from 10³ radii, narrow lens",
            "textbook b² − 4c: c = f·f − r² loses r² in float32",
            far_sphere(1e3),
            naive_fails={"hit_miss": 0.02},
        ),
        HardCase(
            "far sphere 1e4",
            "unit sphere from 10⁴ radii, narrow lens",
            "r² below half an ulp of f·f: the textbook form sees a random disc",
            far_sphere(1e4),
            naive_fails={"hit_miss": 0.10},
        ),
        HardCase(
            "planet 1e5",
            "sphere of radius 10⁵ seen from 1 above its surface",
            "f·f − r² cancels; the near root (−b − √Δ)/2 cancels too",
            planet,
            naive_fails={"beyond": 0.004},
        ),
        HardCase(
            "translated 1e4",
            "whole scene moved 10⁴ from the origin, shadows + reflections",
            "hit points carry 10⁻³ of rounding: a fixed t_min = 10⁻⁴ gives acne",
            translated(1e4),
            naive_fails={"beyond": 0.05},
        ),
        HardCase(
            "translated 1e5",
            "whole scene moved 10⁵ from the origin, shadows + reflections",
            "float32 spacing 0.008 at 10⁵: the scene itself no longer fits",
            translated(1e5),
            naive_fails={"beyond": 0.10},
        ),
        HardCase(
            "telephoto 1e3",
            "the same scene seen from 10³ away through a narrow lens",
            "camera-relative coordinates cannot help: secondary rays start 10³ from the origin",
            telephoto(1e3),
            naive_fails={"beyond": 0.05},
        ),
        HardCase(
            "grazing plane",
            "camera 2 cm above a tilted plane, looking to the horizon",
            "hit points 10²–10⁴ away at grazing angles; shadow and mirror rays skim the plane",
            grazing,
            naive_fails={"beyond": 0.001},
        ),
        HardCase(
            "inside sphere",
            "camera inside a reflective sphere, light inside",
            "rays leave the inside: only the far root may be hit again",
            inside_sphere,
            naive_fails={"beyond": 0.01},
        ),
        HardCase(
            "at centre",
            "camera exactly at a sphere's centre",
            "b' = 0: with OpenCL's sign(0) = 0, q = 0 and every ray misses",
            at_centre,
        ),
        HardCase(
            "light on surface",
            "point lights on a plane and on a sphere; one pixel hits a light",
            "|light − P| = 0 makes normalize() NaN; shadow rays end on the light's surface",
            light_on_surface,
            odd_size=True,
        ),
        HardCase(
            "shininess 0",
            "specular exponent 0",
            "max(0, R·V)⁰ = 1 everywhere lit: pow(0, 0) must be 1",
            shininess(0.0, zoom=False),
        ),
        HardCase(
            "shininess 1e4",
            "exponent 10⁴, framed on the highlight",
            "pow() multiplies the error of R·V by n",
            shininess(1e4, zoom=True),
            naive_fails={"beyond": 0.01},
        ),
        HardCase(
            "shininess 1e6",
            "exponent 10⁶, framed on the highlight",
            "R·V near 1 is quantised to 6·10⁻⁸ in float32; × 10⁶",
            shininess(1e6, zoom=True),
            naive_fails={"beyond": 0.1},
        ),
        HardCase(
            "mirrors depth 16",
            "two facing plane mirrors, 16 bounces, shadows",
            "each bounce restarts on a surface; errors compound",
            mirrors,
        ),
        HardCase(
            "coincident surfaces",
            "two identical planes and two identical spheres, other materials",
            "exact ties: the lower index must win, the same way every time",
            coincident,
            judge_build=partial(coincident, twins=False),
        ),
        HardCase(
            "coincident 1e4",
            "the coincident surfaces seen from 10⁴ away, narrow lens",
            "hit points 10⁴ from the camera: the offset must still clear the twin surface",
            far_view(coincident, 1e4),
            judge_build=far_view(partial(coincident, twins=False), 1e4),
            naive_fails={"beyond": 0.2},
        ),
        HardCase(
            "thin triangles 1e5",
            "160 slivers (1:80), 40 needles (0.1°), 30 needles 10⁻⁹ wide, 10⁵ from the origin",
            "vertices rounded to 4·10⁻³ at 10⁵: cracks between slivers; t on a sliver is"
            " 1/sin(angle) ulps off its plane (self-shadowing); 10⁻⁹ needles are degenerate"
            " in float32 (NaN normals)",
            thin_triangles(1e5),
            naive_fails={"hit_miss": 0.001, "beyond": 0.005},
        ),
        HardCase(
            "telephoto 1e4",
            "the telephoto scene from 10⁴ away",
            "hit points 10⁴ from the camera are 10⁻³ off in float32; an offset of"
            " 256 ulps (Wächter–Binder's) is 0.25 there, 16 ulps 0.016",
            telephoto(1e4),
            naive_fails={"beyond": 0.2},
        ),
    ]
}


# The Revision 2 cases (smooth normals, transforms, ellipsoids, instances) live
# beside this module; they use its building blocks, defined above.
from benchmarks.hard_cases_rev2 import rev2_cases  # noqa: E402

CASES.update((c.name, c) for c in rev2_cases())


def case_scene(
    case: HardCase | str, width: int, height: int, precision: str = "fp32", *, judge=False
) -> Scene:
    """The parsed scene of ``case`` at about ``width`` x ``height``, at ``precision``.

    With ``judge``, the scene the reference renders for it (the same but for
    ``coincident``).
    """
    case = CASES[case] if isinstance(case, str) else case
    if case.odd_size:
        width, height = width | 1, height | 1
    build = case.judge_build if judge and case.judge_build else case.build
    doc = build(width, height)
    doc["render"]["precision"] = precision
    return parse_scene(doc)
