"""The scenes of the hard cases (:mod:`benchmarks.hard_cases`): building blocks
(materials, objects, lights, a translation of a whole scene) and one builder per
case, each ``(width, height) -> scene document``.
"""

from __future__ import annotations

import copy
import math

import numpy as np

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


def _light(kind: str, where: str, v, intensity, color) -> dict:
    return {
        "type": kind,
        where: [float(x) for x in v],
        "color": list(color),
        "intensity": intensity,
    }


def _point(p, intensity=1.0, color=(1, 1, 1)):
    return _light("point", "position", p, intensity, color)


def _sun(d, intensity=0.7, color=(1.0, 0.95, 0.9)):
    return _light("directional", "direction", d, intensity, color)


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
