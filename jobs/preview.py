"""Live previews: a running frame's finished rows, small, for the dashboard.

A worker renders a task (a whole frame, or a tile of its rows) band by band
(:meth:`kernels.render.Renderer.render`'s ``on_rows``). :class:`PreviewRows` box-filters
the finished rows down to the frame's preview scale and :meth:`PreviewRows.blob` packs
them; the lease thread writes the blob into the task's ``preview`` column with a
heartbeat (at most once per ``preview_seconds``, :mod:`jobs.heartbeat`), and a tile
writes its whole preview when it succeeds. ``GET /v1/jobs/{id}/preview`` stacks the
frame's tasks' blobs into one RGBA PNG (:func:`compose`): the rows no task has
finished are transparent, so the tiles appear as they finish.

The preview scale depends only on the frame's size (:func:`scale`), so every worker
of a farm agrees on it. Preview row ``p`` averages the frame rows ``[p s, (p + 1) s)``
of the task that holds its middle row (a block cut by a tile boundary averages the
rows on its own side) and each column block likewise; values are quantized as the
PNG of the job is (round, clamped).

Only a render that has run for ``preview_seconds`` starts a preview (the tiles of a
tiled frame always do): a fast render pays nothing for it, and its image is its
preview once it has succeeded.
"""

from __future__ import annotations

import struct
import time
import zlib

import numpy as np

from kernels.image import quantize

__all__ = ["PREVIEW_SIDE", "LivePreview", "PreviewRows", "compose", "downscale", "scale"]

PREVIEW_SIDE = 512
"""The longest side of a preview, in pixels (a frame no larger is shown 1:1)."""

_HEADER = struct.Struct(">4sHIIII")  # magic, scale, preview width, first row, rows, frame h
_MAGIC = b"BPV1"
_ZLIB_LEVEL = 1  # a preview is rewritten every second: speed over size


def scale(width: int, height: int) -> int:
    """Frame pixels per preview pixel along each axis: the least integer that brings
    the longer side to at most :data:`PREVIEW_SIDE`."""
    return max(1, -(-max(width, height) // PREVIEW_SIDE))


def _span(p: int, s: int, y0: int, y1: int, height: int) -> tuple[int, int] | None:
    """The frame rows that preview row ``p`` averages inside the task rows
    ``[y0, y1)``, or None if its middle row lies in another task."""
    middle = min(p * s + s // 2, height - 1)
    if not y0 <= middle < y1:
        return None
    return max(p * s, y0), min((p + 1) * s, y1, height)


def _columns(rows: np.ndarray, s: int) -> np.ndarray:
    """Box-filter ``(n, W, 3)`` float rows to one row of ``ceil(W / s)`` pixels."""
    mean = rows.mean(axis=0, dtype=np.float64)
    width = mean.shape[0]
    full = width // s * s
    out = np.empty((-(-width // s), 3), dtype=np.float64)
    if full:
        out[: full // s] = mean[:full].reshape(full // s, s, 3).mean(axis=1)
    if full < width:
        out[-1] = mean[full:].mean(axis=0)
    return out


class PreviewRows:
    """The preview rows of a task that renders the frame rows ``[y0, y1)`` of a
    ``width`` × ``height`` frame; fed with :meth:`update` as its rows finish."""

    def __init__(self, width: int, height: int, y0: int = 0, y1: int | None = None):
        self.width, self.height = int(width), int(height)
        self.y0, self.y1 = int(y0), int(height if y1 is None else y1)
        self.s = scale(self.width, self.height)
        rows = range(-(-self.height // self.s))
        mine = [p for p in rows if _span(p, self.s, self.y0, self.y1, self.height)]
        self.first = mine[0] if mine else 0
        self.pixels = np.zeros((len(mine), -(-self.width // self.s), 3), dtype=np.uint8)
        self.done = 0  # preview rows filled, from self.first

    def update(self, pixels: np.ndarray, done: int) -> bool:
        """Take the task's first ``done`` rows (``pixels``: float (≥ done, W, 3), row
        0 being frame row ``y0``) and fill every preview row they complete; True if
        one was filled."""
        filled = self.done
        while self.done < len(self.pixels):
            a, b = _span(self.first + self.done, self.s, self.y0, self.y1, self.height)
            if b - self.y0 > done:
                break
            row = _columns(pixels[a - self.y0 : b - self.y0], self.s)
            self.pixels[self.done] = quantize(row[None].astype(np.float32))[0]
            self.done += 1
        return self.done > filled

    def blob(self) -> bytes:
        """The filled rows, packed for the task's ``preview`` column."""
        head = _HEADER.pack(
            _MAGIC, self.s, self.pixels.shape[1], self.first, self.done, self.height
        )
        return head + zlib.compress(self.pixels[: self.done].tobytes(), _ZLIB_LEVEL)


class LivePreview:
    """A worker's preview of the task it renders: started once the render has run
    ``delay`` seconds (at once with ``always``, as for a tile), then kept up as rows
    finish, its blob packed again at most every ``delay`` seconds (the lease thread
    writes none more often). ``on_rows`` is
    :meth:`kernels.render.Renderer.render`'s callback."""

    def __init__(self, width: int, height: int, rows=None, *, delay: float, always: bool):
        y0, y1 = rows if rows is not None else (0, height)
        self._rows = PreviewRows(width, height, y0, min(y1, height))
        self._start = time.monotonic()
        self._every = float(delay)
        self._delay = 0.0 if always else float(delay)
        self._packed = -float("inf")  # when the blob was last packed
        self.started = False
        self.blob: bytes | None = None  # the newest, for the lease thread to write

    def on_rows(self, pixels: np.ndarray, done: int) -> None:
        now = time.monotonic()
        if not self.started and now - self._start < self._delay:
            return
        self.started = True
        if self._rows.update(pixels, done) and now - self._packed >= self._every:
            self.blob, self._packed = self._rows.blob(), now

    def final(self, image: np.ndarray) -> bytes | None:
        """The whole task's preview from its finished ``image``, if one was started
        (None: the image itself serves)."""
        if not self.started:
            return None
        self._rows.update(image, image.shape[0])
        return self._rows.blob()


def _unpack(blob: bytes, s: int, width: int, height: int):
    """``(first row, rows)`` of a stored blob, or None if it is not one for this
    frame at scale ``s`` (another version, or corrupt: the preview just lacks it)."""
    try:
        magic, bs, pw, first, n, h = _HEADER.unpack_from(blob)
        if (magic, bs, pw, h) != (_MAGIC, s, width, height):
            return None
        rows = np.frombuffer(zlib.decompress(blob[_HEADER.size :]), dtype=np.uint8)
        return first, rows.reshape(n, pw, 3)
    except (struct.error, zlib.error, ValueError):
        return None


def compose(blobs, width: int, height: int) -> tuple[np.ndarray, int]:
    """The frame's preview, RGBA uint8, from its tasks' blobs (None entries
    skipped), and how many of its rows are filled; the rows no blob holds are
    transparent."""
    s = scale(width, height)
    pw, ph = -(-width // s), -(-height // s)
    canvas = np.zeros((ph, pw, 4), dtype=np.uint8)
    shown = 0
    for blob in blobs:
        part = None if blob is None else _unpack(bytes(blob), s, pw, height)
        if part is None:
            continue
        first, rows = part
        n = max(0, min(len(rows), ph - first))
        canvas[first : first + n, :, :3] = rows[:n]
        canvas[first : first + n, :, 3] = 255
        shown += n
    return canvas, min(ph, shown)


def downscale(image: np.ndarray) -> np.ndarray:
    """A whole frame's preview, RGBA uint8 (opaque), as the tasks' blobs would give."""
    height, width = image.shape[:2]
    rows = PreviewRows(width, height)
    rows.update(image, height)
    alpha = np.full(rows.pixels.shape[:2] + (1,), 255, dtype=np.uint8)
    return np.concatenate([rows.pixels, alpha], axis=2)
