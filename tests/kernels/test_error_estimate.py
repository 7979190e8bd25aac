"""The error estimate (kernels/error_estimate.py) on the real PoCL kernel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks.hard_cases import case_scene
from benchmarks.scenes import brass_sphere
from kernels.error_estimate import (
    BAD_LEVEL,
    EstimateSettings,
    at_precision,
    display_values,
    edge_blocks,
    error_stats,
    estimate_error,
    grid_sample,
    sample_pixels,
    upper_bound,
)
from kernels.program import Features
from kernels.render import Renderer

# The pixel-list kernel and the full render are the same integrator built in two
# kernels; the compiler may contract them differently: a few float ulps apart.
PIXEL_TOL = 1e-6


@pytest.mark.parametrize("precision", ["fp32", "fp64"])
def test_render_pixels_matches_render(renderer, precision):
    scene = case_scene("translated 1e4", 67, 45, precision)
    image = renderer.render(scene).image.reshape(-1, 3)
    pixels = np.random.default_rng(7).choice(len(image), 101, replace=False)
    colours = renderer.render_pixels(scene, pixels)
    assert colours.shape == (101, 3)
    np.testing.assert_allclose(colours, image[pixels], rtol=0, atol=PIXEL_TOL)


def test_render_pixels_refuses_pixels_outside_the_image(renderer):
    scene = brass_sphere(16, 8)
    with pytest.raises(ValueError, match="width \\* height"):
        renderer.render_pixels(scene, np.array([16 * 8]))
    assert renderer.render_pixels(scene, np.array([], np.int32)).shape == (0, 3)


def test_pixel_list_is_compiled_only_when_asked():
    assert not any("PIXEL_LIST" in o for o in Features().build_options())
    assert "-DPIXEL_LIST=1" in Features(pixel_list=True).build_options()


def test_grid_takes_one_pixel_per_block_deterministically():
    width, height, block = 37, 21, 8
    a = grid_sample(width, height, block, seed=0)
    assert np.array_equal(a, grid_sample(width, height, block, seed=0))
    assert not np.array_equal(a, grid_sample(width, height, block, seed=1))
    x, y = a % width, a // width
    blocks = set(zip((x // block).tolist(), (y // block).tolist(), strict=True))
    assert len(a) == len(blocks) == math.ceil(width / block) * math.ceil(height / block)
    assert (x < width).all() and (y < height).all()


def test_edge_blocks_are_where_grid_neighbours_differ():
    image = np.zeros((24, 32, 3), np.float32)
    image[:, 16:] = 1.0  # a step between block columns 1 and 2
    image[16:, :8] = np.nan  # a bad block
    s = EstimateSettings(block=8)
    by, bx = edge_blocks(image, grid_sample(32, 24, s.block, s.seed), s.block,
                         s.block_threshold)  # fmt: skip
    marked = set(zip(by.tolist(), bx.tolist(), strict=True))
    assert marked == {(r, c) for r in range(3) for c in (1, 2)} | {(2, 0)}


def test_the_edge_sample_lies_in_the_edge_blocks(renderer):
    image = renderer.render(brass_sphere(320, 180)).image
    s = EstimateSettings(edge_cap=500)
    rest, edges, population = sample_pixels(image, s)
    grid = grid_sample(320, 180, s.block, s.seed)
    by, bx = edge_blocks(image, grid, s.block, s.block_threshold)
    blocks = set(zip(by.tolist(), bx.tolist(), strict=True))
    assert len(edges) == 500 == len(np.unique(edges)) and population <= 64 * len(blocks)
    assert {(int(p) // 320 // 8, int(p) % 320 // 8) for p in edges} <= blocks
    assert not {(int(p) // 320 // 8, int(p) % 320 // 8) for p in rest} & blocks
    assert len(rest) + len(blocks) == len(grid)


def test_a_sampled_pixel_with_any_channel_not_finite_is_bad():
    image = np.zeros((4, 8, 3), np.float32)
    image[0, 1, 0], image[0, 2, 1], image[0, 3, 2] = np.nan, np.inf, -np.inf
    image[0, 4, 0] = 3e38  # finite, though its display value is 1
    pixels = np.arange(8)  # the first row, all in the rest stratum
    values = np.zeros((8, 3))  # the fp64 kernel's: every pixel black
    values[4, 0] = 1.0
    stats = error_stats(image, pixels, values, rest=8, edge_pixels=0, edge_population=0)
    # -inf shows as 0 (as the fp64 value), NaN as 0: bad for not being finite
    assert stats["strata"]["rest"]["bad"] == 3 and stats["max_diff"] == 1.0


def test_upper_bound_is_clopper_pearson():
    # 0 of n: the bound solves (1 - p)^n = 1 - confidence
    assert upper_bound(0, 1000, 0.975) == pytest.approx(1 - 0.025 ** (1 / 1000), rel=1e-9)
    assert upper_bound(5, 5, 0.975) == 1.0 and upper_bound(0, 0, 0.975) == 1.0
    assert upper_bound(10, 1000, 0.975) > 0.01


def test_the_estimate_is_deterministic(renderer):
    scene = case_scene("telephoto 1e4", 96, 64)
    image = renderer.render(scene).image
    first = estimate_error(renderer, scene, image)
    again = estimate_error(renderer, scene, image)
    fresh = estimate_error(Renderer(), scene, renderer.render(scene).image)
    for other in (again, fresh):
        assert {k: v for k, v in other.items() if k != "seconds"} == {
            k: v for k, v in first.items() if k != "seconds"
        }
    assert first["seconds"] > 0


def test_the_estimate_counts_what_a_full_fp64_render_says(renderer):
    """On the sampled pixels, the estimate's counts are those of a full fp64 render."""
    scene = case_scene("telephoto 1e4", 96, 64)
    image = renderer.render(scene).image
    settings = EstimateSettings(edge_cap=100)
    stats = estimate_error(renderer, scene, image, settings)
    rest, edges, population = sample_pixels(image, settings)
    full = renderer.render(at_precision(scene, "fp64")).image.reshape(-1, 3)
    pixels = np.concatenate([rest, edges])
    expect = error_stats(image, pixels, full[pixels], len(rest), len(edges), population)
    # a pixel within PIXEL_TOL of the 2/255 line could count either way: none is here
    err = np.abs(display_values(image.reshape(-1, 3)[pixels]) - display_values(full[pixels]))
    assert not (np.abs(err.max(axis=1) - BAD_LEVEL) < PIXEL_TOL).any()
    for key in ("sample", "bad_share", "bad_share_upper95", "strata"):
        assert stats[key] == expect[key], key
    assert stats["strata"]["edge"]["sample"] == len(edges) == min(100, population)
    assert stats["sample"] == len(rest) + len(edges)
    assert stats["max_diff"] == pytest.approx(expect["max_diff"], abs=PIXEL_TOL)


def test_a_census_of_the_edges_is_exact_and_the_bound_covers_the_share(renderer):
    scene = case_scene("telephoto 1e4", 96, 64)
    image = renderer.render(scene).image
    stats = estimate_error(renderer, scene, image, EstimateSettings(edge_cap=1 << 20))
    edge = stats["strata"]["edge"]
    assert edge["sample"] == edge["pixels"] and edge["upper"] == edge["share"]
    full = renderer.render(at_precision(scene, "fp64")).image
    err = np.abs(display_values(image) - display_values(full)).max(axis=2)
    true = float((err > BAD_LEVEL).mean())
    assert stats["bad_share"] <= stats["bad_share_upper95"]
    assert true <= stats["bad_share_upper95"]
    assert stats["bad_share"] > 0  # this case has silhouette pixels that fp32 flips


def test_the_seed_scene_has_no_bad_pixel(renderer):
    scene = brass_sphere(160, 90)
    stats = estimate_error(renderer, scene, renderer.render(scene).image)
    assert stats["bad_share"] == 0 and stats["max_diff"] < 1e-4
    assert stats["reference"] is False and 0 < stats["bad_share_upper95"] < 0.02
