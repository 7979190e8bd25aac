"""Hand-computed checks of the float64 reference renderer (``kernels/reference.py``).

Every expected value here is computed independently, in plain scalar Python
(``math``), from the formulas of ``shared/spec/scene.md``: the camera ray of
one pixel, a closed-form intersection, then the Phong formula.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from kernels.reference import primary_hits, render_reference
from kernels.scene import parse_scene, presets
from tests.kernels.scalar_phong import (
    add,
    camera_ray,
    dot,
    hit_plane,
    hit_sphere,
    mat,
    mul,
    norm,
    phong,
    scene_doc,
    sub,
)

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
TOL = 1e-9  # absolute, on linear colour values of order 1

BRASS = presets()["brass"].model_dump()


# -- (a) the brass sphere example -----------------------------------------------


def test_brass_sphere_pixels_by_hand():
    doc = json.loads((EXAMPLES / "brass-sphere.json").read_text())
    img = render_reference(parse_scene(doc))
    assert img.shape == (480, 640, 3) and img.dtype == np.float64
    cam = doc["camera"]
    checked = 0
    for x, y in [(320, 240), (300, 200), (280, 180), (350, 290), (250, 240), (320, 170), (0, 0)]:
        o, d = camera_ray(cam, x + 0.5, y + 0.5)
        t = hit_sphere(o, d, (0, 0, 0), 1)
        if t is None:
            expected = np.array(doc["background"], float)
        else:
            p = add(o, mul(d, t))
            expected = phong(p, norm(p), d, BRASS, doc["lights"])
            checked += 1
        np.testing.assert_allclose(img[y, x], expected, rtol=0, atol=TOL)
    assert checked == 6
    # The highlight is bright and unclamped somewhere.
    assert img.max() > 1.0


# -- (b) misses ---------------------------------------------------------------------


def test_miss_is_background_and_no_objects():
    cam = {"position": [0, 0, 5], "look_at": [0, 0, 0], "width": 8, "height": 6}
    doc = scene_doc(
        cam,
        [{"type": "sphere", "center": [0, 0, -100], "radius": 1, "material": "brass"}],  # fmt: skip
        background=[0.1, 0.2, 0.3],
    )
    img = render_reference(parse_scene(doc))
    np.testing.assert_array_equal(img, np.broadcast_to([0.1, 0.2, 0.3], (6, 8, 3)))
    assert (primary_hits(parse_scene(doc)) == -1).all()
    # Sphere behind the camera: t < 0 only, a miss.
    doc["objects"][0]["center"] = [0, 0, 10]
    np.testing.assert_array_equal(render_reference(parse_scene(doc))[3, 4], [0.1, 0.2, 0.3])


# -- (c) shadows ----------------------------------------------------------------------


def _shadow_scene(look_at, shadows):
    cam = {"position": [0, 1, 8], "look_at": look_at, "width": 33, "height": 33, "fov_y": 20}
    materials = {"floor": mat(0.1, 0.6, 0.3, 10), "ball": mat(0.2, 0.5, 0.5, 20)}
    objects = [
        {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "ball"},
        {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "floor"},
    ]
    lights = [{"type": "point", "position": [0, 10, 0], "intensity": 0.9}]
    return scene_doc(cam, objects, lights, materials, shadows=shadows)


def _lit_floor_centre(doc) -> np.ndarray:
    """By hand: the centre pixel of a ``_shadow_scene`` where its ray meets the floor,
    lit by every light (no shadow)."""
    o, d = camera_ray(doc["camera"], 16.5, 16.5)
    p = add(o, mul(d, hit_plane(o, d, (0, -1, 0), (0, 1, 0))))
    return phong(p, (0, 1, 0), d, doc["materials"]["floor"], doc["lights"])


def test_shadow_is_exactly_ambient():
    # The centre pixel of an odd-sized image looks exactly along forward, at look_at.
    doc = _shadow_scene([0, -1, 1.05], shadows=True)
    scene = parse_scene(doc)
    assert primary_hits(scene)[16, 16] == 1  # the floor, not the ball
    # Segment from (0,-1,1.05) to the light passes within 0.95 of the ball's centre.
    img = render_reference(scene)
    np.testing.assert_allclose(img[16, 16], [0.1, 0.1, 0.1], rtol=0, atol=1e-12)
    # Shadows off: the same point is lit, by hand.
    img_off = render_reference(parse_scene(_shadow_scene([0, -1, 1.05], shadows=False)))
    expected = _lit_floor_centre(doc)
    np.testing.assert_allclose(img_off[16, 16], expected, rtol=0, atol=TOL)
    assert expected[0] > 0.5


def test_outside_shadow_is_lit():
    doc = _shadow_scene([0, -1, 3], shadows=True)
    img = render_reference(parse_scene(doc))
    expected = _lit_floor_centre(doc)
    np.testing.assert_allclose(img[16, 16], expected, rtol=0, atol=TOL)


def test_light_beyond_blocker_only_segment_counts():
    # An occluder on the shadow ray but beyond the point light casts no shadow.
    doc = _shadow_scene([0, -1, 1.05], shadows=True)
    doc["lights"][0]["position"] = [0, 0.5, 0.5]
    doc["objects"][0] = {"type": "sphere", "center": [0, 5, 0], "radius": 1, "material": "ball"}
    img = render_reference(parse_scene(doc))
    expected = _lit_floor_centre(doc)
    np.testing.assert_allclose(img[16, 16], expected, rtol=0, atol=TOL)


def test_light_on_a_surface_is_not_hidden_by_it():
    # Light exactly at the top of a sphere lights the plane y = 2 above it:
    # the shadow ray reaches the sphere at t = distance, inside the ShadowEpsilon.
    cam = {"position": [0, 1.5, 5], "look_at": [0, 2, 0], "width": 21, "height": 21}
    materials = {"ceil": mat(0.1, 0.6, 0.3, 5)}
    objects = [
        {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "brass"},
        {"type": "plane", "point": [0, 2, 0], "normal": [0, 1, 0], "material": "ceil"},
    ]
    lights = [{"type": "point", "position": [0, 1, 0]}]
    doc = scene_doc(cam, objects, lights, materials, shadows=True)
    img = render_reference(parse_scene(doc))
    o, d = camera_ray(cam, 10.5, 10.5)
    p = add(o, mul(d, hit_plane(o, d, (0, 2, 0), (0, 1, 0))))
    expected = phong(p, (0, 1, 0), d, materials["ceil"], lights)
    assert expected[0] > 0.5
    np.testing.assert_allclose(img[10, 10], expected, rtol=0, atol=TOL)


# -- (d) reflection -------------------------------------------------------------------


def test_reflection_of_background_and_depth():
    cam = {"position": [0, 1, 5], "look_at": [0, 0, 0], "width": 9, "height": 9}
    doc = scene_doc(
        cam,
        [{"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "m"}],
        [],
        {"m": mat(0.2, 0, 0, 1, kr=0.5)},
        background=[0.4, 0.6, 0.8],
        max_depth=1,
    )
    img = render_reference(parse_scene(doc))
    hits = primary_hits(parse_scene(doc))
    assert (hits == 0).any() and (hits == -1).any()
    floor = np.array([0.2 + 0.5 * 0.4, 0.2 + 0.5 * 0.6, 0.2 + 0.5 * 0.8])
    np.testing.assert_allclose(img[hits == 0], np.broadcast_to(floor, img[hits == 0].shape),
                               rtol=0, atol=1e-12)  # fmt: skip
    np.testing.assert_array_equal(img[hits == -1][0], [0.4, 0.6, 0.8])
    doc["render"]["max_depth"] = 0
    img0 = render_reference(parse_scene(doc))
    np.testing.assert_allclose(img0[hits == 0][0], [0.2, 0.2, 0.2], rtol=0, atol=1e-12)


def test_reflection_off_sphere_outside_does_not_hit_itself():
    cam = {"position": [0, 0, 5], "look_at": [0, 0, 0], "width": 15, "height": 15}
    doc = scene_doc(
        cam,
        [{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "m"}],
        [{"type": "point", "position": [3, 3, 5]}],
        {"m": mat(0.1, 0.5, 0.5, 10, kr=0.5)},
        background=[0.2, 0.4, 0.6],
        max_depth=3,
        shadows=True,
    )
    img = render_reference(parse_scene(doc))
    for x, y in [(7, 7), (5, 8), (9, 6)]:
        o, d = camera_ray(cam, x + 0.5, y + 0.5)
        p = add(o, mul(d, hit_sphere(o, d, (0, 0, 0), 1)))
        expected = phong(p, norm(p), d, doc["materials"]["m"], doc["lights"])
        expected = expected + 0.5 * np.array([0.2, 0.4, 0.6])
        np.testing.assert_allclose(img[y, x], expected, rtol=0, atol=TOL)


def test_mirror_plane_equals_mirrored_camera():
    # A perfect mirror (K = 0, k_r = 1) at y = -1 reflecting a sphere: each
    # mirror pixel equals the direct view of the camera mirrored in y = -1
    # (up mirrored too, which flips the image left-right).
    w, h = 40, 30
    cam = {"position": [0.3, 1, 6], "look_at": [0, -0.5, 0], "width": w, "height": h}
    sphere = {"type": "sphere", "center": [0.2, 0.5, 0], "radius": 1, "material": "brass"}
    mirror = {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "mirror"}
    lights = [{"type": "point", "position": [-3, 4, 4]}, {"type": "directional",
              "direction": [1, -2, -1], "intensity": 0.5}]  # fmt: skip
    materials = {"mirror": mat(0, 0, 0, 1, kr=1.0)}
    doc_a = scene_doc(cam, [sphere, mirror], lights, materials, max_depth=1,
                      background=[0.1, 0.2, 0.3])  # fmt: skip
    cam_b = dict(cam, position=[0.3, -3, 6], look_at=[0, -1.5, 0], up=[0, -1, 0])
    doc_b = scene_doc(cam_b, [sphere], lights, materials, background=[0.1, 0.2, 0.3])
    a, b = render_reference(parse_scene(doc_a)), render_reference(parse_scene(doc_b))
    hits = primary_hits(parse_scene(doc_a))
    on_mirror = hits == 1
    assert on_mirror.sum() > 100
    b_flipped = b[:, ::-1]
    # The mirror shows the sphere on some pixels, background elsewhere.
    shows_sphere = on_mirror & (primary_hits(parse_scene(doc_b))[:, ::-1] == 0)
    assert shows_sphere.sum() > 20
    np.testing.assert_allclose(a[on_mirror], b_flipped[on_mirror], rtol=0, atol=TOL)


# -- (e) camera inside a sphere ----------------------------------------------------------


def test_camera_inside_sphere_sees_inside_and_far_root():
    # Light at the centre, camera at the centre: N = L = R = V everywhere inside.
    cam = {"position": [0, 0, 0], "look_at": [0, 0, -1], "width": 8, "height": 8, "fov_y": 90}
    materials = {"m": mat(0.1, 0.3, 0.2, 7, kr=0.5)}
    doc = scene_doc(
        cam,
        [{"type": "sphere", "center": [0, 0, 0], "radius": 2, "material": "m"}],
        [{"type": "point", "position": [0, 0, 0], "intensity": 1.5}],
        materials,
        shadows=True,
    )
    scene = parse_scene(doc)
    assert (primary_hits(scene) == 0).all()
    c = 0.1 + 1.5 * (0.3 + 0.2)
    np.testing.assert_allclose(render_reference(scene), np.full((8, 8, 3), c), rtol=0, atol=1e-12)
    # Reflections bounce through the centre to the antipode (the far root) and back.
    doc["render"]["max_depth"] = 2
    img = render_reference(parse_scene(doc))
    np.testing.assert_allclose(img, np.full((8, 8, 3), c * 1.75), rtol=0, atol=1e-12)


def test_camera_off_centre_inside_sphere():
    cam = {"position": [0.5, 0.2, 0.3], "look_at": [0, 0, -3], "width": 11, "height": 9}
    materials = {"m": mat(0.1, 0.6, 0.4, 12)}
    lights = [{"type": "point", "position": [-0.5, 0.5, 0]}]
    doc = scene_doc(
        cam,
        [{"type": "sphere", "center": [0, 0, 0], "radius": 3, "material": "m"}],
        lights,
        materials,
        shadows=True,
    )
    img = render_reference(parse_scene(doc))
    for x, y in [(5, 4), (0, 0), (10, 8), (3, 6)]:
        o, d = camera_ray(cam, x + 0.5, y + 0.5)
        t = hit_sphere(o, d, (0, 0, 0), 3)
        p = add(o, mul(d, t))
        expected = phong(p, norm(p), d, materials["m"], lights)
        np.testing.assert_allclose(img[y, x], expected, rtol=0, atol=TOL)


# -- (f) supersampling ---------------------------------------------------------------------


def test_spp4_by_hand_and_equals_upscaled_render():
    doc = json.loads((EXAMPLES / "brass-sphere.json").read_text())
    doc["camera"].update(width=32, height=24)
    doc["render"]["samples_per_pixel"] = 4
    img = render_reference(parse_scene(doc))
    # One edge pixel by hand: the mean of its four sample colours.
    for x, y in [(16, 12), (19, 8), (12, 15)]:
        samples = []
        for sy in (0.25, 0.75):
            for sx in (0.25, 0.75):
                o, d = camera_ray(doc["camera"], x + sx, y + sy)
                t = hit_sphere(o, d, (0, 0, 0), 1)
                if t is None:
                    samples.append(np.zeros(3))
                else:
                    p = add(o, mul(d, t))
                    samples.append(phong(p, norm(p), d, BRASS, doc["lights"]))
        np.testing.assert_allclose(img[y, x], np.mean(samples, axis=0), rtol=0, atol=TOL)
    # k × k samples of a W × H image are the pixel centres of a kW × kH image.
    for k in (2, 3):
        doc["render"]["samples_per_pixel"] = k * k
        img = render_reference(parse_scene(doc))
        big = dict(doc, camera=dict(doc["camera"], width=32 * k, height=24 * k),
                   render=dict(doc["render"], samples_per_pixel=1))  # fmt: skip
        ref = render_reference(parse_scene(big)).reshape(24, k, 32, k, 3).mean(axis=(1, 3))
        np.testing.assert_allclose(img, ref, rtol=0, atol=1e-12)


# -- (g) directional light -------------------------------------------------------------------


def test_directional_light_and_its_shadow():
    cam = {"position": [4, 0, 5], "look_at": [0.5, 0, -3], "width": 21, "height": 21, "fov_y": 30}
    materials = {"wall": mat(0.05, 0.7, 0.2, 3), "ball": mat(0.1, 0.5, 0.5, 30)}
    objects = [
        {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "ball"},
        {"type": "plane", "point": [0, 0, -3], "normal": [0, 0, 1], "material": "wall"},
    ]
    lights = [{"type": "directional", "direction": [0, 0, -2], "color": [1, 0.5, 0.25]}]
    doc = scene_doc(cam, objects, lights, materials, shadows=True)
    scene = parse_scene(doc)
    img = render_reference(scene)
    assert primary_hits(scene)[10, 10] == 1
    # (0.5, 0, -3) lies in the ball's shadow cylinder x² + y² < 1.
    np.testing.assert_allclose(img[10, 10], [0.05] * 3, rtol=0, atol=1e-12)
    # Without shadows it is lit with L = (0, 0, 1), by hand.
    doc["render"]["shadows"] = False
    img = render_reference(parse_scene(doc))
    o, d = camera_ray(cam, 10.5, 10.5)
    p = add(o, mul(d, hit_plane(o, d, (0, 0, -3), (0, 0, 1))))
    np.testing.assert_allclose(img[10, 10], phong(p, (0, 0, 1), d, materials["wall"], lights),
                               rtol=0, atol=TOL)  # fmt: skip
    # And the ball itself, at pixels hitting it.
    hits = primary_hits(scene)
    ys, xs = np.nonzero(hits == 0)
    for y, x in list(zip(ys, xs, strict=True))[:: max(1, len(ys) // 5)]:
        o, d = camera_ray(cam, x + 0.5, y + 0.5)
        p = add(o, mul(d, hit_sphere(o, d, (0, 0, 0), 1)))
        expected = phong(p, norm(p), d, materials["ball"], lights)
        np.testing.assert_allclose(img[y, x], expected, rtol=0, atol=TOL)


# -- (h) triangles and meshes, (i) primary hit indices ---------------------------------------


def test_triangle_two_sided():
    cam = {"position": [0, 0, 5], "look_at": [0, 0, 0], "width": 11, "height": 11}
    materials = {"t": mat(0.1, 0.5, 0.3, 4)}
    # Winding gives the geometric normal (0, 0, -1), away from the camera.
    tri = {"type": "triangle", "vertices": [[-2, -2, 0], [0, 2, 0], [2, -2, 0]], "material": "t"}
    lights = [{"type": "point", "position": [1, 1, 4]}]
    doc = scene_doc(cam, [tri], lights, materials)
    img = render_reference(parse_scene(doc))
    hits = primary_hits(parse_scene(doc))
    assert hits[5, 5] == 0 and hits[0, 0] == -1 and hits[10, 5] == 0
    for x, y in [(5, 5), (4, 7), (6, 6)]:
        assert hits[y, x] == 0
        o, d = camera_ray(cam, x + 0.5, y + 0.5)
        p = add(o, mul(d, hit_plane(o, d, (0, 0, 0), (0, 0, -1))))
        np.testing.assert_allclose(img[y, x], phong(p, (0, 0, -1), d, materials["t"], lights),
                                   rtol=0, atol=TOL)  # fmt: skip
    # Light behind the triangle: the facing side is unlit, only ambient.
    doc["lights"][0]["position"] = [0, 0, -4]
    img = render_reference(parse_scene(doc))
    np.testing.assert_allclose(img[5, 5], [0.1] * 3, rtol=0, atol=1e-12)


def test_mesh_flattening_and_primary_hit_indices():
    cam = {"position": [0, 0, 10], "look_at": [0, 0, 0], "width": 40, "height": 20, "fov_y": 30}
    materials = {"q": mat(0.3, 0, 0, 1), "s": mat(0.6, 0, 0, 1), "t": mat(0.9, 0, 0, 1)}
    objects = [
        {"type": "sphere", "center": [-2, 0, 0], "radius": 0.6, "material": "s"},  # 0
        {
            "type": "mesh",  # a unit quad around (0, 0, 0): two faces (1, 2), one degenerate
            "vertices": [[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]],
            "faces": [[0, 1, 2], [0, 0, 1], [0, 2, 3]],
            "material": "q",
        },
        {
            "type": "triangle",
            "vertices": [[1.5, -0.5, 0], [2.5, -0.5, 0], [2, 0.5, 0]],
            "material": "t",
        },  # 3  # fmt: skip
    ]
    scene = parse_scene(scene_doc(cam, objects, [], materials))
    hits = primary_hits(scene)
    assert hits.dtype == np.int32 and hits.shape == (20, 40)
    assert set(np.unique(hits)) == {-1, 0, 1, 2, 3}

    def pixel_of(px, py):  # image position of a world point on z = 0, by hand
        h = math.tan(math.radians(15))
        return (int((px / (2 * 10 * h * 2) + 0.5) * 40), int((0.5 - py / (2 * 10 * h)) * 20))

    assert hits[pixel_of(-2, 0)[::-1]] == 0
    assert hits[pixel_of(0.3, -0.2)[::-1]] == 1  # below the diagonal: face [0, 1, 2]
    assert hits[pixel_of(-0.3, 0.2)[::-1]] == 2  # above it: face [0, 2, 3]
    assert hits[pixel_of(2, 0)[::-1]] == 3
    assert hits[0, 0] == -1
    img = render_reference(scene)
    ka = np.array([0.6, 0.3, 0.3, 0.9])
    for index in range(4):
        np.testing.assert_allclose(img[hits == index], ka[index], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(img[hits == -1], 0.0)


# -- (j) degenerate lighting: light on the surface, shininess 0 ---------------------------------


def test_light_at_hit_point_and_shininess_zero_no_nan():
    cam = {"position": [0, 0, 5], "look_at": [0, 0, 0], "width": 9, "height": 9}
    materials = {"p": mat(0.1, 0.5, 0.5, 0)}
    objects = [{"type": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "material": "p"}]
    # The centre ray hits exactly (0, 0, 0), where the light is; elsewhere the
    # light lies in the plane (N·L = 0): ambient everywhere.
    lights = [{"type": "point", "position": [0, 0, 0]}]
    for shadows in (False, True):
        doc = scene_doc(cam, objects, lights, materials, shadows=shadows)
        img = render_reference(parse_scene(doc))
        assert np.isfinite(img).all()
        np.testing.assert_allclose(img, np.full((9, 9, 3), 0.1), rtol=0, atol=1e-12)


def test_shininess_zero_full_specular_even_when_r_dot_v_negative():
    # max(0, R·V)^0 == 1: a lit point gets the full K_s even where R·V < 0.
    cam = {"position": [3, 0, 1], "look_at": [0, 0, 0], "width": 9, "height": 9}
    materials = {"p": mat(0.1, 0.5, 0.25, 0)}
    objects = [{"type": "plane", "point": [0, 0, 0], "normal": [0, 0, 1], "material": "p"}]
    lights = [{"type": "point", "position": [5, 0, 0.5]}]
    scene = parse_scene(scene_doc(cam, objects, lights, materials))
    img = render_reference(scene)
    hits = primary_hits(scene)
    negative = 0
    for x, y in [(4, 4), (1, 8), (8, 6), (2, 5)]:
        assert hits[y, x] == 0
        o, d = camera_ray(cam, x + 0.5, y + 0.5)
        p = add(o, mul(d, hit_plane(o, d, (0, 0, 0), (0, 0, 1))))
        ldir = norm(sub((5, 0, 0.5), p))
        ndl = ldir[2]
        r = sub(mul((0, 0, 1), 2 * ndl), ldir)
        negative += dot(r, mul(d, -1)) < 0
        np.testing.assert_allclose(img[y, x], 0.1 + 0.5 * ndl + 0.25, rtol=0, atol=TOL)
    assert negative >= 3
    # A light behind the plane (N·L < 0 on the side the camera sees) adds nothing, not K_s.
    lights = [{"type": "point", "position": [5, 0, -0.5]}]
    img = render_reference(parse_scene(scene_doc(cam, objects, lights, materials)))
    np.testing.assert_allclose(img[hits == 0], 0.1, rtol=0, atol=1e-12)


def test_precision_is_ignored_and_output_float64():
    doc = json.loads((EXAMPLES / "brass-sphere.json").read_text())
    doc["camera"].update(width=16, height=12)
    a = render_reference(parse_scene(doc))
    doc["render"]["precision"] = "fp64"
    b = render_reference(parse_scene(doc))
    assert a.dtype == np.float64
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("chunk", [7, 64])
def test_chunking_does_not_change_the_image(monkeypatch, chunk):
    import kernels.reference as ref

    doc = json.loads((EXAMPLES / "spheres-floor.json").read_text())
    doc["camera"].update(width=24, height=14)
    scene = parse_scene(doc)
    whole = render_reference(scene)
    hits = primary_hits(scene)
    monkeypatch.setattr(ref, "CHUNK_RAYS", chunk)
    np.testing.assert_array_equal(render_reference(scene), whole)
    np.testing.assert_array_equal(primary_hits(scene), hits)
