"""The OpenCL kernel on PoCL against hand-computed values and the float64 reference.

Tolerances (stated once, used below):

* fp32 kernel vs float64 reference: NaN-free; at most ``FP32_BEYOND`` of the
  pixels differ by more than 2/255 in any channel (hit/miss flips on
  silhouettes and shadow edges, where one float32 ulp decides a ray), and the
  99th percentile of the per-pixel error is below 1/255.
* fp64 kernel vs reference: every pixel within ``FP64_MAX`` (the image is
  stored as float32, so 1e-6 is a few float32 ulps of values near 1).
* Hand-computed seed values: within 1/255, as the issue asks.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import re

import numpy as np
import pyopencl as cl
import pytest

from kernels import abi
from kernels.image import encode_image, read_image
from kernels.program import Features, build_program
from kernels.reference import primary_hits as reference_hits
from kernels.reference import render_reference
from kernels.render import scene_features
from kernels.scene import parse_scene
from tests.conftest import EXAMPLES, SHARED_SCENES

FP32_BEYOND = 0.005
FP64_MAX = 1e-6
LSB = 1 / 255


def load(name: str) -> dict:
    path = SHARED_SCENES / name if (SHARED_SCENES / name).exists() else EXAMPLES / name
    return json.loads(path.read_text())


def resized(doc: dict, width: int, height: int, **render) -> dict:
    doc = copy.deepcopy(doc)
    doc["camera"]["width"], doc["camera"]["height"] = width, height
    doc.setdefault("render", {}).update(render)
    return doc


def compare(renderer, doc: dict, case: str, accuracy_report, **kwargs):
    """Render ``doc`` with the kernel and the reference; return (kernel, ref, err)."""
    scene = parse_scene(doc)
    result = renderer.render(scene, **kwargs)
    ref = render_reference(scene)
    image = result.image
    assert image.shape == ref.shape and image.dtype == np.float32
    err = np.abs(image.astype(np.float64) - ref).max(axis=2)
    beyond = float((err > 2 * LSB).mean())
    nans = int((~np.isfinite(image)).sum())  # NaN or Inf
    variant = scene.render.precision + ("" if kwargs.get("robust", True) else " naive")
    if "features" in kwargs:
        variant += " generic"
    ours = renderer.primary_hits(scene, robust=kwargs.get("robust", True))
    hit_miss = float(((ours >= 0) != (reference_hits(scene) >= 0)).mean())
    accuracy_report(case, variant, float(np.nanmax(err)), beyond, hit_miss, nans)
    return scene, image, ref, err, beyond, nans


def assert_close(scene, err, beyond, nans):
    assert nans == 0
    if scene.render.precision == "fp64":
        assert err.max() <= FP64_MAX, f"max error {err.max():.3g} > {FP64_MAX}"
    else:
        assert beyond <= FP32_BEYOND, f"{beyond:.3%} of pixels beyond 2/255"
        assert np.percentile(err, 99) < LSB


# ---------------------------------------------------------------------------
# The seed's brass sphere, evaluated by hand

BRASS = {
    "ambient": (0.329412, 0.223529, 0.027451),
    "diffuse": (0.780392, 0.568627, 0.113725),
    "specular": (0.992157, 0.941176, 0.807843),
    "shininess": 27.8974,
}
W, H = 640, 480
EYE = (0.0, 0.0, 5.0)
LIGHT = (-5.0, 5.0, 5.0)


def seed_ray(x: int, y: int):
    """The camera ray through pixel (x, y)'s centre for the seed camera, by hand.

    The camera looks down -z with up +y, so right = +x and true_up = +y.
    """
    h = math.tan(math.radians(45) / 2)
    u = (2 * (x + 0.5) / W - 1) * h * (W / H)
    v = (1 - 2 * (y + 0.5) / H) * h
    n = math.sqrt(u * u + v * v + 1)
    return (u / n, v / n, -1 / n)


def seed_pixel(x: int, y: int):
    """The seed's equations for the unit brass sphere: (colour, N·L) or None for a miss."""
    d = seed_ray(x, y)
    od = sum(o * di for o, di in zip(EYE, d, strict=True))
    disc = od * od - (sum(o * o for o in EYE) - 1)
    if disc < 0:
        return None
    t = -od - math.sqrt(disc)
    p = [o + t * di for o, di in zip(EYE, d, strict=True)]
    n = p  # unit sphere at the origin: the normal is the point
    to_l = [li - pi for li, pi in zip(LIGHT, p, strict=True)]
    ln = math.sqrt(sum(c * c for c in to_l))
    lv = [c / ln for c in to_l]
    ndl = sum(a * b for a, b in zip(n, lv, strict=True))
    v = [-c for c in d]
    r = [2 * ndl * ni - li for ni, li in zip(n, lv, strict=True)]
    rv = max(0.0, sum(a * b for a, b in zip(r, v, strict=True)))
    colour = []
    for ch in range(3):
        c = BRASS["ambient"][ch] * 1.0  # I_a = 1
        if ndl > 0:
            c += BRASS["diffuse"][ch] * ndl + BRASS["specular"][ch] * rv ** BRASS["shininess"]
        colour.append(c)
    return colour, ndl, disc


def seed_points():
    """The highlight, the terminator and the rim, found with the hand formula."""
    row = H // 2
    hits = [(x, seed_pixel(x, row)) for x in range(W)]
    hits = [(x, p) for x, p in hits if p is not None]
    # Terminator: the smallest positive N·L on the middle row, and its unlit neighbour
    lit = [(p[1], x) for x, p in hits if p[1] > 0]
    _, term_x = min(lit)
    # Rim: the leftmost pixel of the middle row whose ray is not near tangent
    rim_x = min(x for x, p in hits if p[2] > 1e-3)
    # Highlight: the brightest pixel in a window around the predicted bisector point
    best = max(
        ((seed_pixel(x, y)[0][0], x, y) for x in range(262, 286) for y in range(182, 206)),
    )
    return {
        "highlight": (best[1], best[2]),
        "terminator": (term_x, row),
        "unlit": (term_x + 1, row),
        "rim": (rim_x, row),
    }


def test_seed_brass_sphere_matches_hand_computation(renderer):
    doc = load("brass-sphere.json")
    assert doc["ambient_light"] == [1, 1, 1] and len(doc["lights"]) == 1
    scene = parse_scene(doc)
    image = renderer.render(scene).image
    png, _ = read_image(encode_image(image, "png"), "png")
    points = seed_points()
    assert seed_pixel(*points["highlight"])[0][0] > 1.0  # the highlight saturates red
    assert seed_pixel(*points["unlit"])[1] <= 0  # past the terminator: ambient only
    for name, (x, y) in points.items():
        expected = np.array(seed_pixel(x, y)[0])
        got = image[y, x].astype(np.float64)
        assert np.abs(got - expected).max() <= LSB, (name, x, y, got, expected)
        want8 = np.round(255 * np.clip(expected, 0, 1))
        assert np.abs(png[y, x] * 255 - want8).max() <= 1, (name, png[y, x] * 255, want8)
    # A miss is the background
    assert np.all(image[0, 0] == 0)


# ---------------------------------------------------------------------------
# The shared scenes, smaller for speed (full size in the slow test)


@pytest.mark.parametrize("name", ["brass-sphere.json", "spheres-floor.json"])
@pytest.mark.parametrize("precision", ["fp32", "fp64"])
def test_shared_scenes_match_reference(renderer, accuracy_report, name, precision):
    doc = load(name)
    cam = doc["camera"]
    doc = resized(doc, cam["width"] // 4, cam["height"] // 4, precision=precision)
    scene, _, _, err, beyond, nans = compare(renderer, doc, f"{name} 1/4", accuracy_report)
    assert_close(scene, err, beyond, nans)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["brass-sphere.json", "spheres-floor.json"])
def test_shared_scenes_full_size(renderer, accuracy_report, name):
    scene, _, _, err, beyond, nans = compare(renderer, load(name), name, accuracy_report)
    assert_close(scene, err, beyond, nans)


# ---------------------------------------------------------------------------
# Scenes of our own covering every feature


def base(width=96, height=72, **render) -> dict:
    return {
        "version": 1,
        "camera": {"position": [0, 1.2, 5], "look_at": [0, 0.2, 0], "fov_y": 50,
                   "width": width, "height": height},
        "background": [0.1, 0.12, 0.2],
        "ambient_light": [0.3, 0.3, 0.3],
        "lights": [{"type": "point", "position": [-4, 5, 4], "intensity": 0.9}],
        "materials": {
            "floor": {"ambient": [0.1, 0.1, 0.1], "diffuse": [0.5, 0.5, 0.5],
                      "specular": [0.2, 0.2, 0.2], "shininess": 10, "reflectivity": 0.3},
            "mirror": {"ambient": [0, 0, 0], "diffuse": [0.05, 0.05, 0.05],
                       "specular": [0.9, 0.9, 0.9], "shininess": 120, "reflectivity": 0.9},
        },
        "objects": [],
        "render": {"samples_per_pixel": 1, "max_depth": 0, "shadows": False, **render},
    }  # fmt: skip


def sphere(c, r, m="brass"):
    return {"type": "sphere", "center": c, "radius": r, "material": m}


FLOOR = {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "floor"}
TETRA = {
    "type": "mesh",
    "vertices": [[1.2, -1, 0.5], [2.4, -1, 0.5], [1.8, -1, -0.6], [1.8, 0.4, 0.1]],
    "faces": [[0, 1, 2], [0, 1, 3], [1, 2, 3], [2, 0, 3]],
    "material": "emerald",
}
TRIANGLE = {"type": "triangle", "vertices": [[-2.5, -1, -1], [-0.8, -1, -1.5], [-1.6, 1.2, -1.2]],
            "material": "ruby"}  # fmt: skip
SUN = {"type": "directional", "direction": [1, -2, -1], "color": [0.9, 0.9, 1.0], "intensity": 0.6}


def feature_scenes():
    s = {}
    d = base()
    d["objects"] = [sphere([0, 0, 0], 1)]
    s["sphere point-light"] = d
    d = base(shadows=True)
    d["lights"] = [SUN]
    d["objects"] = [sphere([0, 0, 0], 1, "chrome"), FLOOR]
    s["plane directional shadows"] = d
    d = base(shadows=True)
    d["objects"] = [TRIANGLE, TETRA, FLOOR]
    s["triangle mesh shadows"] = d
    d = base(max_depth=4, shadows=True)
    d["lights"].append(SUN)
    d["objects"] = [sphere([-1.1, 0, 0], 1, "mirror"), sphere([1.1, 0, 0], 1, "mirror"), FLOOR]
    s["mirrors depth 4"] = d
    d = base(samples_per_pixel=4, shadows=True)
    d["objects"] = [sphere([0, 0, 0], 1), FLOOR]
    s["spp 4"] = d
    d = base(48, 36, samples_per_pixel=16, shadows=True, max_depth=3)
    d["lights"].append(SUN)
    d["objects"] = [sphere([0, 0, 0], 1, "mirror"), TRIANGLE, TETRA, FLOOR]
    s["spp 16 everything"] = d
    d = base()
    d["camera"]["position"] = [0, 0, 0.3]
    d["lights"] = [{"type": "point", "position": [0, 0.5, 0]}]
    d["objects"] = [sphere([0, 0, 0], 2, "pearl")]
    s["camera inside sphere"] = d
    return s


@pytest.mark.parametrize("precision", ["fp32", "fp64"])
@pytest.mark.parametrize("case", list(feature_scenes()))
def test_features_match_reference(renderer, accuracy_report, case, precision):
    doc = feature_scenes()[case]
    doc["render"]["precision"] = precision
    scene, _, _, err, beyond, nans = compare(renderer, doc, case, accuracy_report)
    assert_close(scene, err, beyond, nans)


@pytest.mark.parametrize("case", ["mirrors depth 4", "spp 16 everything"])
def test_generic_kernel_matches_specialised(renderer, accuracy_report, case):
    doc = feature_scenes()[case]
    scene = parse_scene(doc)
    special = renderer.render(scene)
    generic = renderer.render(scene, features=Features())
    assert "generic" in generic.stats["kernel"] and "generic" not in special.stats["kernel"]
    # Identical arithmetic, only constants folded: the images agree to float32 rounding
    np.testing.assert_allclose(generic.image, special.image, atol=1e-6)


def test_stats_and_variant(renderer):
    doc = feature_scenes()["spp 4"]
    result = renderer.render(parse_scene(doc))
    st = result.stats
    assert st["rays"] == 96 * 72 * 4
    assert st["kernel"] == "spheres=1 planes=1 triangles=0 lights=1 shadows=1 depth=0 spp=4 fp32"
    assert st["render_seconds"] > 0 and st["mrays_per_s"] > 0
    assert "pthread" in st["device"]
    # The second render of the same kind of scene reuses the built program
    again = renderer.render(parse_scene(doc)).stats
    assert again["program_built"] is False


def test_progress_and_cancel(renderer):
    from kernels.render import RenderCancelled

    scene = parse_scene(feature_scenes()["sphere point-light"])
    seen = []
    renderer.render(scene, progress=seen.append, tile_rows=8)
    assert seen == sorted(seen) and seen[-1] == 1.0 and len(seen) == math.ceil(72 / 8)
    with pytest.raises(RenderCancelled):
        renderer.render(scene, tile_rows=8, cancelled=lambda: True)


def test_empty_scene_is_background(renderer):
    doc = base(16, 12)
    doc["lights"] = []
    image = renderer.render(parse_scene(doc)).image
    np.testing.assert_array_equal(image, np.broadcast_to(np.float32([0.1, 0.12, 0.2]), image.shape))


@pytest.mark.parametrize("case", ["triangle mesh shadows", "spp 16 everything"])
def test_primary_hits_match_reference(renderer, case):
    from kernels.reference import primary_hits

    scene = parse_scene(feature_scenes()[case])
    ours = renderer.primary_hits(scene)
    theirs = primary_hits(scene)
    # Hit/miss and the primitive hit agree on all but silhouette-grazing pixels
    assert (ours != theirs).mean() <= 0.001
    assert set(np.unique(ours)) == set(np.unique(theirs))


# One integrator: the plain build is its LANES = 1 brute-force form.
# Tolerance: the same arithmetic per ray, but scalar and vector builtins
# (exp2, log2, sqrt) may round differently by an ulp, so the images agree
# within PLAIN_ATOL, far under 1/255; the primitive hit through each pixel
# centre is the same.
PLAIN_ATOL = 2e-5


@pytest.mark.parametrize("precision", ["fp32", "fp64"])
@pytest.mark.parametrize("case", ["spp 16 everything", "camera inside sphere"])
def test_plain_build_matches_packet(renderer, case, precision):
    doc = feature_scenes()[case]
    doc["render"]["precision"] = precision
    scene = parse_scene(doc)
    plain = dataclasses.replace(scene_features(scene), packet=False)
    assert plain.lanes == 1 and plain.block == (1, 1)
    a = renderer.render(scene)
    b = renderer.render(scene, features=plain)
    assert b.stats["kernel"].endswith(" plain")
    np.testing.assert_allclose(b.image, a.image, rtol=0, atol=PLAIN_ATOL)
    np.testing.assert_array_equal(
        renderer.primary_hits(scene, features=plain), renderer.primary_hits(scene)
    )


def test_kernel_parameters_come_from_the_abi_table(renderer):
    feats = Features(spheres=True, planes=False, triangles=False)
    # -cl-kernel-arg-info makes the names of the built kernel's parameters queryable
    program, _ = build_program(renderer.context, feats, extra_options=("-cl-kernel-arg-info",))
    for name, table in (("render", abi.RENDER), ("primary_hits", abi.PRIMARY_HITS)):
        kernel = cl.Kernel(program, name)
        names = [kernel.get_arg_info(i, cl.kernel_arg_info.NAME) for i in range(kernel.num_args)]
        assert names == [p.name for p in table]


def test_build_options_are_numbers_only():
    for feats in (Features(), Features(fp64=True, robust=False), Features(packet=False)):
        quiet, *options = feats.build_options()
        assert quiet == "-w"  # no compiler warnings on stderr (kernels.program)
        for option in options:
            assert re.fullmatch(r"-D[A-Z0-9_]+=[0-9.e+-]+", option), option
