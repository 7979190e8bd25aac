"""Hardening of the HTTP service: deep JSON, bad framing, slow clients, Host checks,
tokens, the operational endpoints, path scrubbing, idempotency fingerprints,
HEAD/Allow and format aliases. In process (the real app, TestClient) where the
request is ordinary HTTP; against a real ``brass serve`` where it is not."""

from __future__ import annotations

import json
import secrets
import socket
import subprocess
import sys
import time

import pytest

from benchmarks import slow_clients
from benchmarks.slow_clients import trickle
from service.problems import scrub_paths
from service.settings import Settings
from tests.service.conftest import JSON, REPO, example, wait_job
from tests.service.test_api import assert_problem, scene_bytes, submit

STRONG = secrets.token_urlsafe(32)


# --- deep JSON (issue item 2)


@pytest.mark.parametrize(
    "body",
    [
        "[" * 991 + "]" * 991,
        "[" * 100_000 + "]" * 100_000,
        '{"version": 1, "camera": ' + '{"a": ' * 5000 + "1" + "}" * 5000 + "}",
    ],
    ids=["list-991", "list-100000", "in-camera-5000"],
)
def test_deeply_nested_json_is_422_not_500(api, body):
    r = submit(api, body.encode())
    assert_problem(r, 422, "invalid-scene", "too deeply")
    assert submit(api).status_code == 202  # the app goes on


def test_json_nested_just_under_the_stack_limit_is_422(api):
    """Nesting json.loads still takes, but the report of the bad field does not."""
    doc = example("brass-sphere.json", 32, 24)
    for depth in range(975, 1000):
        body = json.dumps({**doc, "camera": "X"}).replace('"X"', "[" * depth + "]" * depth)
        assert submit(api, body.encode()).status_code == 422, depth


# --- Host (item 14)


def test_host_header_must_be_allowed(make_api):
    api = make_api()
    r = api.get("/v1/jobs", headers={"Host": "evil.example"})
    body = assert_problem(r, 400, "host-not-allowed", "BRASS_ALLOWED_HOSTS")
    assert "evil.example" in body["detail"]
    for host in ("localhost", "localhost:8000", "127.0.0.1:1", "[::1]:8000", "LOCALHOST"):
        assert api.get("/v1/jobs", headers={"Host": host}).status_code == 200, host
    for bad in ("", "a/b", "localhost:notaport", "user@localhost", "evil.example:80"):
        assert_problem(api.get("/v1/jobs", headers={"Host": bad}), 400, "host-not-allowed")
    assert_problem(api.get("/healthz", headers={"Host": "evil.example"}), 400)

    extended = make_api(allowed_hosts=["render.example.org", "*.farm.example"])
    for host in ("render.example.org", "a.farm.example:8000", "b.c.farm.example", "localhost"):
        assert extended.get("/v1/jobs", headers={"Host": host}).status_code == 200, host
    for host in ("farm.example", "example.org", "xrender.example.org"):
        assert extended.get("/v1/jobs", headers={"Host": host}).status_code == 400, host
    assert make_api(allowed_hosts=["*"]).get("/v1/jobs", headers={"Host": "x.y"}).status_code == 200


def test_allowed_hosts_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("BRASS_ALLOWED_HOSTS", "a.example, *.b.example")
    settings = Settings(data_dir=tmp_path, host="10.0.0.7")
    from service.guards import allowed_hosts

    assert allowed_hosts(settings) == sorted(
        ["*.b.example", "10.0.0.7", "127.0.0.1", "::1", "a.example", "localhost"]
    )
    monkeypatch.setenv("BRASS_ALLOWED_HOSTS", '["c.example"]')  # as worker_environment writes it
    assert Settings(data_dir=tmp_path).allowed_hosts == ["c.example"]
    wildcard = allowed_hosts(Settings(data_dir=tmp_path, host="0.0.0.0"))
    assert socket.gethostname().lower() in wildcard and "0.0.0.0" not in wildcard


# --- tokens (item 15)


@pytest.mark.parametrize(
    "token, ok",
    [
        ("t", False),
        ("a" * 64, False),  # long, but one character
        (secrets.token_hex(16), False),  # 16 bytes
        (secrets.token_urlsafe(24), False),
        ("x" * 40 + "!@#", False),
        (secrets.token_hex(32), True),
        (secrets.token_urlsafe(32), True),
    ],
    # fixed ids: every xdist worker must collect the same test names
    ids=["one-char", "64-same", "hex16", "urlsafe24", "40-and-symbols", "hex32", "urlsafe32"],
)
def test_token_strength_beyond_loopback(token, ok):
    settings = Settings(host="0.0.0.0", token=token)
    if ok:
        settings.check_bind()
    else:
        with pytest.raises(ValueError, match=r"BRASS_TOKEN.*secrets.token_urlsafe\(32\)"):
            settings.check_bind()
    Settings(host="127.0.0.1", token=token).check_bind()  # loopback: any token


def test_serve_with_a_weak_token_exits_2(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "service", "serve", "--host", "0.0.0.0", "--token", "short"]
        + ["--port", "1", "--data-dir", str(tmp_path), "--workers", "0"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    assert "BRASS_TOKEN" in r.stderr and "secrets.token_urlsafe(32)" in r.stderr


# --- the operational endpoints (item 18)


OPS = ("/metrics", "/docs", "/openapi.json", "/redoc")


def test_ops_endpoints_need_the_token_beyond_loopback(make_api):
    api = make_api(host="0.0.0.0", token=STRONG, allowed_hosts=["localhost"])
    ok = {"Authorization": f"Bearer {STRONG}"}
    for path in OPS:
        r = api.get(path)
        assert_problem(r, 401, path, "BRASS_OPEN_OPS")
        assert r.headers["www-authenticate"].startswith("Bearer")
        assert_problem(api.get(path, headers={"Authorization": "Bearer nope"}), 401)
        assert api.get(path, headers=ok).status_code == 200, path
    r = api.get("/healthz")
    assert r.status_code == 200 and r.json() == {"status": "ok"}  # for load balancers
    assert int(r.headers["content-length"]) == len(r.content)
    full = api.get("/healthz", headers=ok).json()
    assert full["status"] == "ok" and {"queue_depth", "opencl", "database"} <= full.keys()


@pytest.mark.parametrize(
    "settings",
    [
        {"host": "0.0.0.0", "token": STRONG, "open_ops": True},
        {"host": "127.0.0.1", "token": STRONG},  # loopback: open by default
        {"host": "0.0.0.0", "insecure_bind": True},  # no token: nothing to ask for
    ],
    ids=["open_ops", "loopback", "no-token"],
)
def test_ops_endpoints_open(make_api, settings):
    api = make_api(allowed_hosts=["localhost"], **settings)
    for path in OPS:
        assert api.get(path).status_code == 200, path
    assert "queue_depth" in api.get("/healthz").json()


def test_ops_closed_on_loopback_when_told(make_api):
    api = make_api(token=STRONG, open_ops=False)
    assert_problem(api.get("/metrics"), 401)
    assert api.get("/healthz").json() == {"status": "ok"}


# --- paths in errors (item 17)


def test_scrub_paths():
    text = "[Errno 2] No such file or directory: '/srv/brass/data/images/ab/x.exr'"
    assert scrub_paths(text) == "[Errno 2] No such file or directory: '…/x.exr'"
    assert scrub_paths("build failed (see /root/.cache/pocl/k.cl)") == "build failed (see …/k.cl)"
    assert scrub_paths("OSError: /usr/lib/libOpenCL.so.1: x") == "OSError: …/libOpenCL.so.1: x"
    for kept in ("width/height", "1/2 of the rays", "no path here", "relative/dir/file"):
        assert scrub_paths(kept) == kept


def test_job_errors_show_no_server_paths(api, tmp_path):
    store = api.app.state.store
    job = submit(api).json()
    claim = store.claim("w1", 30)
    secret_dir = f"{tmp_path}/secret-layout/images"
    store.fail(job["id"], claim.attempt, error=f"OSError: cannot write {secret_dir}/x.exr: full")
    shown = api.get(f"/v1/jobs/{job['id']}").json()
    assert shown["status"] == "failed"
    assert shown["error"] == "OSError: cannot write …/x.exr: full"
    listed = api.get("/v1/jobs").json()["jobs"][0]
    assert listed["error"] == shown["error"]
    r = api.get(f"/v1/jobs/{job['id']}/image")
    body = assert_problem(r, 409, "no-image")
    assert "…/x.exr" in body["detail"] and "secret-layout" not in json.dumps(body)
    assert "secret-layout" in store.get(job["id"]).error  # the store keeps the whole text


# --- idempotency fingerprint (item 19)


def test_idempotency_key_covers_query_parameters(api):
    key = {"Idempotency-Key": "prio-1"}
    first = submit(api, headers=key, priority=5)
    assert first.status_code == 202
    assert submit(api, headers=key, priority=5).json()["id"] == first.json()["id"]
    assert submit(api, headers=key, priority="05").status_code == 200  # by value
    r = submit(api, headers=key, priority=6)
    assert_problem(r, 422, "idempotency-key-reused", "priority")
    assert_problem(submit(api, headers=key), 422, "idempotency-key-reused")

    other = {"Idempotency-Key": "prio-0"}
    plain = submit(api, headers=other)
    assert submit(api, headers=other, priority=0).json()["id"] == plain.json()["id"]
    import hashlib

    stored = api.app.state.store.get(plain.json()["id"])
    assert stored.body_sha256 == hashlib.sha256(scene_bytes()).hexdigest()  # as before


def test_idempotent_replay_under_a_full_queue_is_200(make_api):
    api = make_api(max_queue=1)
    key = {"Idempotency-Key": "full-1"}
    first = submit(api, headers=key)
    assert first.status_code == 202
    assert_problem(submit(api), 429, "queue-full")
    again = submit(api, headers=key)
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]


# --- Allow, HEAD, formats (items 20, 24), 500s


def test_405_allow_lists_every_method_of_the_path(api):
    r = api.options("/v1/jobs/x")
    assert_problem(r, 405, "DELETE, GET, HEAD, PATCH")
    assert r.headers["allow"] == "DELETE, GET, HEAD, PATCH"
    assert api.put("/v1/jobs").headers["allow"] == "GET, HEAD, POST"
    assert api.post("/metrics").headers["allow"] == "GET, HEAD"
    assert api.delete("/v1/jobs/x/image").headers["allow"] == "GET, HEAD"


def test_head_wherever_get(api):
    for path in ("/metrics", "/healthz", "/v1/jobs", "/openapi.json"):
        get, head = api.get(path), api.head(path)
        assert head.status_code == 200 == get.status_code, path
        assert head.content == b""
        assert head.headers["content-type"] == get.headers["content-type"]
    assert api.head("/v1/jobs/nope").status_code == 404


def test_image_format_aliases_and_refusal(api):
    job = submit(api).json()
    for alias in ("tif", "jpeg", "PNG", ".exr", "openexr"):
        r = api.get(f"/v1/jobs/{job['id']}/image", params={"format": alias})
        assert_problem(r, 409, "image-not-ready")  # the format was accepted
    r = api.get(f"/v1/jobs/{job['id']}/image", params={"format": "bmp"})
    body = assert_problem(r, 422, "invalid-request", "query.format", "png")
    assert body["errors"][0]["path"] == "query.format"
    assert_problem(api.get("/v1/jobs/nope/image", params={"format": "gif"}), 422)


# --- what the OpenAPI document says, the server does (found by tests/service/test_fuzz_api.py)


@pytest.mark.parametrize(
    "url, name, takes",
    [
        ("/v1/jobs?stauts=failed", "stauts", "cursor, label, limit, status"),
        ("/v1/workers?foo=1&limit=3", "foo", "limit, state"),
        ("/v1/jobs/x/image?format=png&size=2", "size", "format"),
        ("/v1/jobs?=1", "", "cursor, label, limit, status"),
        ("/healthz?verbose", "verbose", "no query parameters"),
        ("/metrics?x=1", "x", "no query parameters"),
    ],
)
def test_unknown_query_parameters_are_refused(api, url, name, takes):
    for r in (api.get(url), api.head(url)):
        assert r.status_code == 422, url
    body = assert_problem(api.get(url), 422, "invalid-request", repr(name), takes)
    assert (
        body["errors"] == [{"path": f"query.{name}", "message": body["errors"][0]["message"]}]
        and takes in body["errors"][0]["message"]
    )


def test_unknown_query_parameter_without_the_token_is_401(make_api):
    api = make_api(token=STRONG)
    assert_problem(api.get("/v1/jobs?stauts=failed"), 401)
    ok = {"Authorization": f"Bearer {STRONG}"}
    assert_problem(api.get("/v1/jobs?stauts=failed", headers=ok), 422, "stauts")


def _operations(doc: dict):
    for path, operations in doc["paths"].items():
        for method, op in operations.items():
            yield path, method, op


def test_every_declared_query_parameter_is_accepted(api):
    """The check compares with the document: each parameter it lists passes it."""
    job = submit(api).json()["id"]
    doc = api.get("/openapi.json").json()
    values = {"status": "queued", "limit": "5", "cursor": "x", "format": "png"}
    values |= {"state": "active", "priority": "1"}
    values |= {"name": "n", "labels": "a=1", "requires": "fp64", "label": "a=1", "frames": "failed"}
    values |= {"created_after": "2026-01-01T00:00:00Z", "created_before": "2026-01-01T00:00:00Z"}
    values |= {"tiled": "false", "archive": "zip", "max_error": "0.001", "error_estimate": "true"}
    values |= {"notify_url": "https://93.184.215.14/x", "frame": "1"}
    for path, method, op in _operations(doc):
        if "text/event-stream" in op["responses"].get("200", {}).get("content", {}):
            continue  # an endless stream (no query parameters): tests/service/test_events_api.py
        query = {p["name"]: values[p["name"]] for p in op.get("parameters", []) if p["in"] == "query"}  # fmt: skip
        r = api.request(method, path.replace("{job_id}", job), params=query, headers=JSON)
        assert "unknown query parameter" not in r.text, (method, path, r.text)
        assert str(r.status_code) in op["responses"] or r.status_code < 300, (method, path)


def test_openapi_asks_for_a_token_only_when_the_server_has_one(make_api):
    for token in (None, STRONG):
        doc = make_api(token=token).get("/openapi.json").json()
        ops = list(_operations(doc))
        secured = {f"{m} {p}" for p, m, op in ops if op.get("security")}
        with_401 = {f"{m} {p}" for p, m, op in ops if "401" in op["responses"]}
        if token is None:
            assert not secured and not with_401
            assert "securitySchemes" not in doc.get("components", {})
        else:
            v1 = {f"{m} {p}" for p, m, op in ops if p.startswith("/v1/")}
            assert secured == v1 == with_401 and len(v1) == 17
            assert doc["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
        assert all("422" in op["responses"] for _, _, op in ops)  # unknown parameters


def test_openapi_patterns_agree_with_the_server(api):
    """The image format pattern is what normalize_format accepts; a job id matches."""
    import re

    from kernels.formats import normalize_format

    doc = api.get("/openapi.json").json()
    params = {p["name"]: p["schema"] for p in doc["paths"]["/v1/jobs/{job_id}/image"]["get"]["parameters"]}  # fmt: skip
    fmt = re.compile(params["format"]["pattern"].removesuffix("$") + r"\Z")
    for name in ("png", "PNG", ".exr", "..tif", "Jpeg", "openexr", "OpenEXR", "bmp", "", "png.",
                 "p ng", "tiff\n", "ﬁ", "İ", "gif", ".", "jpg2"):  # fmt: skip
        try:
            normalize_format(name)
            accepted = True
        except ValueError:
            accepted = False
        assert bool(fmt.match(name)) == accepted, name
    job_id = re.compile(params["job_id"]["pattern"])
    assert job_id.match(submit(api).json()["id"])


def test_unexpected_error_is_a_problem(make_api):
    api = make_api()

    def boom():
        raise RuntimeError("/srv/secret/path exploded")

    api.app.add_api_route("/boom", boom)
    r = api.get("/boom")
    body = assert_problem(r, 500, "RuntimeError")
    assert "secret" not in json.dumps(body)


# --- against a real brass serve: framing, slow clients, limits


def _raw(port: int, data: bytes, timeout: float = 10.0) -> bytes:
    """Send ``data`` on a fresh connection and read until the server closes it."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as s:
        s.sendall(data)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
    return out


def _status_and_body(raw: bytes) -> tuple[int, dict]:
    head, _, body = raw.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body)


@pytest.fixture(scope="module")
def tight(tmp_path_factory):
    """A real server with short deadlines and a small connection limit."""
    from tests.service.conftest import launch

    env = {
        "BRASS_HEADER_TIMEOUT_SECONDS": "1",
        "BRASS_BODY_TIMEOUT_SECONDS": "2",
        "BRASS_KEEP_ALIVE_SECONDS": "2",
        "BRASS_MAX_CONNECTIONS": "40",
    }
    server = launch(tmp_path_factory.mktemp("tight") / "data", workers=1, env=env)
    yield server
    server.close_clients()
    server.stop()


@pytest.mark.slow
@pytest.mark.parametrize("length", [b"-1", b"abc", b"1, 2"])
def test_bad_content_length_is_problem_json(tight, length):
    request = b"POST /v1/jobs HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n"
    raw = _raw(tight.port, request + b"Content-Length: " + length + b"\r\n\r\n{}")
    assert b"content-type: application/problem+json" in raw.lower()
    status, body = _status_and_body(raw)
    assert status == 400 and body["status"] == 400 and "Content-Length" in body["detail"]


@pytest.mark.slow
def test_oversized_headers_are_problem_json(tight):
    request = b"GET /v1/jobs HTTP/1.1\r\nHost: localhost\r\nX-Big: " + b"a" * 20000 + b"\r\n\r\n"
    status, body = _status_and_body(_raw(tight.port, request))
    assert status == 431 and "max_header_bytes" in body["detail"]
    trickled = b"GET /v1/jobs HTTP/1.1\r\nHost: localhost\r\n" + b"X-A: b\r\n" * 3000
    status, body = _status_and_body(_raw(tight.port, trickled))
    assert status in (400, 431) and "max_header_bytes" in body["detail"]
    ok = b"GET /v1/jobs HTTP/1.1\r\nHost: localhost\r\nX-Big: " + b"a" * 15000 + b"\r\n"
    raw = _raw(tight.port, ok + b"Connection: close\r\n\r\n")
    assert raw.startswith(b"HTTP/1.1 200"), raw[:200]


@pytest.mark.slow
def test_errors_keep_the_connection_alive(tight):
    """A refused deep document and a refused Host leave the keep-alive connection usable."""
    client = tight.client()
    deep = ("[" * 991 + "]" * 991).encode()
    for _ in range(2):
        r = client.post("/v1/jobs", content=deep, headers=JSON)
        assert r.status_code == 422 and "too deeply" in r.text
    assert client.get("/v1/jobs", headers={"Host": "evil.example"}).status_code == 400
    assert client.get("/v1/jobs").status_code == 200
    assert tight.proc.poll() is None
    assert "RecursionError" not in tight.output()


@pytest.mark.slow
def test_slow_headers_are_cut_off(tight):
    """30 clients trickling header bytes are all closed near the 1 s header deadline."""
    result = trickle(tight.port, 30, slow_clients.HEADERS, seconds=15, interval=0.2)
    times = [t if t is not None else 15 for t, _ in result]
    assert max(times) < 1 + 3, times  # the deadline plus slack for a busy machine
    assert min(times) >= 0.9, times
    assert tight.client().get("/v1/jobs").status_code == 200


@pytest.mark.slow
def test_slow_bodies_get_408(tight):
    """Clients trickling a body are answered 408 and closed near the 2 s body deadline."""
    head = (
        b"POST /v1/jobs HTTP/1.1\r\nHost: localhost\r\nContent-Type: application/json\r\n"
        b"Content-Length: 100000\r\n\r\n{"
    )
    result = trickle(tight.port, 10, head, seconds=15, interval=0.2)
    times = [t if t is not None else 15 for t, _ in result]
    assert all(answer.startswith(b"HTTP/1.1 408") for _, answer in result), result
    assert max(times) < 2 + 3, times
    assert min(times) >= 1.9, times
    status, body = _status_and_body(result[0][1])
    assert status == 408 and "body_timeout_seconds" in body["detail"]


@pytest.mark.slow
def test_idle_keep_alive_is_closed(tight):
    with socket.create_connection(("127.0.0.1", tight.port), timeout=10) as s:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\n\r\n")
        start = time.monotonic()
        data = b""
        while chunk := s.recv(65536):
            data += chunk
        assert data.startswith(b"HTTP/1.1 200")
        assert 1.5 < time.monotonic() - start < 2 + 3


@pytest.mark.slow
def test_connections_beyond_the_limit_get_503(tight):
    """40 idle connections fill the limit; the 41st is refused at once with problem+json."""
    socks = [socket.create_connection(("127.0.0.1", tight.port), timeout=5) for _ in range(40)]
    try:
        time.sleep(0.3)
        raw = _raw(tight.port, b"GET /v1/jobs HTTP/1.1\r\nHost: localhost\r\n\r\n")
        status, body = _status_and_body(raw)
        assert status == 503 and "max_connections" in body["detail"]
    finally:
        for s in socks:
            s.close()
    time.sleep(1.5)  # the server sees them go
    assert tight.client().get("/v1/jobs").status_code == 200


@pytest.mark.slow
def test_head_and_format_aliases_on_an_image(tight):
    client = tight.client()
    r = client.post("/v1/jobs", json=example("brass-sphere.json", 32, 24))
    job = wait_job(client, r.json()["id"])
    assert job["status"] == "succeeded", job
    url = job["links"]["image"]
    tif = client.get(url, params={"format": "tif"})
    assert tif.status_code == 200 and tif.headers["content-type"] == "image/tiff"
    assert tif.content == client.get(url, params={"format": "tiff"}).content
    assert client.get(url, params={"format": "jpeg"}).headers["content-type"] == "image/jpeg"
    head = client.head(url)
    assert head.status_code == 200 and head.content == b""
    assert int(head.headers["content-length"]) == len(client.get(url).content)
    assert client.head("/metrics").status_code == 200
