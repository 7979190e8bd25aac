"""The hard cases: scenes that break naive float32 ray tracing, in one place.

Used by the test suite (``tests/kernels/test_hard_cases.py``), the report
(``python -m benchmarks.accuracy_report`` -> ``docs/accuracy.md``) and the
speed benchmark (``python -m benchmarks.speed_vs_error``).

Every case is a scene document built for a given image size, a short account
of what it breaks and why, and the bounds the robust float32 kernel must meet
against the float64 reference (:mod:`kernels.reference`).

Metrics (:func:`measure`), all against the reference:

``hit_miss``
    share of all pixels whose pixel-centre ray hits something in one image
    and nothing in the other (``Renderer.primary_hits`` against
    ``kernels.reference.primary_hits``).
``beyond``
    share of the *counted* pixels with a channel error above 2/255.
``max_err``
    the largest channel error over the counted pixels.
``nans``
    pixels with a NaN or an infinity in any channel (over all pixels).

Errors are taken on display values, ``clamp(v, 0, 1)``: what an 8-bit image
stores (a highlight at 5.0 against 4.9 is the same white).

A pixel is *excluded* (not counted) when its 3 x 3 neighbourhood holds more
than one *path signature* in the reference.  The signature of a pixel is what
its pixel-centre ray meets in the float64 reference, bounce by bounce up to
``max_depth``: the surface hit (a primitive; the coplanar faces of one mesh
count as one surface) or the miss and, for every light, whether
that light adds to the colour there (N·L > 0 and, with shadows, unoccluded).
So silhouettes, shadow edges, terminators (Phong's specular term jumps there)
and the silhouettes and shadow edges seen in mirrors are excluded, where one
float32 ulp can decide a ray; everything inside a region that the reference
says is smooth counts, so self-shadowing ("acne"), a wrong highlight or a
lost reflection is counted wherever it happens.  The mask comes from the
reference alone, never from the image being judged (it reuses the
reference's own geometry helpers, so that it decides every ray as the
reference does).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from kernels.reference import SHADOW_EPSILON, _camera_rays, _dot, _Primitives, primary_hits
from kernels.render import scene_features
from kernels.scene import DirectionalLight, Scene, parse_scene

__all__ = [
    "BEYOND_BOUND",
    "CASES",
    "LSB",
    "VARIANTS",
    "HardCase",
    "Metrics",
    "case_scene",
    "excluded_mask",
    "measure",
    "path_signature",
    "render_variant",
]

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
    # The one-pixel brute-force kernel (render.cl), robust, for comparison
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


# ---------------------------------------------------------------------------
# Building blocks


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _mat(ambient, diffuse, specular, shininess, reflectivity=0.0) -> dict:
    def rgb(x):
        return [float(x)] * 3 if np.isscalar(x) else [float(c) for c in x]

    return {
        "ambient": rgb(ambient),
        "diffuse": rgb(diffuse),
        "specular": rgb(specular),
        "shininess": float(shininess),
        "reflectivity": float(reflectivity),
    }


MATERIALS = {
    "matte": _mat([0.1, 0.08, 0.06], [0.7, 0.5, 0.3], 0.3, 20),
    "floor": _mat(0.08, [0.45, 0.5, 0.55], 0.2, 8, 0.3),
    "ground": _mat([0.06, 0.08, 0.04], [0.35, 0.55, 0.25], 0.15, 6),
    "mirror": _mat(0.0, 0.05, 0.9, 200, 0.85),
    "blue": _mat([0.02, 0.03, 0.1], [0.15, 0.25, 0.8], 0.5, 40),
    "red": _mat([0.1, 0.02, 0.02], [0.8, 0.15, 0.1], 0.5, 40),
    "wall": _mat(0.1, [0.6, 0.6, 0.5], 0.1, 4, 0.3),
}


def _doc(width, height, camera: dict, objects: list, lights: list, **render) -> dict:
    return {
        "version": 1,
        "camera": {**camera, "width": width, "height": height},
        "background": [0.25, 0.3, 0.45],
        "ambient_light": [0.3, 0.3, 0.3],
        "lights": lights,
        "materials": copy.deepcopy(MATERIALS),
        "objects": objects,
        "render": {"samples_per_pixel": 1, "max_depth": 0, "shadows": False, **render},
    }


def _sphere(c, r, m):
    return {"type": "sphere", "center": [float(x) for x in c], "radius": float(r), "material": m}


def _plane(p, n, m):
    return {
        "type": "plane",
        "point": [float(x) for x in p],
        "normal": [float(x) for x in n],
        "material": m,
    }


def _point(p, intensity=1.0, color=(1, 1, 1)):
    return {
        "type": "point",
        "position": [float(x) for x in p],
        "color": list(color),
        "intensity": intensity,
    }


def _sun(d, intensity=0.7, color=(1.0, 0.95, 0.9)):
    return {
        "type": "directional",
        "direction": [float(x) for x in d],
        "color": list(color),
        "intensity": intensity,
    }


def _translated(doc: dict, shift) -> dict:
    """The same scene with every position moved by ``shift`` (exactly, in float64)."""
    doc = copy.deepcopy(doc)
    s = np.asarray(shift, dtype=np.float64)

    def mv(v):
        return [float(x) for x in np.asarray(v, dtype=np.float64) + s]

    cam = doc["camera"]
    cam["position"], cam["look_at"] = mv(cam["position"]), mv(cam["look_at"])
    for light in doc["lights"]:
        if light["type"] == "point":
            light["position"] = mv(light["position"])
    for obj in doc["objects"]:
        if obj["type"] == "sphere":
            obj["center"] = mv(obj["center"])
        elif obj["type"] == "plane":
            obj["point"] = mv(obj["point"])
        elif obj["type"] == "triangle":
            obj["vertices"] = [mv(v) for v in obj["vertices"]]
        else:
            obj["vertices"] = [mv(v) for v in obj["vertices"]]
    return doc


# A direction of unit length with no zero component, for translations and views.
DIAGONAL = np.array([0.6, 0.48, 0.64])


# ---------------------------------------------------------------------------
# The cases


def far_sphere(distance: float):
    """A unit sphere seen from ``distance`` radii away through a lens that frames it."""

    def build(w, h):
        centre = np.array([0.25, -0.5, 0.75])
        eye = centre + distance * DIAGONAL
        # The sphere's diameter fills 80 % of the image height
        fov = 2 * math.degrees(math.atan(1.25 / distance))
        light = centre + 6 * _unit([-0.5, 0.8, 0.6])
        cam = {"position": list(eye), "look_at": list(centre), "fov_y": fov}
        return _doc(w, h, cam, [_sphere(centre, 1, "matte")], [_point(light)])

    return build


def _base_scene(w, h, *, depth=2):
    """A sphere, a mirror sphere and a triangle on a reflective floor, shadows on."""
    cam = {"position": [0.0, 1.5, 6.0], "look_at": [0.0, 0.0, 0.0], "fov_y": 40}
    objects = [
        _plane([0, -1, 0], [0, 1, 0], "floor"),
        _sphere([0, 0, 0], 1, "matte"),
        _sphere([-2.1, -0.2, -1], 0.8, "mirror"),
        {
            "type": "triangle",
            "vertices": [[1.6, -1, -1.2], [2.8, -1, -0.2], [2.2, 1.2, -0.8]],
            "material": "red",
        },
    ]
    lights = [_point([-3, 5, 4], 0.9), _sun([0.5, -1, -0.4], 0.4)]
    return _doc(w, h, cam, objects, lights, shadows=True, max_depth=depth)


def translated(distance: float):
    def build(w, h):
        return _translated(_base_scene(w, h), distance * DIAGONAL)

    return build


def far_view(build, distance: float):
    """``build``'s scene seen from ``distance`` away through a lens that frames it as before."""

    def wrapped(w, h):
        doc = build(w, h)
        cam = doc["camera"]
        eye, at = np.array(cam["position"]), np.array(cam["look_at"])
        near = np.linalg.norm(eye - at)
        cam["position"] = list(at + distance * _unit(eye - at))
        half = math.tan(math.radians(cam["fov_y"]) / 2) * near / distance
        cam["fov_y"] = 2 * math.degrees(math.atan(half))
        return doc

    return wrapped


def telephoto(distance: float):
    """The base scene seen from ``distance`` away through a lens that frames it as before."""
    return far_view(_base_scene, distance)


def planet(w, h):
    """A sphere of radius 1e5 centred at the origin, seen from 1 unit above its surface.

    Every coordinate is a multiple of 1/128, so float32 holds the inputs exactly
    (its spacing at 10^5 is 1/128): what goes wrong is the arithmetic, not the scene.
    """
    radius = 1e5
    top = radius
    cam = {"position": [0.0, top + 1, 0.0], "look_at": [0.0, top + 0.625, -6.0], "fov_y": 50}
    objects = [
        _sphere([0, 0, 0], radius, "ground"),
        _sphere([0.40625, top + 0.5, -6.0], 0.5, "blue"),
        _sphere([-1.5, top + 0.3125, -9.0], 0.3125, "red"),
    ]
    lights = [_sun([-0.6, -0.5, -0.4], 0.8), _point([3, top + 4, -3], 0.5)]
    return _doc(w, h, cam, objects, lights, shadows=True)


def grazing(w, h):
    """A camera 2 cm above a tilted plane, looking along it; light skimming the plane."""
    n = _unit([0.05, 1.0, 0.03])
    ahead = _unit(np.cross(n, [1.0, 0.0, 0.0]))  # along the plane, roughly -z
    side = np.cross(ahead, n)
    origin = np.array([0.3, 0.0, 0.2])
    eye = origin + 0.02 * n

    def on(a, s, r):  # a point a ahead, s to the side, resting a ball of radius r
        return origin + a * ahead + s * side + r * n

    cam = {"position": list(eye), "look_at": list(eye + ahead - 0.02 * n), "fov_y": 20}
    objects = [
        _plane(origin, n, "floor"),
        _sphere(on(6, 0.3, 0.25), 0.25, "blue"),
        _sphere(on(40, -2.0, 1.5), 1.5, "red"),
        _sphere(on(150, 9.0, 5.0), 5.0, "matte"),
    ]
    # The sun 2 degrees above the plane, a point light 0.5 above it
    sun = -math.sin(math.radians(2)) * n + math.cos(math.radians(2)) * _unit(ahead - 0.4 * side)
    lights = [_sun(sun, 0.7), _point(on(12, -1.5, 0.5), 0.6)]
    return _doc(w, h, cam, objects, lights, shadows=True, max_depth=1)


def inside_sphere(w, h):
    """The camera inside a mirrored sphere, a light and a ball inside too."""
    cam = {"position": [0.7, 0.3, 0.5], "look_at": [-1.0, -0.2, -1.0], "fov_y": 70}
    objects = [
        _sphere([0, 0, 0], 2.0, "wall"),
        _sphere([-0.6, -0.5, -0.7], 0.35, "blue"),
    ]
    lights = [_point([0.2, 1.0, 0.1], 0.9)]
    return _doc(w, h, cam, objects, lights, shadows=True, max_depth=2)


def at_centre(w, h):
    """The camera exactly at a sphere's centre (b' = 0: sgn(0) must be +1)."""
    centre = [1.5, -2.0, 3.0]
    cam = {"position": centre, "look_at": [1.0, -2.2, 2.0], "fov_y": 90}
    objects = [
        _sphere(centre, 1.0, "wall"),
        _sphere([1.2, -2.25, 2.5], 0.12, "red"),
    ]
    lights = [_point([1.8, -1.6, 3.2], 0.9)]
    return _doc(w, h, cam, objects, lights, shadows=True, max_depth=1)


def light_on_surface(w, h):
    """Point lights lying exactly on a plane and on a sphere; the centre pixel hits one."""
    # Straight down at the plane: with an odd size the centre pixel's ray is the
    # optical axis and hits the light at distance 3 exactly (|light - P| = 0).
    cam = {"position": [0.0, 3.0, 0.0], "look_at": [0.0, 0.0, 0.0], "up": [0, 0, -1], "fov_y": 60}
    centre, r = np.array([1.0, 0.5, 0.3]), 0.5
    on_sphere = centre + r * _unit([-1.0, 1.0, 0.0])
    objects = [
        _plane([0, 0, 0], [0, 1, 0], "floor"),
        _sphere(centre, r, "blue"),
        _sphere([-0.9, 0.35, -0.6], 0.35, "red"),
    ]
    lights = [_point([0, 0, 0], 0.8), _point(on_sphere, 0.6), _point([0, 0, 0.9], 0.4)]
    return _doc(w, h, cam, objects, lights, shadows=True)


def shininess(n: float, *, zoom: bool):
    """A sphere's highlight with shininess n; ``zoom`` frames the highlight alone."""

    def build(w, h):
        eye, light, centre = np.array([0.0, 0.0, 5.0]), np.array([-5.0, 5.0, 5.0]), np.zeros(3)
        mats = {"shiny": _mat([0.1, 0.08, 0.06], [0.5, 0.35, 0.2], [1.0, 0.95, 0.8], n)}
        if zoom:
            # The highlight's centre: where the normal bisects L and V
            p = centre + _unit(eye)
            for _ in range(50):
                p = centre + _unit(_unit(light - p) + _unit(eye - p))
            # Frame the region where spec >= 1/255: angle of R ~ sqrt(2 ln 255 / n)
            reach = math.sqrt(2 * math.log(255) / n) / 2 * 1.5  # on the normal, with margin
            fov = 2 * math.degrees(math.atan(reach / np.linalg.norm(eye - p)))
            cam = {"position": list(eye), "look_at": list(p), "fov_y": fov}
        else:
            cam = {"position": list(eye), "look_at": [0, 0, 0], "fov_y": 35}
        objects = [_sphere(centre, 1, "shiny"), _plane([0, -1, 0], [0, 1, 0], "shiny")]
        doc = _doc(w, h, cam, objects, [_point(light)], shadows=True)
        doc["materials"].update(mats)
        return doc

    return build


def mirrors(w, h):
    """Two facing plane mirrors, a ball between them, 16 bounces."""
    cam = {"position": [0.4, 0.6, 3.0], "look_at": [-1.5, 0.0, -3.0], "fov_y": 50}
    objects = [
        _plane([-1.5, 0, 0], [1, 0, 0], "mirror"),
        _plane([1.5, 0, 0], [-1, 0, 0], "mirror"),
        _plane([0, -1, 0], [0, 1, 0], "ground"),
        _sphere([0.2, -0.4, -1.5], 0.6, "matte"),
        _sphere([-0.6, -0.7, 0.8], 0.3, "blue"),
    ]
    lights = [_point([0.5, 2.0, 0.0], 0.9)]
    return _doc(w, h, cam, objects, lights, shadows=True, max_depth=16)


def coincident(w, h, *, twins=True):
    """Two identical planes and two identical spheres with other materials, shadows on.

    The reference judges it by the same scene without the twins (``twins=False``):
    the lower index must win every tie, the same way every time, and a shadow
    ray leaving one twin must not stop on the other at t ~ 0.
    """
    cam = {"position": [0.5, 1.8, 5.0], "look_at": [0.0, 0.0, 0.0], "fov_y": 45}
    objects = [
        _plane([0, -1, 0], [0, 1, 0], "ground"),
        _plane([0, -1, 0], [0, 1, 0], "red"),
        _sphere([0.3, 0, -0.2], 1.0, "blue"),
        _sphere([0.3, 0, -0.2], 1.0, "matte"),
        _sphere([-1.6, -0.5, 0.6], 0.5, "matte"),
    ]
    if not twins:
        del objects[3], objects[1]
    lights = [_point([-3, 4, 3], 0.9)]
    return _doc(w, h, cam, objects, lights, shadows=True, max_depth=1)


def thin_triangles(distance: float):
    """A wall of 160 slivers (1:80), a fan of 0.1-degree needles, and needles that
    are degenerate once rounded to float32, all far from the origin."""

    def build(w, h):
        verts, faces = [], []
        n = 80
        for i in range(n + 1):  # a 2 x 2 wall split into vertical strips of width 0.025
            x = -1.0 + 2.0 * i / n
            verts += [[x, -1.0, 0.0], [x, 1.0, 0.0]]
        for i in range(n):
            a, b, c, d = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
            faces += [[a, c, b], [b, c, d]]
        wall = {"type": "mesh", "vertices": verts, "faces": faces, "material": "blue"}
        # A fan of needles with a common apex, sliver angles 0.1 degree
        fan_v, fan_f = [[1.4, -1.0, 0.3]], []
        for i in range(41):
            a = math.radians(60 + 0.1 * i)
            fan_v.append([1.4 + 2.2 * math.cos(a), -1.0 + 2.2 * math.sin(a), 0.3])
        for i in range(40):
            fan_f.append([0, i + 1, i + 2])
        fan = {"type": "mesh", "vertices": fan_v, "faces": fan_f, "material": "red"}
        # Needles 10^-9 wide: valid in float64, their two edges equal in float32
        deg_v, deg_f = [], []
        rng = np.random.default_rng(7)
        for i in range(30):
            v0 = np.array([-1.2 + 0.08 * i, -0.9, 0.5])
            a = _unit(rng.normal(size=3) * [1, 0.2, 1] + [0, 2.5, 0]) * 1.7
            b = _unit(np.cross(a, [0.3, 0.1, 1.0]))
            deg_v += [list(v0), list(v0 + a), list(v0 + a + 1e-9 * b)]
            deg_f.append([3 * i, 3 * i + 1, 3 * i + 2])
        needles = {"type": "mesh", "vertices": deg_v, "faces": deg_f, "material": "matte"}
        cam = {"position": [0.6, 0.4, 3.2], "look_at": [0.5, 0.0, 0.0], "fov_y": 55}
        objects = [_plane([0, -1, 0], [0, 1, 0], "ground"), wall, fan, needles]
        lights = [_point([2, 3, 4], 0.8)]
        doc = _doc(w, h, cam, objects, lights, shadows=True)
        return _translated(doc, distance * DIAGONAL)

    return build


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


# ---------------------------------------------------------------------------
# The judge's side: path signatures and the excluded mask


def _surface_keys(scene: Scene, prims: _Primitives) -> np.ndarray:
    """A label per primitive: the faces of one mesh that lie in one plane share one.

    A mesh with vertex normals is one surface: its shading is continuous across edges.

    So the edges inside a flat run of mesh faces (a wall split into slivers)
    are not taken for silhouettes, and a crack between two slivers counts.
    """
    keys: list[tuple] = []
    for i, obj in enumerate(scene.objects):
        count = len(obj.triangle_array()) if obj.type == "mesh" else 1
        # A mesh with vertex normals shades continuously across its edges: one surface
        smooth = obj.type == "mesh" and obj.arrays.normals is not None
        for _ in range(count):
            kind, geom, _ = prims.items[len(keys)]
            if smooth:
                keys.append((i,))
            elif obj.type == "mesh":
                n = geom[3] / np.linalg.norm(geom[3])
                n = n if (n[np.argmax(np.abs(n))] > 0) else -n  # one side for both facings
                offset = float(np.dot(n, geom[0]))
                keys.append((i, *np.round(n, 9), round(offset, 9)))
            else:
                keys.append((i, len(keys)))
    table = {k: j for j, k in enumerate(dict.fromkeys(keys))}
    return np.array([table[k] for k in keys], np.int64)


def path_signature(scene: Scene) -> np.ndarray:
    """int (height, width): a label of what each pixel-centre ray meets in the reference.

    Two pixels get the same label iff their rays hit the same surfaces (a
    primitive; coplanar faces of one mesh count as one), bounce by bounce, with the same set of lights contributing at each hit (N·L > 0
    and, with shadows, not occluded), as the float64 reference decides them.
    """
    cam = scene.camera
    width, height = cam.width, cam.height
    prims = _Primitives(scene)
    pix = np.arange(width * height)
    o, d = _camera_rays(scene, pix % width + 0.5, pix // width + 0.5)
    lights = []
    for light in scene.lights:
        if isinstance(light, DirectionalLight):
            lights.append((False, -_unit(light.direction)))
        else:
            lights.append((True, np.asarray(light.position, dtype=np.float64)))
    surface = _surface_keys(scene, prims)
    columns = []
    alive = np.arange(len(pix))
    leaving = np.full(len(pix), -1, np.int32)
    for _depth in range(scene.render.max_depth + 1):
        t, index = prims.nearest(o, d, leaving)
        col = np.full(len(pix), -2, np.int64)  # -2: the path ended earlier
        col[alive] = np.where(index >= 0, surface[index], -1)
        columns.append(col)
        hit = index >= 0
        o, d, t, index, alive = o[hit], d[hit], t[hit], index[hit], alive[hit]
        if len(alive) == 0:
            break
        p = o + t[:, None] * d
        _, n = prims.normals(o, d, p, index)  # the shading normal, facing the ray
        for is_point, value in lights:
            bits = np.zeros(len(pix), np.int64)
            if is_point:
                to_light = value - p
                dist = np.linalg.norm(to_light, axis=-1)
                with np.errstate(invalid="ignore", divide="ignore"):
                    l_dir = to_light / dist[:, None]
                l_dir[dist == 0] = 0.0
            else:
                dist = np.full(len(p), np.inf)
                l_dir = np.broadcast_to(value, p.shape).copy()
            lit = (_dot(n, l_dir) > 0) & (dist > 0)
            if scene.render.shadows and lit.any():
                sel = np.flatnonzero(lit)
                ts, _ = prims.nearest(p[sel], l_dir[sel], index[sel])
                blocked = ts < (1 - SHADOW_EPSILON) * dist[sel] if is_point else np.isfinite(ts)
                lit[sel[blocked]] = False
            bits[alive] = lit
            columns.append(bits)
        kr = prims.kr[index]
        go = kr > 0
        d = d[go] - 2 * _dot(d[go], n[go])[:, None] * n[go]
        o, leaving, alive = p[go], index[go], alive[go]
        if len(alive) == 0:
            break
    table = np.stack(columns, axis=1)
    _, labels = np.unique(table, axis=0, return_inverse=True)
    return labels.reshape(height, width)


def excluded_mask(labels: np.ndarray) -> np.ndarray:
    """bool (height, width): pixels whose 3 x 3 neighbourhood holds more than one label."""
    padded = np.pad(labels, 1, mode="edge")
    h, w = labels.shape
    mask = np.zeros(labels.shape, bool)
    for dy in range(3):
        for dx in range(3):
            mask |= padded[dy : dy + h, dx : dx + w] != labels
    return mask


# ---------------------------------------------------------------------------
# Measuring a kernel variant


@dataclass
class Metrics:
    hit_miss: float  # share of all pixels; nan where not measured
    beyond: float  # share of counted pixels beyond 2/255
    max_err: float  # over counted pixels, display values
    nans: int  # pixels with a NaN or Inf
    excluded: float  # share of pixels not counted
    seconds: float = float("nan")

    def passes(self, hit_miss_bound: float) -> bool:
        return (
            self.nans == 0
            and self.beyond <= BEYOND_BOUND
            and not self.hit_miss > hit_miss_bound  # nan (not measured) passes
        )


@dataclass
class Judge:
    """What the reference says about a scene, computed once per scene."""

    image: np.ndarray  # float64 (h, w, 3)
    hits: np.ndarray  # int32 (h, w)
    excluded: np.ndarray  # bool (h, w)

    @classmethod
    def of(cls, scene: Scene) -> Judge:
        from kernels.reference import render_reference

        return cls(
            render_reference(scene), primary_hits(scene), excluded_mask(path_signature(scene))
        )


def render_variant(renderer, case: HardCase | str, variant: str, width: int, height: int):
    """(scene, RenderResult, primary hits or None) of ``case`` in ``variant``."""
    v = VARIANTS[variant]
    scene = case_scene(case, width, height, v["precision"])
    features = None
    if not v.get("packet", True):
        features = dataclasses.replace(scene_features(scene, robust=v["robust"]), packet=False)
    result = renderer.render(
        scene, robust=v["robust"], extra_options=v["extra_options"], features=features
    )
    hits = None
    if not v["extra_options"]:
        hits = renderer.primary_hits(scene, robust=v["robust"], features=features)
    return scene, result, hits


def measure(image: np.ndarray, hits: np.ndarray | None, judge: Judge) -> Metrics:
    """Metrics of a kernel image (and its primary hits) against the reference."""
    bad = ~np.isfinite(image).all(axis=2)
    shown = np.clip(np.nan_to_num(image.astype(np.float64), nan=0.0), 0, 1)
    err = np.abs(shown - np.clip(judge.image, 0, 1)).max(axis=2)
    err[bad] = 1.0
    counted = ~judge.excluded
    beyond = float((err[counted] > 2 * LSB).mean()) if counted.any() else 0.0
    max_err = float(err[counted].max()) if counted.any() else 0.0
    hm = float("nan") if hits is None else float(((hits >= 0) != (judge.hits >= 0)).mean())
    return Metrics(hm, beyond, max_err, int(bad.sum()), float(judge.excluded.mean()))
