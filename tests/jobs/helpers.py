"""Scene documents and submit shortcuts shared by the job tests."""

from __future__ import annotations

import hashlib
import json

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
