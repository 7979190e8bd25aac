"""Sharper hand-computed checks of the float64 reference renderer: the ShadowEpsilon
window, no self-shadow or self-reflection of planes and triangles at awkward
coordinates, and triangle coverage against a barycentric test (expected values from
tests/kernels/scalar_phong.py, independent of ``kernels/reference.py``)."""

from __future__ import annotations

import numpy as np
import pytest

from kernels.reference import primary_hits, render_reference
from kernels.scene import parse_scene
from tests.kernels.scalar_phong import (
    add,
    camera_ray,
    cross,
    hit_plane,
    mat,
    mul,
    norm,
    phong,
    scene_doc,
    sub,
)  # fmt: skip

TOL = 1e-9  # absolute, on linear colour values of order 1


def test_shadow_epsilon_window():
    # Floor point (0, -1, 0), light 2 above it at (0, 1, 0); an occluding
    # triangle across the segment at height y.  A hit in the last 1e-4 of the
    # segment (t >= 1.9998) does not count; one just before it does.
    cam = {"position": [0, 0, 4], "look_at": [0, -1, 0], "width": 9, "height": 9, "fov_y": 10}
    materials = {"f": mat(0.1, 0.6, 0.0, 1)}
    lights = [{"type": "point", "position": [0, 1, 0]}]

    def centre(y):
        occluder = {"type": "triangle", "material": "f",
                    "vertices": [[-0.1, y, -0.1], [0.1, y, -0.1], [0, y, 0.1]]}  # fmt: skip
        floor = {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "f"}
        scene = parse_scene(scene_doc(cam, [floor, occluder], lights, materials, shadows=True))
        assert primary_hits(scene)[4, 4] == 0
        return render_reference(scene)[4, 4]

    lit = 0.1 + 0.6 * 1.0  # N·L = 1 at the centre
    np.testing.assert_allclose(centre(1 - 1e-4), [lit] * 3, rtol=0, atol=1e-12)  # t = 1.9999
    np.testing.assert_allclose(centre(1 - 3e-4), [0.1] * 3, rtol=0, atol=1e-12)  # t = 1.9997
    np.testing.assert_allclose(centre(1.5), [lit] * 3, rtol=0, atol=1e-12)  # beyond the light


def _tilted(kind, kr):
    """A tilted plane or large triangle with awkward coordinates, to provoke t ≈ 0 self-hits."""
    cam = {"position": [0.37, 1.91, 5.3], "look_at": [0.11, -0.9, 0.13], "width": 24, "height": 18}
    n, p0 = (0.31, 1.0, 0.17), (0.123, -1.37, 0.71)
    if kind == "plane":
        obj = {"type": "plane", "point": list(p0), "normal": list(n), "material": "m"}
    else:
        u = norm(cross(n, (1, 0, 0)))
        w = norm(cross(n, u))
        vs = [add(p0, mul(u, 40)), add(p0, add(mul(u, -20), mul(w, 35))),
              add(p0, add(mul(u, -20), mul(w, -35)))]  # fmt: skip
        obj = {"type": "triangle", "vertices": [list(v) for v in vs], "material": "m"}
    materials = {"m": mat(0.1, 0.5, 0.4, 9, kr=kr)}
    lights = [{"type": "point", "position": [-2.3, 3.1, 2.9]}]
    return cam, norm(n), p0, obj, materials, lights


@pytest.mark.parametrize("kind", ["plane", "triangle"])
def test_no_self_shadow_or_self_reflection(kind):
    cam, n, p0, obj, materials, lights = _tilted(kind, kr=0.5)
    bg = [0.2, 0.3, 0.4]
    doc = scene_doc(cam, [obj], lights, materials, shadows=True, max_depth=3, background=bg)
    scene = parse_scene(doc)
    img, hits = render_reference(scene), primary_hits(scene)
    assert (hits == 0).sum() > 200
    for y, x in zip(*np.nonzero(hits == 0), strict=True):
        o, d = camera_ray(cam, x + 0.5, y + 0.5)
        p = add(o, mul(d, hit_plane(o, d, p0, n)))
        expected = phong(p, n, d, materials["m"], lights) + 0.5 * np.array(bg)
        np.testing.assert_allclose(img[y, x], expected, rtol=0, atol=TOL)


def test_triangle_coverage_matches_barycentric_test():
    cam = {"position": [0.2, -0.1, 5], "look_at": [0, 0, 0], "width": 30, "height": 30}
    v0, v1, v2 = (-1.3, -1.1, 0.0), (0.2, 1.4, 0.0), (1.6, -0.7, 0.0)
    tri = {"type": "triangle", "vertices": [v0, v1, v2], "material": "brass"}
    hits = primary_hits(parse_scene(scene_doc(cam, [tri])))
    expected = np.full((30, 30), -1)
    for y in range(30):
        for x in range(30):
            o, d = camera_ray(cam, x + 0.5, y + 0.5)
            p = add(o, mul(d, -o[2] / d[2]))
            e = [cross(sub(b, a), sub(p, a))[2] for a, b in ((v0, v1), (v1, v2), (v2, v0))]
            if all(c > 0 for c in e) or all(c < 0 for c in e):
                expected[y, x] = 0
    np.testing.assert_array_equal(hits, expected)
