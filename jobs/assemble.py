"""Tile assembly: the tiles of one frame, stacked into the frame's image.

A frame above the tile threshold is rendered as bands of rows (``render`` tasks with
``y0, y1``, :mod:`jobs.tasks`), each stored as its own EXR master. When the last
tile succeeds its ``assemble`` task is queued, and the worker that finished that
tile claims it at once (:meth:`jobs.leases.Leases.claim_assembly`): it reads the
tiles' masters back, stacks them in row order and stores the frame under the
assembly's own claim. The assembly is a task like any other, so a worker killed
mid-assembly loses only its lease and another worker assembles the frame again from
the same tiles; the tiles' images are deleted once the frame is stored.

Each tile is rendered by :meth:`kernels.render.Renderer.render` with ``rows=``, the
same pixels bit for bit as those rows of an untiled render, so the assembled image is
bit-identical to the untiled one (``tests/jobs/test_tiles.py``).
"""

from __future__ import annotations

import time

import numpy as np
import sqlalchemy as sa

from jobs.schema import tasks as tasks_t
from jobs.tasks import of_frame, total_stats

__all__ = ["assemble", "assemble_frame", "tile_keys"]


def tile_keys(store, job_id: str, frame: int | None) -> list:
    """The frame's succeeded tiles, top to bottom: rows with ``y0, y1, image_key,
    stats``."""
    t = tasks_t.c
    return store.db.all(
        sa.select(t.y0, t.y1, t.image_key, t.stats)
        .where(of_frame(job_id, frame), t.kind == "render", t.status == "succeeded")
        .order_by(t.y0)
    )


def assemble(store, images, job_id: str, frame: int | None, width: int, height: int):
    """The frame's float32 image ``(height, width, 3)`` from its stored tiles, and
    its stats (the tiles' summed, with ``assemble_seconds``). ValueError if the tiles do not cover the rows exactly
    (a precondition the tasks guarantee; checked, since an image must not be made
    of the wrong rows); FileNotFoundError if a tile's image is gone."""
    from kernels.image import read_image

    t0 = time.perf_counter()
    tiles = tile_keys(store, job_id, frame)
    image = np.empty((height, width, 3), dtype=np.float32)
    row = 0
    for y0, y1, key, _ in tiles:
        if y0 != row or key is None:
            raise ValueError(f"frame {frame}: tiles do not cover row {row} (next from {y0})")
        pixels, _ = read_image(images.get_bytes(key, "exr"), "exr")
        if pixels.shape != (y1 - y0, width, 3):
            raise ValueError(f"frame {frame}: tile {y0}..{y1} is {pixels.shape}")
        image[y0:y1] = pixels
        row = y1
    if row != height:
        raise ValueError(f"frame {frame}: tiles end at row {row} of {height}")
    stats = total_stats([tile.stats for tile in tiles])
    stats["tiles"] = len(tiles)
    stats["assemble_seconds"] = time.perf_counter() - t0
    return image, stats


def assemble_frame(worker, claim) -> None:
    """A worker's assembly task: stack the frame's stored tiles, store the frame
    under ``claim`` (its lease kept by a thread meanwhile), then delete the tiles'
    images. A missing or misfitting tile fails the job, naming it."""
    from kernels.render import RenderResult

    job, frame = claim.job, claim.task.frame
    camera = job.scene["camera"]
    with worker._keeper(claim) as keeper:
        try:
            image, stats = assemble(
                worker.store, worker.images, job.id, frame, camera["width"], camera["height"]
            )
        except (ValueError, FileNotFoundError) as exc:
            worker._fail(claim, f"cannot assemble the tiles: {exc}")
            return
        if keeper.lost.is_set() or not worker._store_result(claim, RenderResult(image, stats)):
            return
    for tile in tile_keys(worker.store, job.id, frame):
        worker.images.delete(tile.image_key)
