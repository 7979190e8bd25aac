"""Live previews (jobs.preview): the box filter against a plain reference, tile blobs
stacked into one frame, and real workers (PoCL kernel, SQLite and PostgreSQL) that
write each task's preview with its heartbeats and when a tile succeeds."""

from __future__ import annotations

import time

import numpy as np
import pytest

from jobs.heartbeat import LeaseKeeper
from jobs.preview import PREVIEW_SIDE, LivePreview, PreviewRows, compose, downscale, scale
from jobs.store import JobStore
from jobs.worker import Worker
from kernels.image import quantize, read_image
from tests.jobs.helpers import heavy_scene, submit, tiny_scene

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def live_store(store_url):
    s = JobStore(store_url)
    yield s
    s.close()


def _reference(image: np.ndarray, s: int, cuts=()) -> np.ndarray:
    """Box filter by loops: preview row p averages the rows of [p s, (p + 1) s) on
    the side of any ``cuts`` (tile starts) that holds its middle row."""
    h, w, _ = image.shape
    bounds = sorted({0, h, *cuts})
    out = np.zeros((-(-h // s), -(-w // s), 3), dtype=np.float64)
    for p in range(out.shape[0]):
        middle = min(p * s + s // 2, h - 1)
        lo = max(b for b in bounds if b <= middle)
        hi = min(b for b in bounds if b > middle)
        rows = image[max(p * s, lo) : min((p + 1) * s, hi)].astype(np.float64)
        for q in range(out.shape[1]):
            out[p, q] = rows[:, q * s : (q + 1) * s].mean(axis=(0, 1))
    return quantize(out.astype(np.float32))


def test_scale_brings_the_longer_side_within_the_preview_side():
    assert scale(640, 480) == 2 and scale(512, 100) == 1 and scale(100, 1025) == 3
    assert -(-16384 // scale(16384, 16384)) <= PREVIEW_SIDE


@pytest.mark.parametrize("size", [(48, 40), (1100, 700), (1537, 90)])
def test_downscale_is_the_box_filter(size):
    image = np.random.default_rng(3).random((size[1], size[0], 3), dtype=np.float32)
    # ±1 level: the reference sums in another order, so a mean on a rounding half
    # may land on the other side
    got = downscale(image)
    assert got.shape[2] == 4 and (got[..., 3] == 255).all()
    assert np.abs(got[..., :3].astype(int) - _reference(image, scale(*size))).max() <= 1


def test_tiles_that_cut_a_block_stack_into_the_frame_with_the_rest_transparent():
    width, height, cuts = 1100, 700, (0, 208, 400, 592)  # scale 3: 208 cuts a block
    image = np.random.default_rng(4).random((height, width, 3), dtype=np.float32)
    blobs = []
    for y0, y1 in zip(cuts, [*cuts[1:], height], strict=True):
        rows = PreviewRows(width, height, y0, y1)
        assert rows.update(image[y0:y1], y1 - y0)
        blobs.append(rows.blob())
    want = _reference(image, 3, cuts)
    whole, filled = compose(blobs, width, height)
    assert filled == want.shape[0] and (whole[..., 3] == 255).all()
    assert np.abs(whole[..., :3].astype(int) - want).max() <= 1
    # The second tile missing: its rows are transparent, the others shown.
    part, filled = compose([blobs[0], None, *blobs[2:]], width, height)
    mine = [p for p in range(want.shape[0]) if 208 <= min(3 * p + 1, height - 1) < 400]
    assert filled == want.shape[0] - len(mine)
    assert (part[mine, :, 3] == 0).all() and (np.delete(part, mine, axis=0)[..., 3] == 255).all()
    # A blob of another size or a corrupt one is left out, not an error.
    other = PreviewRows(640, 480)
    other.update(np.zeros((480, 640, 3), np.float32), 480)
    assert compose([other.blob(), b"BPV1garbage", b""], width, height)[1] == 0


def test_rows_are_filled_only_once_their_block_is_done():
    image = np.random.default_rng(5).random((40, 1100, 3), dtype=np.float32)
    rows = PreviewRows(1100, 40)  # scale 3
    assert not rows.update(image, 2)  # block 0 is rows 0..2
    assert rows.update(image, 3) and rows.done == 1
    assert rows.update(image, 40) and rows.done == 14


def test_a_live_preview_starts_only_after_its_delay():
    image = np.zeros((32, 32, 3), np.float32)
    fast = LivePreview(32, 32, delay=60.0, always=False)
    fast.on_rows(image, 32)
    assert fast.blob is None and fast.final(image) is None  # a fast render pays nothing
    tile = LivePreview(32, 64, (0, 32), delay=60.0, always=True)
    tile.on_rows(image[:16], 16)
    assert tile.blob is not None and tile.final(image) is not None


def test_a_tiled_jobs_preview_shows_each_tile_once_it_succeeds(live_store, worker_images, renderer):
    scene = heavy_scene(96, 72, spp=1)  # scale 1: the preview is the PNG's pixels
    job = submit(live_store, scene, output_format="exr", tiled=True, tile_rows=16)
    worker = Worker(live_store, worker_images, renderer=renderer, worker_id="w")
    assert live_store.previews(job.id, None) == [None] * 5
    assert worker.run_once()  # the first tile
    canvas, filled = compose(live_store.previews(job.id, None), 96, 72)
    assert filled == 16 and (canvas[16:, :, 3] == 0).all()
    while worker.run_once():
        pass
    done = live_store.get(job.id)
    image, _ = read_image(worker_images.get_bytes(done.image_key, "exr"), "exr")
    canvas, filled = compose(live_store.previews(job.id, None), 96, 72)
    assert filled == 72 and np.array_equal(canvas, downscale(image))
    assert np.array_equal(canvas[..., :3], quantize(image))


@pytest.mark.parametrize("seconds, stored", [(0.0, True), (60.0, False)])
def test_an_untiled_render_keeps_a_preview_once_it_ran_preview_seconds(
    live_store, worker_images, renderer, seconds, stored
):
    job = submit(live_store, tiny_scene(40, 24), output_format="exr")
    worker = Worker(
        live_store, worker_images, renderer=renderer, worker_id="w", preview_seconds=seconds
    )
    assert worker.run_once()
    [blob] = live_store.previews(job.id, None)
    assert (blob is not None) is stored
    if stored:
        done = live_store.get(job.id)
        image, _ = read_image(worker_images.get_bytes(done.image_key, "exr"), "exr")
        assert np.array_equal(compose([blob], 40, 24)[0], downscale(image))


def test_the_lease_thread_writes_the_newest_preview_with_a_heartbeat(live_store):
    job = submit(live_store, tiny_scene(32, 32))
    claim = live_store.claim("w", lease_seconds=30)
    rows = PreviewRows(32, 32)
    rows.update(np.full((32, 32, 3), 0.5, np.float32), 16)
    with LeaseKeeper(
        live_store, job.id, claim.attempt, lease_seconds=30, check_seconds=0.05,
        preview_seconds=0.0,
    ) as keeper:  # fmt: skip
        keeper.preview, keeper.progress = rows.blob(), 0.5
        deadline = time.monotonic() + 10
        while live_store.previews(job.id, None) == [None] and time.monotonic() < deadline:
            time.sleep(0.05)
    canvas, filled = compose(live_store.previews(job.id, None), 32, 32)
    assert (
        filled == 16
        and (canvas[:16, :, :3] == 128).all()
        and live_store.get(job.id).progress == 0.5
    )
    # A task queued again (released) forgets its preview with its progress.
    assert live_store.release(job.id, claim.attempt)
    assert live_store.previews(job.id, None) == [None]
