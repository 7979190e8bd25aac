"""The SSE streams: ``GET /v1/jobs/{id}/events`` and ``GET /v1/events`` on a real
``brass serve`` (uvicorn on 127.0.0.1, a real worker rendering), followed with
httpx-sse; dropped and resumed with ``Last-Event-ID``: no gap, no duplicate. On
SQLite and PostgreSQL."""

from __future__ import annotations

import json
import time

import httpx
import pytest
from httpx_sse import connect_sse

from jobs import events
from jobs.store import JobStore
from tests.service.conftest import JSON, example
from tests.service.test_openapi import Checker

TERMINAL = {"succeeded", "failed", "cancelled"}


def test_stream_errors_are_problems(make_api):
    api = make_api()
    checker = Checker(api.get("/openapi.json").json())
    job = api.post("/v1/jobs", content=json.dumps(example("brass-sphere.json", 8, 6)),
                   headers=JSON).json()  # fmt: skip
    checker.check(api.get(f"/v1/jobs/{'0' * 32}/events"), 404)
    checker.check(api.get(f"/v1/jobs/{'0' * 32}/events", headers={"Last-Event-ID": "3"}), 404)
    for bad in ("x", "-1", "9" * 20, "1.5"):
        r = api.get(f"/v1/jobs/{job['id']}/events", headers={"Last-Event-ID": bad})
        checker.check(r, 422)
        assert "Last-Event-ID" in r.json()["detail"]
        checker.check(api.get("/v1/events", headers={"Last-Event-ID": bad}), 422)


def test_streams_need_the_token(make_api):
    token = "x" * 20 + "abcdefghijklmnopqrstuvwxyz0123"
    api = make_api(token=token)
    assert api.get("/v1/events").status_code == 401
    assert api.get(f"/v1/jobs/{'0' * 32}/events").status_code == 401


@pytest.fixture(params=["sqlite", "postgresql"])
def database(request, tmp_path) -> str:
    if request.param == "postgresql":
        return request.getfixturevalue("pg_schema_url")
    return f"sqlite:///{tmp_path}/data/brass.db"


def read(client: httpx.Client, url: str, *, last_id: int | None = None, stop=None):
    """Events from one connection until ``stop(event)`` is true (then it is dropped)."""
    headers = {"Last-Event-ID": str(last_id)} if last_id is not None else {}
    got = []
    with connect_sse(client, "GET", url, headers=headers) as source:
        assert source.response.headers["content-type"].startswith("text/event-stream")
        for sse in source.iter_sse():
            got.append((int(sse.id), sse.event, json.loads(sse.data)))
            if stop(got[-1]):
                break
    return got


@pytest.mark.slow
def test_a_dropped_stream_resumes_without_gap_or_duplicate(
    start_server, database, heavy_doc, tmp_path
):
    server = start_server(tmp_path / "data", args=("--database", database))
    http = server.client()
    job_id = http.post("/v1/jobs", json=heavy_doc).json()["id"]
    url = f"/v1/jobs/{job_id}/events"
    seen = read(http, url, stop=lambda e: e[1] == "progress")
    assert seen[0][1] == "status"  # the synthetic first event: the state now
    drops = 1
    while seen[-1][1] != "status" or seen[-1][2]["status"] not in TERMINAL:
        time.sleep(0.4)  # events go on meanwhile
        more = read(
            http,
            url,
            last_id=seen[-1][0],
            stop=lambda e: e[1] == "status" and e[2]["status"] in TERMINAL or e[1] == "progress",
        )
        seen += more
        drops += 1
    assert drops >= 3
    ids = [i for i, _, _ in seen]
    assert ids == sorted(set(ids)), "a duplicate or out of order"
    with JobStore(database) as store:
        stored = [
            (e.id, e.kind, e.data) for e in events.read_after(store.db, ids[0], job_id=job_id)
        ]
    assert seen[1:] == stored, "a gap"
    assert sum(1 for _, kind, _ in seen if kind == "progress") >= 3
    assert seen[-1][2]["status"] == "succeeded" and seen[-1][2]["id"] == job_id

    # After the end: a new connection still starts with the terminal status.
    [(_, kind, data)] = read(http, url, stop=lambda e: True)
    assert (kind, data["status"], data["progress"]) == ("status", "succeeded", 1.0)
    # The all-jobs stream from the start has the same events of this job.
    everything = read(http, "/v1/events", last_id=ids[0], stop=lambda e: e[0] == ids[-1])
    assert everything == stored


@pytest.mark.slow
def test_streams_wake_at_once_and_are_bounded(start_server, database, tmp_path):
    env = {"BRASS_SSE_MAX_STREAMS": "1", "BRASS_SSE_KEEPALIVE_SECONDS": "0.2"}
    server = start_server(tmp_path / "data", workers=0, env=env, args=("--database", database))
    http = server.client()
    doc = example("brass-sphere.json", 8, 6)
    with connect_sse(http, "GET", "/v1/events") as source:
        other = server.client().get("/v1/events")
        assert other.status_code == 503 and other.headers["retry-after"]
        assert other.json()["type"].endswith("too-many-streams")
        lines = source.response.iter_lines()
        assert next(lines).startswith(":")  # a keep-alive comment: nothing happened yet
        t0 = time.monotonic()
        job_id = http.post("/v1/jobs", json=doc).json()["id"]
        first_data = next(line for line in lines if line.startswith("data:"))
        latency = time.monotonic() - t0
    assert json.loads(first_data[5:])["id"] == job_id
    assert latency < 1.0  # woken, not waiting for the next poll
    # The stream's slot is free again once it is closed (when the server notices).
    deadline = time.monotonic() + 10
    while True:
        with connect_sse(http, "GET", f"/v1/jobs/{job_id}/events") as again:
            if again.response.status_code == 200:
                break
        assert time.monotonic() < deadline, "the closed stream still counts"
        time.sleep(0.1)


@pytest.mark.slow
def test_job_wait_follows_the_stream_and_times_out(start_server, heavy_doc, tmp_path, monkeypatch):
    import brass
    from brass.client import Job

    server = start_server(tmp_path / "data", env={"BRASS_SSE_MAX_STREAMS": "1"})
    with brass.Client(server.url) as client:
        job = client.submit(heavy_doc)
        seen = []
        polls = []
        real_poll = Job._poll
        monkeypatch.setattr(Job, "_poll", lambda *a: polls.append(1) or real_poll(*a))
        job.wait(timeout=120, progress=lambda j: seen.append((j.status, j.progress)))
        assert job.status == "succeeded" and job.stats["rays"] > 0
        assert polls == [], "it polled instead of following the stream"
        fractions = [p for s, p in seen if s == "running"]
        assert len(fractions) >= 3 and fractions == sorted(fractions)
        assert seen[-1] == ("succeeded", 1.0)

        # No stream to be had (the one allowed is taken): it polls, and finishes.
        with connect_sse(server.client(), "GET", "/v1/events"):
            quick = client.submit(example("brass-sphere.json", 16, 12))
            quick.wait(timeout=60)
            assert quick.status == "succeeded" and polls

        # A timeout while the job runs: WaitTimeout soon after, the job goes on.
        slow = client.submit(heavy_doc)
        t0 = time.monotonic()
        with pytest.raises(brass.WaitTimeout):
            slow.wait(timeout=0.5)
        assert time.monotonic() - t0 < 3.0
        assert slow.refresh().status in ("queued", "running")
