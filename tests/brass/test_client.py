"""``brass.Client`` against a real ``brass serve`` (uvicorn on 127.0.0.1, a real worker
process, a SQLite file): every call of the API, its typed results and errors."""

from __future__ import annotations

import contextlib
import threading
import time

import numpy as np
import pytest

import brass
from kernels.image import quantize, read_image
from kernels.render import render
from kernels.scene import parse_scene
from service.schemas import JobOut, WorkerOut
from tests.service.conftest import example

FLOOR = example("spheres-floor.json", 64, 36)


@pytest.fixture
def client(server):
    with brass.Client(server.url, "") as c:
        yield c


def test_submit_wait_and_fetch_the_image(client, tmp_path, monkeypatch):
    seen = []
    job = client.submit(FLOOR).wait(timeout=60, progress=lambda j: seen.append(j.status))
    assert isinstance(job.info, JobOut)
    assert job.status == "succeeded" and job.progress == 1.0 and job.error is None
    assert seen[-1] == "succeeded" and set(seen) <= {"queued", "running", "succeeded"}
    assert job.stats["rays"] == 64 * 36 * FLOOR["render"]["samples_per_pixel"]
    direct = quantize(render(parse_scene(FLOOR)).image)

    out = job.save(tmp_path / "out.png")
    pixels, _ = read_image(out)
    np.testing.assert_array_equal(np.round(pixels * 255).astype(np.uint8), direct)
    assert job.image("png") == out.read_bytes()
    assert job.image("exr")[:4] == b"\x76\x2f\x31\x01"  # the OpenEXR magic number
    monkeypatch.chdir(tmp_path)
    assert job.save().name == f"{job.id}.png"  # the scene's output.format
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_submit_takes_a_scene_a_path_and_overrides(client, tmp_path):
    path = tmp_path / "scene.json"
    path.write_text(__import__("json").dumps(FLOOR))
    scene = brass.load_scene(FLOOR, {"camera.width": 32, "camera.height": 18})
    a = client.submit(scene).wait(timeout=60)
    b = client.submit(path, overrides={"camera.width": 32, "camera.height": 18}).wait(timeout=60)
    assert a.status == b.status == "succeeded"
    assert a.stats["rays"] == b.stats["rays"] == 32 * 18 * scene.render.samples_per_pixel
    same = client.submit(FLOOR, idempotency_key="client-k1")
    assert client.submit(FLOOR, idempotency_key="client-k1").id == same.id


def test_jobs_filter_and_paging(client):
    job = client.submit(FLOOR).wait(timeout=60)
    page = client.jobs(status="succeeded", limit=1)
    assert len(page.jobs) == 1 and page.jobs[0].status == "succeeded"
    everything = list(client.iter_jobs(status="succeeded", page_size=1))
    assert job.id in {j.id for j in everything}
    assert all(j.status == "succeeded" for j in everything)
    assert len({j.id for j in everything}) == len(everything)


def test_workers_are_typed(client):
    (worker,) = client.workers(state="active")
    assert isinstance(worker, WorkerOut) and worker.state == "active" and worker.device
    assert client.workers(state="stopped") == []
    assert client.health()["status"] == "ok"


def test_errors_are_typed_and_named(client):
    with pytest.raises(brass.NotFound, match="nope"):
        client.job("nope")
    bad = {**FLOOR, "camera": {**FLOOR["camera"], "fov_y": 200}}
    with pytest.raises(brass.SceneRejected) as info:
        client.submit(bad)
    assert info.value.status == 422 and [p for p, _ in info.value.errors] == ["camera.fov_y"]
    done = client.submit(FLOOR).wait(timeout=60)
    with pytest.raises(brass.Conflict):
        done.cancel()
    with pytest.raises(brass.Unreachable, match="127.0.0.1:9"):
        brass.Client("http://127.0.0.1:9", "", timeout=5).jobs()


def test_cancel_a_running_job_and_retry_it(client, heavy_doc):
    job = client.submit(heavy_doc)
    deadline = time.monotonic() + 60
    while job.refresh().status == "queued" and time.monotonic() < deadline:
        time.sleep(0.05)
    assert job.cancel().status == "cancelled"
    assert job.wait(timeout=10).status == "cancelled"
    routes = client._http.get("/openapi.json").json()["paths"]
    if "/v1/jobs/{job_id}/retry" in routes:  # api.md revision 2, once the server has it
        assert job.retry().status == "queued"
        job.cancel()
    else:  # today's server: a clear error, the job untouched
        with pytest.raises(brass.Unsupported, match="does not support retry"):
            job.retry()
        assert job.refresh().status == "cancelled"


def test_a_running_jobs_preview_through_the_client_and_the_cli(client, server, heavy_doc, tmp_path):
    """The preview the dashboard shows, as bytes from ``Job.preview`` and as a file
    from ``brass get --preview``: an RGBA PNG of the frame, rows filling in."""
    from tests.service.test_cli_render import brass as run_brass
    from tests.service.test_preview import rgba

    job = client.submit(heavy_doc)
    try:
        deadline = time.monotonic() + 60
        first = rgba(job.preview(), tmp_path)
        while not first[..., 3].any() and time.monotonic() < deadline:
            time.sleep(0.2)  # the worker starts a preview after preview_seconds
            first = rgba(job.preview(), tmp_path)
        cam = heavy_doc["camera"]
        assert first.shape[:2] == (cam["height"], cam["width"])  # ≤ 512: shown 1:1
        out = tmp_path / "live.png"
        res = run_brass("get", job.id, "--preview", "-o", str(out), "--server", server.url)
        assert res.returncode == 0 and res.stdout.strip() == str(out), res.stderr
        later = rgba(out.read_bytes(), tmp_path)
        assert later.shape == first.shape
        # rows only ever fill in, top to bottom, on one worker
        assert first[..., 3].any() and (later[..., 3] >= first[..., 3]).all()
        bad = run_brass(
            "get", job.id, "--preview", "-o", str(tmp_path / "x.exr"), "--server", server.url
        )
        assert bad.returncode == 2 and "the preview is a PNG" in bad.stderr
    finally:
        with contextlib.suppress(brass.Conflict):  # it may have finished meanwhile
            job.cancel()


@pytest.mark.slow
def test_retry_after_is_honoured_and_bounded(start_server):
    """A full queue (429, Retry-After: 1) is waited out while room appears, within
    the client's retry budget; past it the 429 is raised as ServerBusy. A token
    server also answers 401 without the token."""
    env = {"BRASS_MAX_QUEUE": "1", "BRASS_RETRY_AFTER_SECONDS": "1"}
    server = start_server(workers=0, env=env, token="client-t0ken")
    with pytest.raises(brass.Unauthorized):
        brass.Client(server.url, "").jobs()
    with brass.Client(server.url, "client-t0ken", retry_budget=2.5) as client:
        first = client.submit(FLOOR)
        t0 = time.monotonic()
        with pytest.raises(brass.ServerBusy) as info:
            client.submit(FLOOR)
        assert info.value.status == 429 and 2.0 <= time.monotonic() - t0 < 10
        threading.Timer(1.5, first.cancel).start()  # room in the queue after 1.5 s
        t0 = time.monotonic()
        second = client.submit(FLOOR)
        assert second.status == "queued" and time.monotonic() - t0 >= 1.0
        with pytest.raises(brass.WaitTimeout) as timeout:
            second.wait(timeout=1)  # no worker: it stays queued
        assert timeout.value.job.status == "queued"
        assert client.job(second.id).status == "queued"  # giving up waiting lost nothing


def test_retry_after_reads_seconds_and_http_dates():
    from email.utils import formatdate

    from brass.client import retry_after

    assert retry_after("3") == 3.0
    assert retry_after(None) is None and retry_after("soon") is None
    assert 5 < retry_after(formatdate(time.time() + 10, usegmt=True)) <= 10
    assert retry_after(formatdate(time.time() - 10, usegmt=True)) == 0.0


def test_url_and_token_default_to_the_settings(server, monkeypatch, tmp_path):
    token_file = tmp_path / "token"
    token_file.write_text("from-a-file\n")
    monkeypatch.setenv("BRASS_SERVER", server.url)
    monkeypatch.setenv("BRASS_TOKEN_FILE", str(token_file))
    with brass.Client() as client:
        assert client.url == server.url
        assert client._http.headers["Authorization"] == "Bearer from-a-file"
        assert client.health()["status"] == "ok"


@pytest.mark.slow
def test_wait_rides_out_a_server_restart(start_server, tmp_path):
    """The job is durable, so a wait goes on through a restart of the server."""
    from tests.service.conftest import launch

    data = tmp_path / "data"
    first = start_server(data, workers=0)
    restarted = []

    def restart():
        first.stop()
        restarted.append(launch(data, workers=1, port=first.port))

    with brass.Client(first.url, "", retry_budget=60) as client:
        job = client.submit(FLOOR)
        threading.Timer(0.5, restart).start()
        try:
            assert job.wait(timeout=120).status == "succeeded"
        finally:
            deadline = time.monotonic() + 60
            while not restarted and time.monotonic() < deadline:
                time.sleep(0.1)
            for s in restarted:
                s.stop()
    assert restarted and job.stats["rays"] > 0
