"""The frames API (api.md, Revision 2, Frames): the frames list, a frame's image by
its number, the archive or video of a many-frame job, tiles asked for at submit.

In-process app on a SQLite file with frames completed the way a worker completes
them (real renders, real image store), and real ``brass serve`` subprocesses
(uvicorn on loopback, real workers) on SQLite and PostgreSQL for the whole path.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import tarfile
import zipfile

import numpy as np
import pytest

from jobs.worker import Worker
from kernels.image import read_image
from kernels.render import default_renderer
from kernels.scene import parse_scene
from tests.service.conftest import JSON, example, wait_job

STILL = example("brass-sphere.json", 48, 40)
SHAPE = (STILL["camera"]["height"], STILL["camera"]["width"], 3)


def rendered_frames(api, frames=(1, 2, 3)) -> str:
    """A many-frame job whose frames were rendered and stored one by one (each a
    real render of a scene whose sphere moves) by claims of its tasks."""
    store, images = api.app.state.store, api.app.state.images
    doc = {**STILL, "frames": {"start": frames[0], "end": frames[-1], "step": 1}}
    job, _ = store.submit(doc, output_format="png", body_sha256=hashlib.sha256(b"f").hexdigest())
    for _ in frames:
        claim = store.claim("w", 30)
        still = json.loads(json.dumps(STILL))
        still["objects"][0]["center"][0] = 0.1 * claim.task.frame
        result = default_renderer().render(parse_scene(still))
        key = images.put(job.id, claim.attempt, result.image, {})
        assert store.complete(job.id, claim.attempt, stats=result.stats, image_key=key)
    return job.id


def test_frames_list_and_frame_images(api):
    job_id = rendered_frames(api, (4, 5, 6))
    r = api.get(f"/v1/jobs/{job_id}/frames")
    assert r.status_code == 200, r.text
    frames = r.json()["frames"]
    assert [(f["frame"], f["status"], f["attempts"]) for f in frames] == [
        (4, "succeeded", 1), (5, "succeeded", 1), (6, "succeeded", 1),
    ]  # fmt: skip
    assert frames[1]["links"]["image"] == f"/v1/jobs/{job_id}/frames/5/image"
    assert api.get(f"/v1/jobs/{job_id}").json()["frames"] == {"done": 3, "total": 3}
    queued = api.post("/v1/jobs", json={**STILL, "frames": {"start": 1, "end": 24}}).json()
    assert queued["frames"] == {"done": 0, "total": 24}  # the dashboard's Frames column
    still = api.post("/v1/jobs", json=STILL).json()
    assert "frames" not in still and "frames" not in api.get("/v1/jobs").json()["jobs"][0]
    png = api.get(frames[1]["links"]["image"])
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    exr = api.get(f"/v1/jobs/{job_id}/frames/6/image", params={"format": "exr"})
    assert read_image(exr.content, "exr")[0].shape == SHAPE
    missing = api.get(f"/v1/jobs/{job_id}/frames/3/image")  # a number, not an index
    assert missing.status_code == 404 and "4..6" in missing.json()["detail"]
    assert api.get(f"/v1/jobs/{'0' * 32}/frames").status_code == 404


def test_a_many_frame_jobs_image_is_an_archive_of_every_frame(api):
    job_id = rendered_frames(api)
    r = api.get(f"/v1/jobs/{job_id}/image")
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    with zipfile.ZipFile(io.BytesIO(r.content)) as z:
        assert z.namelist() == ["frame_0001.png", "frame_0002.png", "frame_0003.png"]
        first = z.read("frame_0002.png")
    assert first == api.get(f"/v1/jobs/{job_id}/frames/2/image").content
    r = api.get(f"/v1/jobs/{job_id}/image", params={"archive": "tar", "format": "exr"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-tar"
    with tarfile.open(fileobj=io.BytesIO(r.content)) as t:
        assert t.getnames() == ["frame_0001.exr", "frame_0002.exr", "frame_0003.exr"]
        pixels, _ = read_image(t.extractfile("frame_0003.exr").read(), "exr")
    assert pixels.shape == SHAPE


def test_archive_size_limit_and_a_still_refusing_video(make_api):
    api = make_api(max_archive_bytes=1000)
    job_id = rendered_frames(api)
    r = api.get(f"/v1/jobs/{job_id}/image")
    assert r.status_code == 413 and "max_archive_bytes" in r.json()["detail"]
    still = api.post("/v1/jobs", content=json.dumps(STILL), headers=JSON).json()["id"]
    store, images = api.app.state.store, api.app.state.images
    assert Worker(store, images, renderer=default_renderer(), worker_id="w").run_once()
    r = api.get(f"/v1/jobs/{still}/image", params={"format": "mp4"})
    assert r.status_code == 422 and r.json()["errors"][0]["path"] == "query.format"
    assert api.get(f"/v1/jobs/{still}/image", params={"archive": "zip"}).status_code == 422
    assert api.get(f"/v1/jobs/{still}/image").status_code == 200


def test_mp4_and_webm_of_the_frames(api):
    if shutil.which("ffmpeg") is None:
        # CI installs it (scripts/install-system-deps --video): there it must not skip.
        if os.environ.get("CI"):
            pytest.fail("ffmpeg is missing: CI must run scripts/install-system-deps --video")
        pytest.skip("Debian's ffmpeg is not installed (scripts/install-system-deps --video)")
    job_id = rendered_frames(api)
    mp4 = api.get(f"/v1/jobs/{job_id}/image", params={"format": "mp4"})
    assert mp4.status_code == 200, mp4.text
    assert mp4.headers["content-type"] == "video/mp4" and mp4.content[4:8] == b"ftyp"
    webm = api.get(f"/v1/jobs/{job_id}/image", params={"format": "webm"})
    assert webm.status_code == 200 and webm.content[:4] == b"\x1a\x45\xdf\xa3"  # EBML


def test_without_ffmpeg_a_video_is_501_naming_the_package(make_api):
    api = make_api(ffmpeg="brass-no-such-ffmpeg")
    job_id = rendered_frames(api)
    r = api.get(f"/v1/jobs/{job_id}/image", params={"format": "mp4"})
    assert r.status_code == 501
    assert "apt-get install ffmpeg" in r.json()["detail"] and "BRASS_FFMPEG" in r.json()["detail"]


def test_tiled_at_submit_is_bit_identical_and_lists_one_frame(api):
    r = api.post("/v1/jobs", content=json.dumps(STILL), headers=JSON, params={"tiled": "true"})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    store, images = api.app.state.store, api.app.state.images
    worker = Worker(store, images, renderer=default_renderer(), worker_id="w")
    while worker.run_once():
        pass
    frames = api.get(f"/v1/jobs/{job_id}/frames").json()["frames"]
    assert [(f["frame"], f["status"]) for f in frames] == [(None, "succeeded")]
    assert frames[0]["links"]["image"] == f"/v1/jobs/{job_id}/image"
    exr = api.get(f"/v1/jobs/{job_id}/image", params={"format": "exr"})
    assert exr.status_code == 200
    untiled = default_renderer().render(parse_scene(STILL)).image
    assert np.array_equal(read_image(exr.content, "exr")[0], untiled)
    # ?tiled is part of the request an Idempotency-Key stands for
    key = {**JSON, "Idempotency-Key": "t"}
    assert api.post("/v1/jobs", content=json.dumps(STILL), headers=key).status_code == 202
    again = api.post("/v1/jobs", content=json.dumps(STILL), headers=key, params={"tiled": 1})
    assert again.status_code == 422


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_an_animation_through_brass_serve(backend, request, start_server, tmp_path):
    """The whole path on a real server: submit an animated scene, two workers render
    its frames, list them, fetch one, and the zip of all."""
    pytest.importorskip("kernels.animation")
    args = ()
    if backend == "postgresql":
        args = ("--database", request.getfixturevalue("pg_schema_url"))
    server = start_server(workers=2, args=args)
    http = server.client()
    doc = {
        **STILL,
        "frames": {"start": 1, "end": 6, "step": 1},
        "animate": [{"path": "objects[0].center", "keys": [[1, [-1, 0, 0]], [6, [1, 0, 0]]]}],
    }
    r = http.post("/v1/jobs", content=json.dumps(doc), headers=JSON)
    assert r.status_code == 202, r.text
    job = wait_job(http, r.json()["id"], timeout=120)
    assert job["status"] == "succeeded", job
    frames = http.get(f"/v1/jobs/{job['id']}/frames").json()["frames"]
    assert [f["frame"] for f in frames] == [1, 2, 3, 4, 5, 6]
    assert {f["status"] for f in frames} == {"succeeded"}
    archive = http.get(f"/v1/jobs/{job['id']}/image")
    with zipfile.ZipFile(io.BytesIO(archive.content)) as z:
        names = z.namelist()
        assert z.read("frame_0003.png") == http.get(frames[2]["links"]["image"]).content
    assert names == [f"frame_{n:04d}.png" for n in range(1, 7)]
