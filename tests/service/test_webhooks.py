"""Webhooks (?notify_url=): Standard Webhooks signatures, the SSRF allow-lists, and
delivery by a real ``brass serve`` to a real receiver on loopback that fails its
first deliveries, with the server SIGKILLed between attempts; on SQLite and
PostgreSQL."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from jobs.store import JobStore
from jobs.webhooks import check_url, permitted_addresses, secret_key, sign, verify
from tests.service.conftest import JSON, example

# The Standard Webhooks spec's published test vector (its reference libraries' tests).
SPEC_SECRET = "whsec_MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw"
SPEC_ID, SPEC_TS, SPEC_BODY = "msg_p5jXN8AQM9LWM0D4loKWxJek", 1614265330, '{"test": 2432232314}'
SPEC_SIGNATURE = "v1,g0hM9SsE+OTPJTGt/tmIKtSyZlE3uFJELVlNIOLJ1OE="
SECRET = "whsec_" + "QnJhc3MgdGVzdCB3ZWJob29rIHNlY3JldCwgMzIgYnl0ZXM="


def test_signature_is_the_spec_test_vector():
    assert sign(SPEC_SECRET, SPEC_ID, SPEC_TS, SPEC_BODY) == SPEC_SIGNATURE
    now = int(time.time())
    header = "v1,bm90IGl0 " + sign(SECRET, "msg_1", now, "{}")  # several, one matches
    assert verify(SECRET, "msg_1", now, "{}", header)
    assert not verify(SECRET, "msg_1", now, "{} ", header)
    assert not verify(SECRET, "msg_2", now, "{}", header)
    assert not verify(SECRET, "msg_1", now - 600, "{}", sign(SECRET, "msg_1", now - 600, "{}"))


@pytest.mark.parametrize(
    "secret, problem",
    [("MfKQ9r8GKYqrTwjUPD8ILPZIo2LaLaSw", "start with"), ("whsec_!!", "not base64"),
     ("whsec_c2hvcnQ=", "holds 5 bytes")],
)  # fmt: skip
def test_a_bad_secret_is_refused_with_the_fix(secret, problem):
    with pytest.raises(ValueError, match=problem) as info:
        secret_key(secret)
    assert "BRASS_WEBHOOK_SECRET" in str(info.value)


def fake_dns(table: dict[str, list[str]]):
    def resolve(host, port):
        if host in table:
            return table[host]
        import ipaddress

        ipaddress.ip_address(host)  # a literal resolves to itself
        return [host]

    return resolve


DNS = fake_dns(
    {
        "hooks.example": ["93.184.215.14"],
        "inside.example": ["10.1.2.3"],
        "both.example": ["93.184.215.14", "127.0.0.1"],
        "mapped.example": ["::ffff:127.0.0.1"],
    }
)


@pytest.mark.parametrize(
    "url, problem",
    [
        ("ftp://hooks.example/x", "scheme 'ftp' is not allowed"),
        ("http://hooks.example/x", "scheme 'http' is not allowed"),
        ("https:///x", "no host"),
        ("https://u:p@hooks.example/x", "credentials"),
        ("https://127.0.0.1/x", "not a public address"),
        ("https://[::1]/x", "not a public address"),
        ("https://169.254.169.254/latest", "not a public address"),
        ("https://10.0.0.1/x", "not a public address"),
        ("https://inside.example/x", "10.1.2.3, not a public address"),
        ("https://both.example/x", "127.0.0.1, not a public address"),
        ("https://mapped.example/x", "not a public address"),
        ("https://hooks.example:99999/x", "port"),
        ("https://hooks.example/" + "x" * 1100, "longer than 1024"),
    ],
)
def test_notify_urls_outside_the_allow_lists_are_refused(url, problem):
    with pytest.raises(ValueError, match=problem):
        check_url(url, schemes=["https"], allowed_hosts=[], resolve=DNS)


def test_the_allow_lists_open_a_host_or_network():
    assert check_url("https://hooks.example/x", schemes=["https"], allowed_hosts=[], resolve=DNS)
    for allowed in (["inside.example"], ["10.0.0.0/8"]):
        assert permitted_addresses("inside.example", 443, allowed, DNS) == ["10.1.2.3"]
    http = check_url("HTTP://127.0.0.1:8/x", schemes=["https", "http"],
                     allowed_hosts=["127.0.0.1"], resolve=DNS)  # fmt: skip
    assert http.startswith("HTTP://")
    with pytest.raises(ValueError, match="10.1.2.3"):
        permitted_addresses("inside.example", 443, ["192.168.0.0/16"], DNS)


def test_submit_refuses_a_notify_url_naming_the_field(make_api):
    body = json.dumps(example("brass-sphere.json", 8, 6)).encode()
    no_secret = make_api()
    r = no_secret.post("/v1/jobs?notify_url=https://hooks.example/x", content=body, headers=JSON)
    assert r.status_code == 422 and "webhook_secret" in r.json()["detail"]
    assert r.json()["errors"][0]["path"] == "query.notify_url"
    api = make_api(webhook_secret=SECRET)
    for url in ("http://127.0.0.1:9/x", "https://127.0.0.1:9/x", "https://localhost/x"):
        r = api.post("/v1/jobs", params={"notify_url": url}, content=body, headers=JSON)
        assert r.status_code == 422, url
        assert r.json()["errors"][0]["path"] == "query.notify_url"
    assert api.get("/v1/jobs").json()["jobs"] == []  # nothing queued
    open_api = make_api(
        webhook_secret=SECRET, webhook_allowed_schemes="http", webhook_allowed_hosts="127.0.0.1"
    )
    url = "http://127.0.0.1:9/hook"
    r = open_api.post("/v1/jobs", params={"notify_url": url}, content=body, headers=JSON)
    assert r.status_code == 202
    # The same key with another notify_url is another request.
    key = {"Idempotency-Key": "k", **JSON}
    assert open_api.post("/v1/jobs", content=body, headers=key).status_code == 202
    r = open_api.post("/v1/jobs", params={"notify_url": url}, content=body, headers=key)
    assert r.status_code == 422 and r.json()["type"].endswith("idempotency-key-reused")


class Receiver:
    """A webhook receiver on 127.0.0.1 that answers 500 to its first ``failures``
    requests, then 204; it keeps every request."""

    def __init__(self, failures: int):
        self.failures = failures
        self.requests: list[tuple[dict, str, int]] = []
        self.lock = threading.Lock()
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"])).decode()
                with receiver.lock:
                    status = 500 if len(receiver.requests) < receiver.failures else 204
                    receiver.requests.append((dict(self.headers.items()), body, status))
                self.send_response(status)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/hook?x=1"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def wait_for(self, n: int, timeout: float = 60.0) -> list[tuple[dict, str, int]]:
        deadline = time.monotonic() + timeout
        while len(self.requests) < n:
            assert time.monotonic() < deadline, f"{len(self.requests)} of {n} deliveries"
            time.sleep(0.02)
        with self.lock:
            return list(self.requests)

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def receiver():
    made = []

    def make(failures: int = 0) -> Receiver:
        made.append(Receiver(failures))
        return made[-1]

    yield make
    for r in made:
        r.close()


WEBHOOK_ENV = {
    "BRASS_WEBHOOK_SECRET": SECRET,
    "BRASS_WEBHOOK_ALLOWED_SCHEMES": "http",
    "BRASS_WEBHOOK_ALLOWED_HOSTS": "127.0.0.1",
    "BRASS_WEBHOOK_BACKOFF_SECONDS": "0.5",
    "BRASS_WEBHOOK_TIMEOUT_SECONDS": "2",
}


@pytest.fixture(params=["sqlite", "postgresql"])
def database(request, tmp_path) -> str:
    if request.param == "postgresql":
        return request.getfixturevalue("pg_schema_url")
    return f"sqlite:///{tmp_path}/data/brass.db"


def check_delivery(headers: dict, body: str) -> dict:
    headers = {k.lower(): v for k, v in headers.items()}
    ts = int(headers["webhook-timestamp"])
    assert verify(SECRET, headers["webhook-id"], ts, body, headers["webhook-signature"])
    assert headers["content-type"] == "application/json"
    return json.loads(body)


@pytest.mark.slow
def test_a_webhook_survives_server_kills_between_attempts(
    start_server, receiver, database, tmp_path
):
    hook = receiver(failures=3)
    data = tmp_path / "data"
    args = ("--database", database)
    server = start_server(data, env=WEBHOOK_ENV, args=args)
    doc = example("brass-sphere.json", 16, 12)
    r = server.client().post("/v1/jobs", params={"notify_url": hook.url}, json=doc)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    for attempts in (1, 2):  # a failed attempt, then a crash before the next one
        hook.wait_for(attempts)
        server.kill()
        server = start_server(data, env=WEBHOOK_ENV, args=args)
    requests = hook.wait_for(4)
    time.sleep(1.5)  # acknowledged: no more attempts
    assert [status for _, _, status in hook.requests] == [500, 500, 500, 204]
    ids = {h["webhook-id"] for h, _, _ in requests}
    assert len(ids) == 1 and ids.pop().startswith("msg_")
    bodies = {body for _, body, _ in requests}
    assert len(bodies) == 1  # the same bytes every time
    doc = check_delivery(*requests[-1][:2])
    assert doc["type"] == "job.succeeded" and doc["data"]["id"] == job_id
    assert doc["data"]["status"] == "succeeded" and doc["data"]["finished_at"]
    with JobStore(database) as store:
        from jobs.outbox import deliveries

        [d] = deliveries(store.db, job_id)
        assert d.delivered_at is not None and d.attempts == 4


@pytest.mark.slow
def test_every_terminal_status_is_delivered(start_server, receiver, database, tmp_path):
    """Succeeded, failed (a worker's error, and expired leases), cancelled queued and
    running: one signed delivery each. The test process is the worker here."""
    hook = receiver()
    env = {**WEBHOOK_ENV, "BRASS_MAX_ATTEMPTS": "1"}
    server = start_server(tmp_path / "data", workers=0, env=env, args=("--database", database))
    http = server.client()
    doc = example("brass-sphere.json", 8, 6)
    ids = [
        http.post("/v1/jobs", params={"notify_url": hook.url}, json=doc).json()["id"]
        for _ in range(5)
    ]
    with JobStore(database) as store:
        claims = {}
        for _ in range(4):
            c = store.claim("test-worker", lease_seconds=0.5)
            claims[c.job.id] = c
        assert store.complete(ids[0], claims[ids[0]].attempt, stats={}, image_key="k")
        assert store.fail(ids[1], claims[ids[1]].attempt, error="OSError: /srv/x/y.exr: full")
        assert http.delete(f"/v1/jobs/{ids[3]}").status_code == 200  # running
        assert http.delete(f"/v1/jobs/{ids[4]}").status_code == 200  # queued
        time.sleep(0.6)
        assert store.reap_expired() == 1  # ids[2]: its lease ran out, max_attempts 1
    requests = hook.wait_for(5)
    got = {}
    for headers, body, _ in requests:
        d = check_delivery(headers, body)
        got[d["data"]["id"]] = d
    assert {i: got[i]["type"] for i in ids} == {
        ids[0]: "job.succeeded",
        ids[1]: "job.failed",
        ids[2]: "job.failed",
        ids[3]: "job.cancelled",
        ids[4]: "job.cancelled",
    }
    assert got[ids[1]]["data"]["error"] == "OSError: …/y.exr: full"  # no server paths
    assert "lease expired" in got[ids[2]]["data"]["error"]
    assert len({h["webhook-id"] for h, _, _ in requests}) == 5
