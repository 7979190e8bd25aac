"""The hard cases (benchmarks/hard_cases.py) against the float64 reference.

Small images (64 x 48) so that the suite runs in CI.  Bounds, per variant:

* robust fp32 (the product's kernel): no NaN or Inf; at most
  ``BEYOND_BOUND`` = 0.1 % of the counted pixels beyond 2/255 (a pixel is
  not counted when its 3 x 3 neighbourhood holds more than one reference path
  signature: silhouettes, shadow edges, terminators, and those seen in
  mirrors; see the module docstring of benchmarks/hard_cases.py); hit/miss
  wrong on at most the case's ``hit_miss_bound`` (0.1 % unless stated) of
  all pixels.  The plain one-pixel kernel is held to the same, and so is the
  robust build with -cl-fast-relaxed-math (hit/miss not measured there), so
  that switching fast-math on stays guarded.
* robust fp64: no NaN; no counted pixel beyond 2/255 and a max error on the
  counted pixels of ``FP64_MAX``; hit/miss wrong on no pixel.
* naive fp32: not held to any bound, but it must fail where the literature
  says it fails (``HardCase.naive_fails``: at 10^4 radii at least 10 % of
  the pixels hit/miss wrong, acne at 10^4 and 10^5, ...), so that the suite
  is shown to detect the failures it guards against.
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.hard_cases import BEYOND_BOUND, CASES, case_scene
from benchmarks.hard_cases_judge import Judge, measure, render_variant

WIDTH, HEIGHT = 64, 48
FP64_MAX = 1e-6

_judges: dict[str, Judge] = {}


def judge(name: str) -> Judge:
    if name not in _judges:
        _judges[name] = Judge.of(case_scene(name, WIDTH, HEIGHT, judge=True))
    return _judges[name]


def run(renderer, accuracy_report, name: str, variant: str):
    scene, result, hits = render_variant(renderer, name, variant, WIDTH, HEIGHT)
    m = measure(result.image, hits, judge(name))
    accuracy_report(f"hard: {name}", variant, m.max_err, m.beyond, m.hit_miss, m.nans)
    return scene, result, m


@pytest.mark.parametrize("variant", ["robust fp32", "plain fp32", "fast-math fp32"])
@pytest.mark.parametrize("name", list(CASES))
def test_robust_fp32_within_bounds(renderer, accuracy_report, name, variant):
    case = CASES[name]
    _, _, m = run(renderer, accuracy_report, name, variant)
    assert m.nans == 0
    assert m.beyond <= BEYOND_BOUND, f"{m.beyond:.3%} of counted pixels beyond 2/255"
    if variant != "fast-math fp32":  # primary_hits has no fast-math build
        assert m.hit_miss <= case.hit_miss_bound, f"hit/miss wrong on {m.hit_miss:.3%}"


@pytest.mark.parametrize("name", list(CASES))
def test_fp64_is_tight(renderer, accuracy_report, name):
    _, _, m = run(renderer, accuracy_report, name, "robust fp64")
    assert m.nans == 0
    assert m.beyond == 0
    assert m.max_err <= FP64_MAX, f"max error {m.max_err:.3g}"
    assert m.hit_miss == 0


@pytest.mark.parametrize("name", [n for n, c in CASES.items() if c.naive_fails])
def test_naive_fails_where_the_literature_says(renderer, accuracy_report, name):
    _, result, m = run(renderer, accuracy_report, name, "naive fp32")
    assert "naive" in result.stats["kernel"]
    for metric, at_least in CASES[name].naive_fails.items():
        got = getattr(m, metric)
        assert got >= at_least, f"naive {metric} {got:.3%} < {at_least:.0%}: not detected"


def test_coincident_surfaces_are_deterministic(renderer):
    scene = case_scene("coincident surfaces", WIDTH, HEIGHT)
    a, b = renderer.render(scene).image, renderer.render(scene).image
    assert np.array_equal(a, b)
    # The lower index wins every tie: the twins' materials never show
    ids = renderer.primary_hits(scene)
    assert not np.isin(ids, [1, 3]).any()


def test_light_exactly_at_a_hit_point(renderer):
    # The centre pixel's ray is the optical axis and ends on the light: |light - P| = 0
    scene = case_scene("light on surface", WIDTH, HEIGHT)
    cam = scene.camera
    assert cam.width % 2 == 1 and cam.height % 2 == 1
    image = renderer.render(scene).image
    cy, cx = cam.height // 2, cam.width // 2
    assert np.isfinite(image).all()
    np.testing.assert_allclose(image[cy, cx], judge("light on surface").image[cy, cx], atol=1e-5)


def test_stats_name_the_variant(renderer):
    for variant, words, absent in [
        ("robust fp32", ["fp32"], ["naive", "generic", "plain", "fp64"]),
        ("naive fp32", ["fp32", "naive"], ["fp64"]),
        ("robust fp64", ["fp64"], ["naive", "fp32"]),
        ("plain fp32", ["fp32", "plain"], ["naive"]),
    ]:
        _, result, _ = render_variant(renderer, "far sphere 1e3", variant, 16, 12)
        kernel = result.stats["kernel"]
        assert all(w in kernel for w in words) and not any(w in kernel for w in absent), kernel
