"""The renderer's tile loop: automatic tiles sized by measured time, same image."""

from __future__ import annotations

import time

import numpy as np
import pytest

from kernels.render import TILE_SECONDS, RenderCancelled
from kernels.scene import parse_scene
from tests.jobs.helpers import heavy_scene


@pytest.fixture(scope="module")
def scene():
    return parse_scene(heavy_scene(160, 120, 16))


def test_every_tiling_gives_the_same_image_bit_for_bit(renderer, scene):
    whole = renderer.render(scene, tile_rows=scene.camera.height).image
    for rows in (None, 1, 3, 8, 17):
        np.testing.assert_array_equal(renderer.render(scene, tile_rows=rows).image, whole)


def test_automatic_tiles_take_about_the_target_time(renderer):
    # About a second of work here: several tiles, the typical one near the target.
    scene = parse_scene(heavy_scene(320, 240, 64))
    renderer.render(scene, tile_rows=240)  # build
    seen: list[tuple[float, float]] = []
    t0 = time.perf_counter()
    renderer.render(scene, progress=lambda f: seen.append((time.perf_counter(), f)))
    took = np.diff([t0] + [t for t, _ in seen])
    assert seen[-1][1] == 1.0 and len(seen) >= 3, seen
    # The machine is shared: a loose bound on the typical tile, not on every one.
    assert np.median(took) < 4 * TILE_SECONDS, took


def test_a_cancel_between_automatic_tiles_stops_the_render(renderer, scene):
    asked = []

    def cancelled():
        asked.append(1)
        return True

    with pytest.raises(RenderCancelled, match="cancelled after"):
        renderer.render(scene, cancelled=cancelled)
    assert len(asked) == 1


def test_on_rows_sees_each_band_as_it_finishes_and_the_final_rows(renderer):
    """``on_rows`` (the live preview's feed) gets the rows done after every band, and
    those rows are already the final image's, bit for bit."""
    scene = parse_scene(heavy_scene(48, 40, 1))
    seen: list[tuple[int, np.ndarray]] = []
    result = renderer.render(
        scene, tile_rows=16, on_rows=lambda pixels, done: seen.append((done, pixels.copy()))
    )
    assert [done for done, _ in seen] == [16, 32, 40]
    for done, pixels in seen:
        assert pixels.shape == (done, 48, 3)
        assert np.array_equal(pixels, result.image[:done])
    band = renderer.render(
        scene, tile_rows=16, rows=(16, 40), on_rows=lambda p, d: seen.append((d, p.copy()))
    )
    assert [d for d, _ in seen[3:]] == [16, 24] and np.array_equal(seen[-1][1], band.image)
