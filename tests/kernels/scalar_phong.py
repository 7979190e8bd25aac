"""The spec's formulas in plain scalar Python (``math``), independent of
``kernels/reference.py``: vector helpers, the camera ray of one pixel, closed-form
intersections and the Phong formula, for the hand-computed checks of
tests/kernels/test_reference.py."""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "add", "sub", "mul", "dot", "cross", "norm", "camera_ray", "hit_sphere",
    "hit_plane", "phong", "mat", "scene_doc",
]  # fmt: skip


def add(a, b):
    return tuple(x + y for x, y in zip(a, b, strict=True))


def sub(a, b):
    return tuple(x - y for x, y in zip(a, b, strict=True))


def mul(a, s):
    return tuple(x * s for x in a)


def dot(a, b):
    return sum(x * y for x, y in zip(a, b, strict=True))


def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def norm(a):
    return mul(a, 1 / math.sqrt(dot(a, a)))


def camera_ray(cam, x, y):
    """Origin and direction through image position (x, y), as the spec writes it."""
    forward = norm(sub(cam["look_at"], cam["position"]))
    right = norm(cross(forward, cam.get("up", (0, 1, 0))))
    true_up = cross(right, forward)
    h = math.tan(math.radians(cam.get("fov_y", 45)) / 2)
    aspect = cam["width"] / cam["height"]
    d = add(
        add(forward, mul(right, (2 * x / cam["width"] - 1) * h * aspect)),
        mul(true_up, (1 - 2 * y / cam["height"]) * h),
    )
    return tuple(map(float, cam["position"])), norm(d)


def hit_sphere(o, d, center, radius):
    """Nearest t > 0 by the textbook quadratic (fine in float64 at these scales)."""
    f = sub(o, center)
    b = dot(f, d)
    c = dot(f, f) - radius * radius
    disc = b * b - c
    if disc < 0:
        return None
    for t in (-b - math.sqrt(disc), -b + math.sqrt(disc)):
        if t > 0:
            return t
    return None


def hit_plane(o, d, point, normal):
    return dot(sub(point, o), normal) / dot(d, normal)


def phong(p, n, d, mat, lights, ambient=(1, 1, 1)):
    """local colour at p, normal n (unit, any side: turned here), ray direction d."""
    if dot(n, d) > 0:
        n = mul(n, -1)
    v = mul(d, -1)
    out = [ambient[i] * mat["ambient"][i] for i in range(3)]
    for light in lights:
        if light["type"] == "point":
            ldir = norm(sub(light["position"], p))
        else:
            ldir = norm(mul(light["direction"], -1))
        ndl = dot(n, ldir)
        if ndl <= 0:
            continue
        r = sub(mul(n, 2 * ndl), ldir)
        spec = max(0.0, dot(r, v)) ** mat["shininess"]
        power = light.get("intensity", 1)
        color = light.get("color", (1, 1, 1))
        for i in range(3):
            out[i] += color[i] * power * (mat["diffuse"][i] * ndl + mat["specular"][i] * spec)
    return np.array(out)


def mat(ka, kd, ks, n, kr=0.0):
    return {"ambient": [ka] * 3, "diffuse": [kd] * 3, "specular": [ks] * 3, "shininess": n,
            "reflectivity": kr}  # fmt: skip


def scene_doc(camera, objects, lights=(), materials=None, **render):
    return {
        "version": 1,
        "camera": camera,
        "background": render.pop("background", [0, 0, 0]),
        "ambient_light": render.pop("ambient_light", [1, 1, 1]),
        "lights": list(lights),
        "materials": materials or {},
        "objects": objects,
        "render": render,
    }
