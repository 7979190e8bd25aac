"""End to end over real HTTP: ``brass serve`` subprocesses, real workers, real SQLite."""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from kernels.image import quantize, read_image
from kernels.render import render
from kernels.scene import parse_scene
from tests.service.conftest import JSON, REPO, example, wait_job

PROBLEM = "application/problem+json"


def post(client, doc: dict, **kw):
    return client.post("/v1/jobs", content=json.dumps(doc).encode(), headers=JSON, **kw)


def all_jobs(client) -> list[dict]:
    return client.get("/v1/jobs", params={"limit": 500}).json()["jobs"]


@pytest.fixture(scope="module")
def direct_renders():
    """Renders in this process, for comparison; one per scene."""
    cache = {}

    def get(doc: dict) -> np.ndarray:
        key = json.dumps(doc, sort_keys=True)
        if key not in cache:
            cache[key] = render(parse_scene(doc)).image
        return cache[key]

    return get


@pytest.mark.parametrize("name", ["brass-sphere.json", "spheres-floor.json"])
@pytest.mark.slow
def test_example_renders_like_direct(http, direct_renders, name):
    doc = example(name)
    r = post(http, doc)
    assert r.status_code == 202, r.text
    job = wait_job(http, r.json()["id"])
    assert job["status"] == "succeeded", job
    assert job["progress"] == 1.0 and job["attempts"] == 1 and job["error"] is None
    assert job["stats"]["rays"] > 0 and job["stats"]["render_seconds"] > 0
    assert job["stats"]["device"] and job["stats"]["kernel"]
    expected = direct_renders(doc)

    png = http.get(job["links"]["image"])  # the scene's own format: png
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    pixels, _ = read_image(png.content, "png")
    np.testing.assert_array_equal(np.round(pixels * 255).astype(np.uint8), quantize(expected))

    exr = http.get(job["links"]["image"], params={"format": "exr"})
    assert exr.status_code == 200 and exr.headers["content-type"] == "image/x-exr"
    pixels, _ = read_image(exr.content, "exr")
    assert pixels.shape == expected.shape
    np.testing.assert_allclose(pixels, expected, rtol=0, atol=1e-6)


@pytest.mark.slow
def test_every_format_has_its_content_type(http):
    job = wait_job(http, post(http, example("brass-sphere.json", 32, 24)).json()["id"])
    for fmt, content_type in [
        ("png", "image/png"),
        ("exr", "image/x-exr"),
        ("tiff", "image/tiff"),
        ("jpg", "image/jpeg"),
    ]:
        r = http.get(job["links"]["image"], params={"format": fmt})
        assert r.status_code == 200 and r.headers["content-type"] == content_type, (
            fmt,
            r.text[:200],
        )
        pixels, _ = read_image(r.content, fmt)
        assert pixels.shape == (24, 32, 3)
    doc = example("brass-sphere.json", 32, 24)
    doc["output"] = {"format": "exr"}
    job = wait_job(http, post(http, doc).json()["id"])
    assert http.get(job["links"]["image"]).headers["content-type"] == "image/x-exr"


def _raw_request(port: int, head: bytes, chunks, limit_bytes: int) -> tuple[bytes, int, bool]:
    """Send ``head`` then ``chunks`` until the server answers; (answer, bytes sent, body finished)."""
    sent, finished = 0, True
    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
        sock.sendall(head)
        for chunk in chunks:
            readable, _, _ = select.select([sock], [], [], 0)
            if readable:
                finished = False
                break
            try:
                sock.sendall(chunk)
            except (BrokenPipeError, ConnectionResetError):
                finished = False
                break
            sent += len(chunk)
            if sent > limit_bytes:
                break
        answer = b""
        sock.settimeout(10)
        while b"\r\n\r\n" not in answer:
            data = sock.recv(65536)
            if not data:
                break
            answer += data
    return answer, sent, finished


@pytest.mark.slow
def test_bad_input_over_http(server, http):
    """Each bad request gets the right 4xx with a useful message; nothing is queued; the server stays up."""
    before = len(all_jobs(http))
    good = json.dumps(example("brass-sphere.json", 32, 24))
    cases = [
        (b'{"version": 1, "camera": {', 422, "not valid JSON"),
        (good.replace('"fov_y": 45', '"fov_y": NaN').encode(), 422, "NaN"),
        (good.replace('"radius": 1', '"radius": -Infinity').encode(), 422, "Infinity"),
        (good.replace('"radius": 1', '"radius": [1]').encode(), 422, "objects[0].radius"),
        (good.replace('"version": 1', '"version": 1, "extra": {}').encode(), 422, "extra"),
        (good.replace('"center": [0, 0, 0]', '"center": [' + ",".join(["1e300"] * 50_000) + "]").encode(), 422, "objects[0].center"),
    ]  # fmt: skip
    for body, status, word in cases:
        r = http.post("/v1/jobs", content=body, headers=JSON)
        assert r.status_code == status, (word, r.text[:300])
        assert r.headers["content-type"].startswith(PROBLEM)
        assert word in r.text, (word, r.text[:300])
    mesh = example("brass-sphere.json", 32, 24)
    mesh["objects"] = [
        {
            "type": "mesh",
            "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
            "faces": [[0, 1, 2]] * 10_001,
            "material": "brass",
        }
    ]
    r = post(http, mesh)
    assert r.status_code == 422 and "max_primitives" in r.text

    # Oversized bodies (the shared server's limit is 1 MiB): refused while still arriving.
    limit = 1 << 20
    r = http.post("/v1/jobs", content=b" " * (limit + 1), headers=JSON)
    assert r.status_code == 413 and "max_body_bytes" in r.json()["detail"]
    head = (
        b"POST /v1/jobs HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n"
        b"Content-Length: 1000000000\r\n\r\n"
    )
    answer, _, finished = _raw_request(
        server.port, head, iter(lambda: b" " * 65536, None), 64 * limit
    )
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert not finished
    head = b"POST /v1/jobs HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n"
    chunk = b"10000\r\n" + b" " * 65536 + b"\r\n"
    answer, sent, finished = _raw_request(server.port, head, iter(lambda: chunk, None), 64 * limit)
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert not finished and sent < 64 * limit

    assert http.get("/healthz").json()["status"] == "ok"
    assert len(all_jobs(http)) == before


@pytest.mark.slow
def test_cancel_over_http(http, heavy_doc):
    heavy = post(http, heavy_doc).json()
    queued = post(http, example("brass-sphere.json", 32, 24)).json()
    wait_job(http, heavy["id"], until=("running",), timeout=30)

    r = http.delete(f"/v1/jobs/{queued['id']}")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    r = http.delete(f"/v1/jobs/{heavy['id']}")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"

    # The worker stops within a tile and goes on with the next job.
    after = post(http, example("brass-sphere.json", 32, 24)).json()
    assert wait_job(http, after["id"])["status"] == "succeeded"
    for job in (heavy, queued):
        final = http.get(f"/v1/jobs/{job['id']}").json()
        assert final["status"] == "cancelled", final
        r = http.get(f"/v1/jobs/{job['id']}/image")
        assert r.status_code == 409 and r.headers["content-type"].startswith(PROBLEM)
    assert http.get(f"/v1/jobs/{queued['id']}").json()["started_at"] is None
    assert http.delete(f"/v1/jobs/{after['id']}").status_code == 409  # finished: unchanged


@pytest.mark.slow
def test_progress_is_reported(http, heavy_doc):
    job = post(http, heavy_doc).json()
    seen = set()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        j = http.get(f"/v1/jobs/{job['id']}").json()
        seen.add(j["progress"])
        if j["status"] == "succeeded":
            break
        time.sleep(0.05)
    assert j["status"] == "succeeded"
    assert any(0 < p < 1 for p in seen), seen


def run_cli(*args: str, env=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "service", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )


@pytest.mark.slow
def test_cli_submit_wait_and_jobs(server, tmp_path, direct_renders):
    doc = example("spheres-floor.json", 64, 36)
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(doc))
    out = tmp_path / "out.png"
    r = run_cli("submit", str(scene), "--server", server.url, "-o", str(out))
    assert r.returncode == 0, r.stderr
    assert "succeeded" in r.stderr  # the progress report
    pixels, _ = read_image(out)
    np.testing.assert_array_equal(
        np.round(pixels * 255).astype(np.uint8), quantize(direct_renders(doc))
    )

    r = run_cli("jobs", "--server", server.url, "--status", "succeeded")
    assert r.returncode == 0 and "succeeded" in r.stdout

    scene.write_text(json.dumps({**doc, "camera": {**doc["camera"], "fov_y": 200}}))
    r = run_cli("submit", str(scene), "--server", server.url)
    assert r.returncode == 2 and "camera.fov_y" in r.stderr


def test_public_bind_needs_token(tmp_path):
    r = run_cli(
        "serve", "--host", "0.0.0.0", "--port", "1", "--data-dir", str(tmp_path), "--workers", "0"
    )
    assert r.returncode == 2 and "without an API token" in r.stderr


@pytest.mark.slow
def test_auth_and_image_expiry(start_server, tmp_path):
    server = start_server(
        token="t0ken",
        env={"BRASS_IMAGE_TTL_SECONDS": "2", "BRASS_EXPIRY_INTERVAL_SECONDS": "0.2"},
    )
    anonymous = server.client(authorized=False)
    r = post(anonymous, example("brass-sphere.json", 32, 24))
    assert r.status_code == 401 and r.headers["content-type"].startswith(PROBLEM)
    assert anonymous.get("/healthz").status_code == 200

    client = server.client()
    job = wait_job(client, post(client, example("brass-sphere.json", 32, 24)).json()["id"])
    assert client.get(job["links"]["image"]).status_code == 200
    assert anonymous.get(job["links"]["image"]).status_code == 401
    deadline = time.monotonic() + 20
    while (
        r := client.get(job["links"]["image"])
    ).status_code == 200 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert r.status_code == 410 and r.headers["content-type"].startswith(PROBLEM)
    assert not list((server.data_dir / "images").glob(f"*/{job['id']}-*"))  # the files are gone

    r = run_cli("jobs", "--server", server.url, "--token", "t0ken")
    assert r.returncode == 0 and job["id"] in r.stdout
    r = run_cli("jobs", "--server", server.url)
    assert r.returncode == 1 and "401" in r.stderr


@pytest.mark.slow
def test_dead_worker_is_restarted(server, http):
    (old,) = server.worker_pids()
    os.kill(old, signal.SIGKILL)
    deadline = time.monotonic() + 20
    while (pids := server.worker_pids()) in ([], [old]) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert pids and old not in pids, pids
    job = wait_job(http, post(http, example("brass-sphere.json", 32, 24)).json()["id"])
    assert job["status"] == "succeeded"
