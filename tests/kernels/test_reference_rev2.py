"""The float64 reference on Revision 2 scenes: vertex normals, transforms, instances.

Expected values are computed by hand (closed forms in the docstrings) or by an
equivalent untransformed scene; TOL is absolute on colours and positions of
order 1.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kernels.reference import _Primitives, _Tracer, primary_hits, render_reference
from kernels.scene import parse_scene

TOL = 1e-9
CAMERA = {"position": [0, 0, 5], "look_at": [0, 0, 0], "width": 24, "height": 18}
DIFFUSE = {"ambient": [0, 0, 0], "diffuse": [1, 1, 1], "specular": [0, 0, 0], "shininess": 1}
GLOW = {"ambient": [1, 0.5, 0.25], "diffuse": [0, 0, 0], "specular": [0, 0, 0], "shininess": 1}
MIRROR = {"ambient": [0, 0, 0], "diffuse": [0, 0, 0], "specular": [0, 0, 0], "shininess": 1,
          "reflectivity": 1}  # fmt: skip


def scene(objects, camera=CAMERA, lights=(), **render):
    return parse_scene(
        {
            "version": 1,
            "camera": camera,
            "ambient_light": [1, 1, 1],
            "lights": list(lights),
            "materials": {"diffuse": DIFFUSE, "glow": GLOW, "mirror": MIRROR},
            "objects": objects,
            "render": render,
        }
    )


def hit(sc, origin, direction):
    """(t, index, Ng, Ns) of one ray through the reference's own primitives."""
    prims = _Primitives(sc)
    o = np.array([origin], np.float64)
    d = np.array([direction], np.float64)
    d /= np.linalg.norm(d)
    t, index = prims.nearest(o, d, np.array([-1], np.int32))
    p = o + t[:, None] * d
    ng, ns = prims.normals(o, d, p, index)
    return t[0], index[0], ng[0], ns[0]


def rotation_z90_scale_x2(shift=(0, 0, 0)):
    """M = R_z(90°) · diag(2, 1, 1): the x axis, stretched by 2, becomes the y axis."""
    return [[0, -1, 0, shift[0]], [2, 0, 0, shift[1]], [0, 0, 1, shift[2]]]


# -- ellipsoids ---------------------------------------------------------------


@pytest.mark.parametrize("shift", [(0, 0, 0), (1e5, -1e5, 1e5)])
def test_rotated_ellipsoid_hit_and_normal_by_hand(shift):
    """x² + y²/4 + z² = 1 (moved by ``shift``): a ray down -y at x = 0.5 meets it at y = √3.

    t = 5 - √3; the outward normal is ∇ = (2x, y/2, 2z) ∝ (0.5, √3/4, 0).
    """
    sphere = {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "diffuse",
              "transform": rotation_z90_scale_x2(shift)}  # fmt: skip
    sc = scene([sphere])
    sx, sy, sz = shift
    t, index, ng, ns = hit(sc, (sx + 0.5, sy + 5, sz), (0, -1, 0))
    assert index == 0
    tol = TOL * (1 + max(map(abs, shift)))  # float64 rounding of coordinates of 1e5
    assert abs(t - (5 - math.sqrt(3))) < tol
    expected = np.array([0.5, math.sqrt(3) / 4, 0]) / math.hypot(0.5, math.sqrt(3) / 4)
    np.testing.assert_allclose(ng, expected, atol=1e-9)
    np.testing.assert_array_equal(ng, ns)


def test_ray_inside_ellipsoid_hits_the_far_side():
    sphere = {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "diffuse",
              "transform": rotation_z90_scale_x2()}  # fmt: skip
    t, index, ng, _ = hit(scene([sphere]), (0, 0, 0), (0, 1, 0))
    assert index == 0 and abs(t - 2) < TOL
    np.testing.assert_allclose(ng, [0, -1, 0], atol=TOL)  # turned to face the ray


def test_uniformly_scaled_sphere_renders_as_the_plain_sphere():
    light = {"type": "point", "position": [-4, 5, 6]}
    plain = {"type": "sphere", "center": [0.5, -0.25, -1], "radius": 1.5, "material": "brass"}
    moved = {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "brass",
             "transform": [[1.5, 0, 0, 0.5], [0, 1.5, 0, -0.25], [0, 0, 1.5, -1]]}  # fmt: skip
    floor = {"type": "plane", "point": [0, -2, 0], "normal": [0, 1, 0], "material": "mirror"}
    a = render_reference(scene([plain, floor], lights=[light], shadows=True, max_depth=2))
    b = render_reference(scene([moved, floor], lights=[light], shadows=True, max_depth=2))
    assert np.abs(a).max() > 0.1
    np.testing.assert_allclose(a, b, atol=TOL)


# -- smooth triangles ------------------------------------------------------------


def smooth(normals, material="diffuse", transform=None):
    mesh = {"type": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "faces": [[0, 1, 2]],
            "normals": normals, "material": material}  # fmt: skip
    if transform is not None:
        mesh["transform"] = transform
    return mesh


def test_interpolated_normal_by_hand():
    """At (0.25, 0.25, 0): b = (0.5, 0.25, 0.25), Ns = normalize(0.5 z + 0.25 x + 0.25 y) = (1, 1, 2)/√6."""
    sc = scene([smooth([[0, 0, 1], [1, 0, 0], [0, 1, 0]])])
    t, index, ng, ns = hit(sc, (0.25, 0.25, 1), (0, 0, -1))
    assert index == 0 and abs(t - 1) < TOL
    np.testing.assert_allclose(ng, [0, 0, 1], atol=TOL)
    np.testing.assert_allclose(ns, np.array([1, 1, 2]) / math.sqrt(6), atol=TOL)
    # seen from below, Ng turns to -z and Ns with it
    _, _, ng, ns = hit(sc, (0.25, 0.25, -1), (0, 0, 1))
    np.testing.assert_allclose(ng, [0, 0, -1], atol=TOL)
    np.testing.assert_allclose(ns, -np.array([1, 1, 2]) / math.sqrt(6), atol=TOL)


def test_shading_uses_the_interpolated_normal():
    """Diffuse only, directional light straight down: colour = Ns · L = 2/√6."""
    light = {"type": "directional", "direction": [0, 0, -1]}
    sc = scene([smooth([[0, 0, 1], [1, 0, 0], [0, 1, 0]])], lights=[light])
    color = _Tracer(sc).trace(np.array([[0.25, 0.25, 1.0]]), np.array([[0.0, 0.0, -1.0]]))
    np.testing.assert_allclose(color[0], [2 / math.sqrt(6)] * 3, atol=TOL)


def test_normal_against_the_face_is_flipped_and_zero_falls_back():
    sc = scene([smooth([[0, 0, -1], [0, 0, -1], [0, 0, -1]])])
    _, _, ng, ns = hit(sc, (0.25, 0.25, 1), (0, 0, -1))
    np.testing.assert_allclose(ns, ng, atol=TOL)
    # n_a + n_b = 0 at the midpoint of edge ab (u = 0.5, v = 0): Ns falls back to Ng
    sc = scene([smooth([[1, 0, 1], [-1, 0, -1], [0, 0, 1]])])
    _, index, ng, ns = hit(sc, (0.5, 0, 1), (0, 0, -1))
    assert index == 0
    np.testing.assert_array_equal(ns, ng)


def test_mirror_direction_uses_the_interpolated_normal():
    """d = -z reflected about Ns = (1, 1, 2)/√6 is r = (2, 2, 1)/3: it meets a glowing sphere there.

    About Ng it would go straight up, where nothing is.
    """
    p = np.array([0.25, 0.25, 0.0])
    r = np.array([2, 2, 1]) / 3
    target = {"type": "sphere", "center": (p + 10 * r).tolist(), "radius": 1, "material": "glow"}
    sc = scene([smooth([[0, 0, 1], [1, 0, 0], [0, 1, 0]], "mirror"), target], max_depth=1)
    color = _Tracer(sc).trace(np.array([[0.25, 0.25, 1.0]]), np.array([[0.0, 0.0, -1.0]]))
    np.testing.assert_allclose(color[0], GLOW["ambient"], atol=TOL)


def test_grazing_rays_on_a_smooth_mesh_stay_finite():
    """Rays almost in the plane of a smooth, tilted-normal mesh: no NaN, Ns on Ng's side."""
    normals = [[0.9, 0, 0.1], [0, -0.9, 0.1], [-0.5, 0.5, 0.01]]
    light = {"type": "point", "position": [0.3, 0.3, 1e-3]}
    # Rays meet z = 0 at 0.7°-1°, where the triangle is: a band of rows at fov 2°.
    camera = {"position": [-3, 0.3, 0.05], "look_at": [1, 0.3, 0], "up": [0, 0, 1],
              "width": 16, "height": 16, "fov_y": 2}  # fmt: skip
    sc = scene([smooth(normals, "brass")], camera=camera, lights=[light], shadows=True)
    image = render_reference(sc)
    assert np.isfinite(image).all()
    assert (primary_hits(sc) == 0).any()


# -- transformed meshes and instances ---------------------------------------------


def test_mirrored_instance_far_from_origin_equals_the_moved_mesh():
    """x → 1e5 - x (a mirror, det < 0) on a smooth mesh equals the same mesh moved by hand.

    The mirrored normals are (M⁻¹)ᵀ n = (-nx, ny, nz).
    """
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.5]])
    normals = np.array([[0.2, 0.1, 1], [0.5, 0, 1], [0, 0.5, 1], [0.3, 0.3, 1]])
    faces = [[0, 1, 2], [1, 3, 2]]
    flip = np.array([-1, 1, 1])
    moved_v = vertices * flip + [1e5, 0, 0]
    camera = {"position": [1e5 - 0.5, 0.5, 3], "look_at": [1e5 - 0.5, 0.5, 0], "width": 20,
              "height": 20, "fov_y": 30}  # fmt: skip
    light = {"type": "point", "position": [1e5 - 2, 2, 4]}
    glow = {"type": "sphere", "center": [1e5 - 2, 1, 2], "radius": 0.5, "material": "glow"}

    def mesh(v, n, transform=None, material="brass"):
        m = {"type": "mesh", "vertices": v.tolist(), "faces": faces, "normals": n.tolist(),
             "material": material}  # fmt: skip
        if transform:
            m["transform"] = transform
        return m

    mirror = [[-1, 0, 0, 1e5], [0, 1, 0, 0], [0, 0, 1, 0]]
    a = scene([mesh(vertices, normals, mirror), glow], camera, [light], shadows=True, max_depth=1)
    b = scene([mesh(moved_v, normals * flip), glow], camera, [light], shadows=True, max_depth=1)
    ia, ib = render_reference(a), render_reference(b)
    assert (primary_hits(a) == 0).sum() > 20
    np.testing.assert_allclose(ia, ib, atol=1e-7)  # coordinates of 1e5 round at about 1e-11
    assert a.objects[0].shape_key != b.objects[0].shape_key


def test_transformed_triangle_equals_its_moved_vertices():
    tri = {"type": "triangle", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]], "material": "brass",
           "transform": [[0, 0, 1, 0.2], [0, 1, 0, -0.5], [-1, 0, 0, -0.5]]}  # fmt: skip
    moved = {"type": "triangle", "vertices": [[0.2, -0.5, -0.5], [0.2, -0.5, -1.5], [0.2, 0.5, -0.5]],
             "material": "brass"}  # fmt: skip
    light = [{"type": "point", "position": [3, 3, 3]}]
    camera = {"position": [3, 0, 2], "look_at": [0, 0, -0.8], "width": 20, "height": 16}
    a = render_reference(scene([tri], camera, light))
    b = render_reference(scene([moved], camera, light))
    assert np.abs(a).max() > 0.05
    np.testing.assert_allclose(a, b, atol=TOL)
