"""``GET /v1/jobs/{id}/preview``: the frame rendering now as an RGBA PNG, its finished
tiles filled in and the rest transparent.

In-process app on a SQLite file; the tasks are rendered by a real in-process worker
(PoCL kernel, the app's own store and images), one claim at a time so each step of
the preview can be looked at.
"""

from __future__ import annotations

import numpy as np
import pytest

from jobs.preview import downscale
from jobs.worker import Worker
from kernels.image import read_image
from kernels.render import default_renderer
from tests.service.conftest import example

pytestmark = pytest.mark.timeout(120)


def rgba(data: bytes, tmp_path) -> np.ndarray:
    import OpenImageIO as oiio

    path = tmp_path / "preview.png"
    path.write_bytes(data)
    inp = oiio.ImageInput.open(str(path))
    try:
        spec = inp.spec()
        assert spec.nchannels == 4
        return inp.read_image(0, 0, 0, 4, "uint8").reshape(spec.height, spec.width, 4)
    finally:
        inp.close()


def preview_url(job: dict) -> str:
    """The preview's URL as the dashboard and the client make it (api.md's links
    are ``self`` and ``image`` only)."""
    return f"{job['links']['self']}/preview"


def worker(api, **options) -> Worker:
    state = api.app.state
    return Worker(state.store, state.images, renderer=default_renderer(), worker_id="w", **options)


def test_a_tiled_jobs_preview_fills_in_tile_by_tile(api, tmp_path):
    scene = example("brass-sphere.json", 96, 72)
    r = api.post("/v1/jobs", params={"tiled": "true"}, json=scene)
    assert r.status_code == 202, r.text
    job = r.json()
    empty = api.get(preview_url(job))
    assert empty.status_code == 200 and empty.headers["content-type"] == "image/png"
    assert empty.headers["brass-preview-rows"] == "0/72"
    assert empty.headers["cache-control"] == "no-store"
    assert (rgba(empty.content, tmp_path)[..., 3] == 0).all()
    tiles = api.app.state.settings.frame_tile_rows
    w = worker(api)
    assert w.run_once()  # the first tile: rows 0..tiles
    part = api.get(preview_url(job))
    assert part.headers["brass-preview-rows"] == f"{min(tiles, 72)}/72"
    while w.run_once():
        pass
    done = api.get(job["links"]["self"]).json()
    assert done["status"] == "succeeded", done
    whole = api.get(preview_url(job))
    assert whole.headers["brass-preview-rows"] == "72/72"
    image, _ = read_image(api.get(job["links"]["image"], params={"format": "exr"}).content)
    assert np.array_equal(rgba(whole.content, tmp_path), downscale(image))


def test_the_preview_of_tiles_shows_only_finished_rows(make_api, tmp_path):
    api = make_api(frame_tile_rows=16)
    r = api.post("/v1/jobs", params={"tiled": "true"}, json=example("brass-sphere.json", 96, 72))
    job = r.json()
    w = worker(api)
    assert w.run_once() and w.run_once()  # two tiles of five
    part = api.get(preview_url(job))
    assert part.headers["brass-preview-rows"] == "32/72"
    alpha = rgba(part.content, tmp_path)[..., 3]
    assert (alpha[:32] == 255).all() and (alpha[32:] == 0).all()


def test_a_fast_still_is_previewed_from_its_image(api, tmp_path):
    job = api.post("/v1/jobs", json=example("brass-sphere.json", 64, 48)).json()
    assert worker(api, preview_seconds=60).run_once()  # too fast to start a preview
    assert api.app.state.store.previews(job["id"], None) == [None]
    r = api.get(preview_url(job))
    assert r.status_code == 200 and r.headers["brass-preview-rows"] == "48/48"
    image, _ = read_image(api.get(job["links"]["image"], params={"format": "exr"}).content)
    assert np.array_equal(rgba(r.content, tmp_path), downscale(image))


def test_a_many_frame_jobs_preview_is_of_the_frame_rendering_now(api):
    scene = {**example("brass-sphere.json", 32, 24), "frames": {"start": 3, "end": 5}}
    job = api.post("/v1/jobs", json=scene).json()
    assert api.get(preview_url(job)).headers["brass-preview-frame"] == "3"
    w = worker(api)
    assert w.run_once()
    assert api.get(preview_url(job)).headers["brass-preview-frame"] == "4"
    r = api.get(preview_url(job), params={"frame": 3})
    assert r.headers["brass-preview-frame"] == "3" and r.headers["brass-preview-rows"] == "24/24"
    missing = api.get(preview_url(job), params={"frame": 9})
    assert missing.status_code == 404 and "query.frame" in missing.json()["detail"]


def test_no_preview_of_a_job_that_does_not_exist(api):
    r = api.get(f"/v1/jobs/{'0' * 32}/preview")
    assert r.status_code == 404 and r.json()["type"].endswith("job-not-found")
    assert api.get("/v1/jobs/not-an-id/preview").status_code in (404, 422)
