"""The API in process (TestClient, no workers): validation, problem+json, auth, limits."""

from __future__ import annotations

import json

import pytest

from jobs.models import JobStatus
from service.settings import Settings, is_loopback
from tests.service.conftest import JSON, example

PROBLEM = "application/problem+json"


def scene_bytes(**render) -> bytes:
    return json.dumps(example("brass-sphere.json", 32, 24, **render)).encode()


def submit(api, body: bytes | None = None, headers: dict | None = None, **params):
    return api.post(
        "/v1/jobs",
        content=scene_bytes() if body is None else body,
        headers={**JSON, **(headers or {})},
        params=params,
    )


def assert_problem(r, status: int, *words: str) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body = r.json()
    assert {"type", "title", "status", "detail"} <= body.keys()
    assert body["status"] == status
    text = json.dumps(body)
    for w in words:
        assert w in text, f"{w!r} not in {text}"
    return body


def queued(api) -> list:
    return api.get("/v1/jobs").json()["jobs"]


# --- submit


def test_submit_202_location_and_job(api):
    r = submit(api)
    assert r.status_code == 202
    job = r.json()
    assert r.headers["location"] == f"/v1/jobs/{job['id']}" == job["links"]["self"]
    assert job["status"] == "queued" and job["progress"] == 0 and job["priority"] == 0
    assert job["links"]["image"] == f"/v1/jobs/{job['id']}/image"
    assert api.get(r.headers["location"]).json() == job


def test_stored_scene_is_the_parsed_document(api):
    from kernels.scene import parse_scene

    r = submit(api)
    stored = api.app.state.store.get(r.json()["id"])
    assert stored.scene == parse_scene(scene_bytes()).model_dump(mode="json")
    assert stored.output_format == "png"
    assert len(stored.body_sha256) == 64


def test_idempotency_key(api):
    key = {"Idempotency-Key": "abc-123"}
    first = submit(api, headers=key)
    again = submit(api, headers=key)
    assert first.status_code == 202 and again.status_code == 200
    assert again.json()["id"] == first.json()["id"]
    assert again.headers["location"] == first.headers["location"]
    other = submit(api, scene_bytes(samples_per_pixel=4), headers=key)
    assert_problem(other, 422, "Idempotency-Key")
    assert len(queued(api)) == 1


def test_priority(api):
    low = submit(api, priority=-5).json()
    high = submit(api, priority=7).json()
    assert (low["priority"], high["priority"]) == (-5, 7)
    claim = api.app.state.store.claim("test-worker", lease_seconds=30)
    assert claim.job.id == high["id"]
    body = assert_problem(submit(api, priority="high"), 422, "query.priority")
    assert body["errors"][0]["path"] == "query.priority"
    assert_problem(submit(api, priority=10**9), 422, "query.priority")


def test_max_error_and_the_estimate_opt_out_go_with_the_job(api):
    """?max_error= and ?error_estimate=false reach the stored scene (docs/service.md)."""
    job = submit(api, max_error=0.001, error_estimate="false").json()
    render = api.app.state.store.get(job["id"]).scene["render"]
    assert render["max_error"] == 0.001 and render["error_estimate"] is False
    plain = api.app.state.store.get(submit(api).json()["id"]).scene["render"]
    assert "max_error" not in plain and "error_estimate" not in plain
    assert_problem(submit(api, max_error=2), 422, "query.max_error")
    key = {"Idempotency-Key": "k-err"}
    assert submit(api, headers=key).status_code == 202
    assert_problem(submit(api, headers=key, max_error=0.01), 422, "Idempotency-Key")


# --- bad scenes: 4xx with the field named, nothing enqueued

BAD_SCENES = {
    "malformed JSON": (b'{"version": 1, "camera": ', "", "not valid JSON"),
    "not an object": (b"[1, 2, 3]", "", "JSON object"),
    "empty body": (b"", "", "not valid JSON"),
    "NaN literal": (scene_bytes().replace(b'"fov_y": 45', b'"fov_y": NaN'), "", "NaN"),
    "Infinity literal": (
        scene_bytes().replace(b'"radius": 1', b'"radius": Infinity'),
        "",
        "Infinity",
    ),
    "wrong type": (
        scene_bytes().replace(b'"radius": 1', b'"radius": "1"'),
        "objects[0].radius",
        "",
    ),
    "float width": (scene_bytes().replace(b'"width": 32', b'"width": 32.5'), "camera.width", ""),
    "unknown field": (
        scene_bytes().replace(b'"version": 1', b'"version": 1, "colour": 3'),
        "colour",
        "unknown",
    ),
    "missing field": (b'{"version": 1, "objects": []}', "camera", "required"),
    "bad value": (
        scene_bytes().replace(b'"radius": 1', b'"radius": -2'),
        "objects[0].radius",
        "> 0",
    ),
    "huge vector": (
        scene_bytes().replace(
            b'"center": [0, 0, 0]', b'"center": [' + b",".join([b"0"] * 20000) + b"]"
        ),
        "objects[0].center",
        "",
    ),
}


@pytest.mark.parametrize("case", list(BAD_SCENES))
def test_bad_scene_422(api, case):
    body, path, words = BAD_SCENES[case]
    problem = assert_problem(submit(api, body), 422, words)
    assert problem["errors"], problem
    if path:
        assert any(e["path"].startswith(path) for e in problem["errors"]), problem["errors"]
    assert all(e["message"] for e in problem["errors"])
    assert queued(api) == []


def test_pixel_sample_limit_named(make_api):
    api = make_api(max_pixel_samples=32 * 24 * 4)
    assert submit(api, scene_bytes(samples_per_pixel=4)).status_code == 202
    problem = assert_problem(
        submit(api, scene_bytes(samples_per_pixel=9)), 422, "max_pixel_samples"
    )
    assert problem["errors"][0]["path"] == "camera.width"
    assert len(queued(api)) == 1


def test_object_limit_named(make_api):
    api = make_api(max_primitives=10)
    doc = example("brass-sphere.json", 32, 24)
    doc["objects"] = [
        {
            "type": "mesh",
            "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
            "faces": [[0, 1, 2]] * 11,
            "material": "brass",
        }
    ]
    assert_problem(submit(api, json.dumps(doc).encode()), 422, "max_primitives", "objects")
    assert queued(api) == []


def test_body_too_large_declared(make_api):
    api = make_api(max_body_bytes=1000)
    big = scene_bytes().replace(b'"version": 1', b'"version": 1' + b" " * 2000)
    assert_problem(submit(api, big), 413, "1000 bytes", "max_body_bytes")
    assert queued(api) == []


def test_body_too_large_streamed(make_api):
    """No Content-Length (chunked): refused while reading, after ~limit bytes, not at the end.

    Driven at the ASGI level, since TestClient reads a streamed body whole before the
    app sees it; the real-HTTP version is in test_e2e.py."""
    import asyncio

    app = make_api(max_body_bytes=4096).app
    received, sent = [], []

    async def receive():
        received.append(1)
        return {"type": "http.request", "body": b" " * 1024, "more_body": len(received) < 10_000}

    async def send(message):
        sent.append(message)

    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
        "scheme": "http", "path": "/v1/jobs", "raw_path": b"/v1/jobs", "query_string": b"",
        "root_path": "", "headers": [(b"content-type", b"application/json"), (b"host", b"localhost")],
        "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 80),
    }  # fmt: skip
    asyncio.run(app(scope, receive, send))
    assert sent[0]["status"] == 413
    assert b"max_body_bytes" in b"".join(m.get("body", b"") for m in sent[1:])
    assert len(received) <= 5  # 4096 bytes + one chunk, not 10 MB


def test_unsupported_media_type(api):
    r = api.post("/v1/jobs", content=scene_bytes(), headers={"Content-Type": "text/plain"})
    assert_problem(r, 415, "application/json")
    r = api.post(
        "/v1/jobs",
        content=scene_bytes(),
        headers={"Content-Type": "application/scene+json; charset=utf-8"},
    )
    assert r.status_code == 202
    assert len(queued(api)) == 1


def test_queue_full_429(make_api):
    api = make_api(max_queue=2, retry_after_seconds=7)
    assert submit(api).status_code == 202
    assert submit(api).status_code == 202
    r = submit(api)
    assert_problem(r, 429, "max_queue = 2")
    assert r.headers["retry-after"] == "7"
    assert len(queued(api)) == 2


# --- reading, listing, cancelling


def test_unknown_job_404(api):
    for method, url in [
        ("GET", "/v1/jobs/nope"),
        ("GET", "/v1/jobs/nope/image"),
        ("DELETE", "/v1/jobs/nope"),
    ]:
        assert_problem(api.request(method, url), 404, "nope")
    assert_problem(api.get("/v2/anything"), 404)


def test_list_filter_and_cursor(api):
    ids = [submit(api).json()["id"] for _ in range(5)]
    api.delete(f"/v1/jobs/{ids[1]}")
    page = api.get("/v1/jobs", params={"limit": 2}).json()
    assert [j["id"] for j in page["jobs"]] == ids[:2:-1]  # newest first
    seen = [j["id"] for j in page["jobs"]]
    while page["next"]:
        page = api.get("/v1/jobs", params={"limit": 2, "cursor": page["next"]}).json()
        seen += [j["id"] for j in page["jobs"]]
    assert seen == ids[::-1]
    cancelled = api.get("/v1/jobs", params={"status": "cancelled"}).json()
    assert [j["id"] for j in cancelled["jobs"]] == [ids[1]] and cancelled["next"] is None
    assert len(api.get("/v1/jobs", params={"status": "queued"}).json()["jobs"]) == 4


@pytest.mark.parametrize(
    ("params", "path"),
    [
        ({"limit": 0}, "query.limit"),
        ({"limit": 501}, "query.limit"),
        ({"limit": "many"}, "query.limit"),
        ({"status": "done"}, "query.status"),
        ({"cursor": "not-a-cursor"}, "query.cursor"),
    ],
)
def test_list_bad_params_422(api, params, path):
    problem = assert_problem(api.get("/v1/jobs", params=params), 422, path)
    assert problem["errors"][0]["path"] == path


def test_image_bad_format_422(api):
    job = submit(api).json()
    assert_problem(
        api.get(f"/v1/jobs/{job['id']}/image", params={"format": "gif"}), 422, "query.format"
    )


def test_cancel_queued(api):
    job = submit(api).json()
    r = api.delete(f"/v1/jobs/{job['id']}")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert r.json()["finished_at"] is not None
    assert api.app.state.store.claim("w", lease_seconds=30) is None  # never starts
    assert_problem(api.delete(f"/v1/jobs/{job['id']}"), 409, "cancelled")


def test_image_409_until_succeeded_then_410_when_gone(api):
    store = api.app.state.store
    job = submit(api).json()
    url = f"/v1/jobs/{job['id']}/image"
    assert_problem(api.get(url), 409, "queued")
    claim = store.claim("w", lease_seconds=30)
    assert_problem(api.get(url), 409, "running")
    assert store.complete(
        claim.job.id,
        claim.attempt,
        stats={"render_seconds": 0.1, "rays": 10},
        image_key=f"{claim.job.id}-{claim.attempt}",
    )
    assert_problem(api.get(url), 410, "expired")  # the file is gone
    store.expire_images(0)
    assert store.get(job["id"]).expired
    assert_problem(api.get(url), 410, "expired")


def test_conversion_beyond_max_convert_pixels_is_422_and_exr_still_served(make_api):
    import numpy as np

    api = make_api(max_convert_pixels=20 * 30 - 1)
    store, images = api.app.state.store, api.app.state.images
    job = submit(api).json()
    claim = store.claim("w", lease_seconds=30)
    key = images.put(claim.job.id, claim.attempt, np.full((20, 30, 3), 0.5, np.float32), {})
    assert store.complete(claim.job.id, claim.attempt, stats={"rays": 600}, image_key=key)
    url = f"/v1/jobs/{job['id']}/image"
    assert_problem(api.get(url, params={"format": "png"}), 422, "max_convert_pixels")
    exr = api.get(url, params={"format": "exr"})
    assert exr.status_code == 200 and exr.headers["content-type"] == "image/x-exr"


# --- auth


def test_token_required_on_v1(make_api):
    api = make_api(token="s3cret")
    r = submit(api)
    assert_problem(r, 401, "Bearer")
    assert r.headers["www-authenticate"].startswith("Bearer")
    assert_problem(submit(api, headers={"Authorization": "Bearer wrong"}), 401, "not valid")
    assert_problem(submit(api, headers={"Authorization": "Basic czNjcmV0"}), 401)
    assert_problem(api.get("/v1/jobs"), 401)
    assert_problem(api.get("/v1/jobs/x"), 401)  # 401 before 404: ids are not probed
    ok = {"Authorization": "Bearer s3cret"}
    assert submit(api, headers=ok).status_code == 202
    assert api.get("/v1/jobs", headers=ok).status_code == 200
    assert api.get("/healthz").status_code == 200  # not under /v1
    assert api.get("/metrics").status_code == 200


def test_bind_needs_token_beyond_loopback():
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("example.org")
    Settings(host="127.0.0.1").check_bind()
    with pytest.raises(ValueError, match="without an API token"):
        Settings(host="0.0.0.0").check_bind()
    with pytest.raises(ValueError, match="BRASS_TOKEN.*too weak.*43"):
        Settings(host="0.0.0.0", token="t").check_bind()
    Settings(host="0.0.0.0", token="x" * 10 + "0123456789" * 4).check_bind()
    Settings(host="0.0.0.0", insecure_bind=True).check_bind()


def test_settings_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("BRASS_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("BRASS_MAX_QUEUE", "5")
    monkeypatch.setenv("BRASS_WORKERS", "3")
    s = Settings()
    assert (s.data_dir, s.max_queue, s.workers) == (tmp_path, 5, 3)
    assert s.database == f"sqlite:///{tmp_path.resolve() / 'brass.db'}"
    assert Settings(workers=0).workers == 0  # flags win over the environment
    monkeypatch.setenv("BRASS_DATABASE_URL", "sqlite:////elsewhere.db")
    assert Settings().database == "sqlite:////elsewhere.db"


# --- health, metrics, docs


def test_healthz(api):
    body = api.get("/healthz").json()
    assert body["status"] == "ok" and body["database"] == "ok" and body["queue_depth"] == 0
    assert body["opencl"]["usable"] is True
    assert body["opencl"]["devices"]


def test_healthz_device_setting(make_api):
    body = make_api(device="no-such-device").get("/healthz").json()
    assert body["opencl"]["usable"] is False and "no-such-device" in body["opencl"]["error"]


def test_openapi_and_docs(api):
    doc = api.get("/openapi.json").json()
    assert {
        "/v1/jobs",
        "/v1/jobs/{job_id}",
        "/v1/jobs/{job_id}/image",
        "/healthz",
        "/metrics",
    } <= doc["paths"].keys()
    body = doc["paths"]["/v1/jobs"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert body == {"$ref": "#/components/schemas/Scene"}
    schemas = doc["components"]["schemas"]
    assert "camera" in schemas["Scene"]["properties"] and "Problem" in schemas
    refs = [v for v in json.dumps(doc).split('"$ref": "')[1:]]
    for ref in refs:
        name = ref.split('"')[0].removeprefix("#/components/schemas/")
        assert name in schemas, name
    assert api.get("/docs").status_code == 200


def test_job_states_are_the_api_states():
    assert {s.value for s in JobStatus} == {"queued", "running", "succeeded", "failed", "cancelled"}


def test_idempotency_key_too_long_422(api):
    problem = assert_problem(
        submit(api, headers={"Idempotency-Key": "k" * 256}), 422, "header.idempotency-key"
    )
    assert problem["errors"][0]["path"] == "header.idempotency-key"
    assert queued(api) == []


def test_every_setting_is_documented():
    from tests.service.conftest import REPO

    doc = (REPO / "docs" / "service.md").read_text()
    missing = [name for name in Settings.model_fields if f"`BRASS_{name.upper()}`" not in doc]
    assert not missing, f"settings not in docs/service.md: {missing}"


# --- workers


def test_workers_lists_the_registry(make_api):
    api = make_api(token="s3cret")
    ok = {"Authorization": "Bearer s3cret"}
    assert_problem(api.get("/v1/workers"), 401)
    assert api.get("/v1/workers", headers=ok).json() == {"workers": []}
    store = api.app.state.store
    store.register_worker("render-1:7:abc", lease_seconds=30, device="pthread", host="render-1", pid=7)  # fmt: skip
    store.register_worker("render-2:8:def", lease_seconds=30, device="pthread", host="render-2", pid=8)  # fmt: skip
    job = submit(api, headers=ok).json()
    store.claim("render-2:8:def", 30)
    store.worker_stopped("render-1:7:abc")
    workers = api.get("/v1/workers", headers=ok).json()["workers"]
    assert [w["id"] for w in workers] == ["render-2:8:def", "render-1:7:abc"]  # newest first
    busy, stopped = workers
    assert busy["host"] == "render-2" and busy["pid"] == 8 and busy["device"] == "pthread"
    assert (busy["state"], busy["current_job"], busy["jobs_done"]) == ("active", job["id"], 0)
    assert busy["last_heartbeat"].endswith("Z") and busy["started_at"].endswith("Z")
    assert (stopped["state"], stopped["current_job"]) == ("stopped", None)
    only = api.get("/v1/workers", params={"state": "stopped"}, headers=ok).json()["workers"]
    assert [w["id"] for w in only] == ["render-1:7:abc"]
    assert_problem(api.get("/v1/workers", params={"state": "asleep"}, headers=ok), 422)
    assert "/v1/workers" in api.get("/openapi.json").json()["paths"]


def test_on_postgresql_the_api_serves_an_image_another_host_stored(make_api, pg_schema_url, tmp_path):  # fmt: skip
    """Images live in the database: a worker elsewhere (its own data directory)
    stores the master, this API converts it and caches the conversion locally."""
    import numpy as np

    from jobs.images import DatabaseImageStore

    api = make_api(database_url=pg_schema_url)
    assert isinstance(api.app.state.images, DatabaseImageStore)
    store = api.app.state.store
    job = submit(api).json()
    claim = store.claim("elsewhere", 30)
    worker_images = DatabaseImageStore(store, tmp_path / "render-host")
    key = worker_images.put(job["id"], claim.attempt, np.full((4, 5, 3), 0.5, np.float32), {})
    assert store.complete(job["id"], claim.attempt, stats={"rays": 20}, image_key=key)
    r = api.get(f"/v1/jobs/{job['id']}/image")
    assert r.status_code == 200 and r.content.startswith(b"\x89PNG")
    assert api.get(f"/v1/jobs/{job['id']}/image?format=exr").content.startswith(b"v/1\x01")
    settings = api.app.state.settings
    assert list((settings.data_dir / "image-cache" / "images").rglob("image.png"))
    assert not (tmp_path / "render-host" / "image-cache" / "images" / job["id"][:2]).exists()
