"""Scene documents and submit shortcuts shared by the job tests."""

from __future__ import annotations

import hashlib
import json
import math
import time

from jobs.store import JobStore


def sha(scene: dict) -> str:
    return hashlib.sha256(json.dumps(scene, sort_keys=True).encode()).hexdigest()


def tiny_scene(width: int = 16, height: int = 16, **extra) -> dict:
    """A small valid scene document: one lit sphere."""
    scene = {
        "version": 1,
        "camera": {"position": [0, 0, 4], "look_at": [0, 0, 0], "width": width, "height": height},
        "lights": [{"type": "point", "position": [3, 3, 3]}],
        "objects": [{"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "brass"}],
    }
    scene.update(extra)
    return scene


def submit(store: JobStore, scene: dict | None = None, **kw):
    scene = scene if scene is not None else tiny_scene()
    kw.setdefault("output_format", "png")
    job, created = store.submit(scene, body_sha256=sha(scene), **kw)
    assert created
    return job


def heavy_scene(width: int = 640, height: int = 480, spp: int = 16) -> dict:
    """Reflections, shadows and 16 samples a pixel: with 8-row tiles, about 60 tiles
    of ~30 ms on this kind of machine (PoCL, 2 cores)."""
    return {
        "version": 1,
        "camera": {
            "position": [0, 1.5, 6], "look_at": [0, 0.3, 0], "fov_y": 40,
            "width": width, "height": height,
        },
        "background": [0.05, 0.07, 0.1],
        "ambient_light": [0.3, 0.3, 0.3],
        "lights": [
            {"type": "point", "position": [-4, 6, 4], "intensity": 0.8},
            {"type": "directional", "direction": [1, -1, -0.5], "intensity": 0.5},
        ],
        "materials": {
            "floor": {
                "ambient": [0.1, 0.1, 0.1], "diffuse": [0.45, 0.45, 0.45],
                "specular": [0.2, 0.2, 0.2], "shininess": 8, "reflectivity": 0.25,
            },
        },
        "objects": [
            {"type": "sphere", "center": [0, 0, 0], "radius": 1, "material": "brass"},
            {"type": "sphere", "center": [-2.2, -0.4, -0.8], "radius": 0.6, "material": "chrome"},
            {"type": "sphere", "center": [2.0, -0.5, 0.6], "radius": 0.5, "material": "ruby"},
            {"type": "plane", "point": [0, -1, 0], "normal": [0, 1, 0], "material": "floor"},
        ],
        "render": {"samples_per_pixel": spp, "max_depth": 3, "shadows": True},
    }  # fmt: skip


def calibrated_scene(renderer, seconds: float, tile_rows: int = 8) -> dict:
    """A :func:`heavy_scene` sized to take about ``seconds`` on ``renderer`` at
    ``tile_rows``-row tiles, whatever the kernel's speed this week: samples per pixel
    (then resolution) scaled from a timed probe. At least 60 tiles."""
    from kernels.scene import parse_scene

    width, height, spp = 640, 480, 4
    probe = parse_scene(heavy_scene(width, height, spp))
    renderer.render(probe, tile_rows=tile_rows)  # build, first launch
    took = []
    for _ in range(2):
        t0 = time.perf_counter()
        renderer.render(probe, tile_rows=tile_rows)
        took.append(time.perf_counter() - t0)
    want = spp * seconds / max(min(took), 1e-3)  # samples per pixel at 640 x 480
    k = min(16, max(1, math.ceil(math.sqrt(want))))
    scale = math.sqrt(max(1.0, want / (k * k)))
    return heavy_scene(round(width * scale), round(height * scale), k * k)


class TileCounter:
    """Wraps a Renderer: records when each tile finished, and can fail on demand."""

    def __init__(self, inner, fail_with: list[BaseException] | None = None):
        self.inner = inner
        self.device_name = inner.device_name
        self.tiles: list[float] = []
        self.fail_with = list(fail_with or [])

    def render(self, scene, *, progress=None, cancelled=None, tile_rows=None, **options):
        if self.fail_with:
            raise self.fail_with.pop(0)

        def on_tile(fraction):
            self.tiles.append(time.monotonic())
            if progress is not None:
                progress(fraction)

        return self.inner.render(
            scene, progress=on_tile, cancelled=cancelled, tile_rows=tile_rows, **options
        )

    def render_pixels(self, scene, pixels):
        return self.inner.render_pixels(scene, pixels)


def wait_for(predicate, timeout: float = 30.0, interval: float = 0.02, what: str | None = None):
    """Poll ``predicate`` until it returns something truthy; that value."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what or predicate}")
        time.sleep(interval)
